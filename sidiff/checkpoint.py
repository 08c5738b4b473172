"""Self-describing checkpoints: ``model.safetensors`` (weights and normalisation statistics) plus
``config.json`` (format version, policy config, training config, provenance). Loading is strict."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import torch

from sidiff.diffusion import DiffusionConfig, ForceDiffusionPolicy

__all__ = ["FORMAT_VERSION", "CheckpointError", "save_checkpoint", "load_checkpoint", "read_config", "read_meta",
           "verify_weights", "write_checkpoint", "code_revision"]

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, of another format version, or does not match its config."""


def code_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def write_checkpoint(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any],
                     state: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint folder of any kind, each file atomically: ``model.safetensors`` (``tensors``),
    ``config.json`` (``meta`` plus the weights' SHA-256) and, given ``state``, ``trainer.pt``."""
    from safetensors.torch import save_file  # noqa: PLC0415

    from sidiff.data import file_sha256, write_json_atomic  # noqa: PLC0415

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / "model.safetensors.tmp"
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp))
    tmp.replace(path / "model.safetensors")
    meta = {**meta, "sha256": {"model.safetensors": file_sha256(path / "model.safetensors")}}
    write_json_atomic(path / "config.json", meta, indent=2)
    if state is not None:
        torch.save(state, path / "trainer.pt.tmp")
        (path / "trainer.pt.tmp").replace(path / "trainer.pt")
    return path


def save_checkpoint(path: str | Path, policy: ForceDiffusionPolicy, *, train: dict[str, Any] | None = None,
                    provenance: dict[str, Any] | None = None, state: dict[str, Any] | None = None) -> Path:
    """Write the checkpoint folder ``path``; ``state`` (optimiser etc.) goes to ``trainer.pt`` for resuming."""
    meta = {"format_version": FORMAT_VERSION, "policy": policy.cfg.to_dict(), "train": train or {},
            "provenance": {"code_revision": code_revision(), **(provenance or {})}}
    return write_checkpoint(path, policy.state_dict(), meta, state)


def read_meta(path: str | Path, version: int = FORMAT_VERSION, kind: str = "checkpoint") -> dict:
    """``config.json`` of a checkpoint folder (any kind: the DDPM's, FORGE's), checked: both files there,
    valid JSON, format ``version``; ``kind`` names the checkpoint in the errors."""
    path = Path(path)
    cfg_file, weights = path / "config.json", path / "model.safetensors"
    if not cfg_file.is_file() or not weights.is_file():
        raise CheckpointError(f"{path} is not a sidiff {kind} (needs config.json and model.safetensors)")
    try:
        meta = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{cfg_file}: not valid JSON ({exc})") from exc
    if meta.get("format_version") != version:
        raise CheckpointError(f"{path}: {kind} format version {meta.get('format_version')!r}, this sidiff reads "
                              f"{version}")
    return meta


def verify_weights(path: str | Path, meta: dict, *, required: bool = False) -> Path:
    """``path/model.safetensors`` after checking it against the SHA-256 in ``meta`` (a checkpoint saved
    without one passes unless ``required``)."""
    from sidiff.data import file_sha256  # noqa: PLC0415

    weights = Path(path) / "model.safetensors"
    expected = meta.get("sha256", {}).get("model.safetensors")
    if (expected is not None or required) and file_sha256(weights) != expected:
        raise CheckpointError(f"{weights}: checksum mismatch (the file changed after it was saved: corrupted?)")
    return weights


def _meta(path: Path) -> tuple[dict, DiffusionConfig]:
    """``(config_dict, policy config)`` of a checkpoint folder, checked."""
    meta = read_meta(path)
    try:
        cfg = DiffusionConfig(**meta["policy"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad policy config ({exc})") from exc
    return meta, cfg


def read_config(path: str | Path) -> DiffusionConfig:
    """The policy config of a checkpoint folder, without loading its weights."""
    return _meta(Path(path))[1]


#: Buffers that checkpoints of this format version may lack (written before they existed): the
#: demonstrated action range, infinite (no clip) when absent.
_OPTIONAL_BUFFERS = ("act_lo", "act_hi")


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[ForceDiffusionPolicy, dict]:
    """Load a checkpoint folder strictly; returns ``(policy, config_dict)``."""
    from safetensors.torch import load_file  # noqa: PLC0415

    path = Path(path)
    meta, cfg = _meta(path)
    weights = verify_weights(path, meta)
    policy = ForceDiffusionPolicy(cfg)
    try:
        tensors = load_file(str(weights))
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"{weights}: unreadable weights ({exc})") from exc
    for key in _OPTIONAL_BUFFERS:  # written since; older checkpoints keep the initial (no-clip) value
        tensors.setdefault(key, getattr(policy, key))
    try:
        policy.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not match the config: {exc}") from exc
    return policy.to(device), meta
