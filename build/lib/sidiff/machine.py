"""Names of the machine a benchmark ran on, for the figures it prints."""

from __future__ import annotations

import os
import platform

import torch

__all__ = ["machine_name"]


def machine_name(device: str | torch.device = "cpu") -> str:
    """``"<CPU model>, <n> cores"`` for the CPU, the card's name for a CUDA device."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores"
