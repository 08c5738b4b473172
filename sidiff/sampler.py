"""Balanced Batch Sampling (BBS, paper Sec. III-B): every mini-batch holds search and insertion
samples in fixed shares, whatever their counts in storage, as a TorchRL ``Sampler``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler

__all__ = ["BalancedModeSampler"]


class BalancedModeSampler(Sampler):
    """Draws ``round(ratio * batch)`` items of mode 0 (search) and the rest of mode 1 (insertion),
    uniformly with replacement within each mode, from the buffer-injected generator.

    The per-mode index lists are rebuilt only when the storage length changes (one O(n) pass per
    write, O(batch) per sample after that). Works on flat (ndim=1) storages; collectors' [env, time]
    segments are flattened before they are written (sidiff's collection recipe does).

    Args:
        mode_key: key of the int mode in each stored item (default ``"mode"``).
        ratio: share of mode 0 in each batch, in [0, 1] (default 0.5: equal shares).
        num_modes: 2 (search, insertion).
    """

    def __init__(self, mode_key: str = "mode", ratio: float = 0.5, num_modes: int = 2) -> None:
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"ratio must lie in [0, 1], got {ratio!r}")
        if num_modes != 2:
            raise ValueError(f"BalancedModeSampler balances two modes, got num_modes={num_modes}")
        self.mode_key = mode_key
        self.ratio = float(ratio)
        self._cached_len = -1
        self._by_mode: list[torch.Tensor] = []
        self._draws = 0

    def _refresh(self, storage) -> None:
        n = len(storage)
        if n == self._cached_len:
            return
        if n == 0:
            raise RuntimeError("cannot sample from an empty storage")
        if getattr(storage, "ndim", 1) != 1:
            raise ValueError("BalancedModeSampler needs a flat (ndim=1) storage")
        modes = storage[:n][self.mode_key].reshape(n).long().cpu()
        self._by_mode = [torch.nonzero(modes == m).flatten() for m in (0, 1)]
        self._cached_len = n

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        self._refresh(storage)
        n0 = int(round(self.ratio * batch_size))
        counts = (n0, batch_size - n0)
        parts = []
        for m, (idx, k) in enumerate(zip(self._by_mode, counts, strict=True)):
            if k == 0:
                continue
            if idx.numel() == 0:
                raise RuntimeError(f"no samples of mode {m} in storage, but the batch asks for {k}")
            pick = torch.randint(0, idx.numel(), (k,), generator=self._rng)
            parts.append(idx[pick])
        self._draws += 1
        return torch.cat(parts), {}

    def _empty(self) -> None:
        self._cached_len = -1
        self._by_mode = []

    def state_dict(self) -> dict[str, Any]:
        return {"mode_key": self.mode_key, "ratio": self.ratio, "draws": self._draws}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.mode_key = state_dict["mode_key"]
        self.ratio = float(state_dict["ratio"])
        self._draws = int(state_dict.get("draws", 0))
        self._cached_len = -1

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / "balanced_sampler.json").write_text(json.dumps(self.state_dict()))

    def loads(self, path) -> None:
        self.load_state_dict(json.loads((Path(path) / "balanced_sampler.json").read_text()))
