"""Balanced Batch Sampling (BBS, paper Sec. III-B): every mini-batch holds search and insertion
samples in fixed shares, whatever their counts in storage, as a TorchRL ``Sampler``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler

from sidiff.data import write_json_atomic
from sidiff.layout import MODE, NUM_MODES

__all__ = ["BalancedModeSampler"]


class BalancedModeSampler(Sampler):
    """Draws ``round(ratio * batch)`` items of mode 0 (search) and the rest of mode 1 (insertion),
    uniformly with replacement within each mode, from the buffer-injected generator.

    The per-mode index lists are rebuilt only when the storage length changes (one O(n) pass per
    write, O(batch) per sample after that). Works on flat (ndim=1) storages; collectors' [env, time]
    segments are flattened before they are written (sidiff's collection recipe does).

    Sharding for data-parallel training: with ``world_size > 1`` each rank keeps every
    ``world_size``-th item of each mode's index list, starting at ``rank`` (disjoint shards that
    together cover the storage), and balances its own batch within its shard.

    Args:
        mode_key: key of the int mode in each stored item (default ``"mode"``).
        ratio: share of mode 0 in each batch, in [0, 1] (default 0.5: equal shares).
        num_modes: 2 (search, insertion).
        rank, world_size: this process's shard (default: the whole storage).
        generator: the draws' generator (TorchRL's ``Sampler._rng``; a replay buffer with its own generator
            injects that one instead).
    """

    def __init__(self, mode_key: str = MODE, ratio: float = 0.5, num_modes: int = NUM_MODES, *, rank: int = 0,
                 world_size: int = 1, generator: torch.Generator | None = None) -> None:
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"ratio must lie in [0, 1], got {ratio!r}")
        if num_modes != 2:
            raise ValueError(f"BalancedModeSampler balances two modes, got num_modes={num_modes}")
        if not (isinstance(world_size, int) and world_size >= 1 and isinstance(rank, int) and 0 <= rank < world_size):
            raise ValueError(f"need 0 <= rank < world_size, got rank={rank!r}, world_size={world_size!r}")
        self.rank = rank
        self.world_size = world_size
        self.mode_key = mode_key
        self.ratio = float(ratio)
        self._cached_len = -1
        self._by_mode: list[torch.Tensor] = []
        self._draws = 0
        self._rng = generator

    def _refresh(self, storage) -> None:
        n = len(storage)
        if n == self._cached_len:
            return
        if n == 0:
            raise RuntimeError("cannot sample from an empty storage")
        if getattr(storage, "ndim", 1) != 1:
            raise ValueError("BalancedModeSampler needs a flat (ndim=1) storage")
        modes = storage[:n][self.mode_key].reshape(n).long().cpu()
        self._by_mode = [torch.nonzero(modes == m).flatten()[self.rank::self.world_size] for m in (0, 1)]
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
                where = "storage" if self.world_size == 1 else f"rank {self.rank}'s shard of {self.world_size}"
                other = 1.0 if m == 0 else 0.0
                raise ValueError(f"no samples of mode {m} in {where}, but the balanced batch asks for {k} (ratio "
                                 f"{self.ratio}): a buffer of one mode trains with uniform batches (TrainConfig("
                                 f"balanced=False), recipes/train.py --no-bbs) or ratio {other} (--bbs-ratio {other})")
            pick = torch.randint(0, idx.numel(), (k,), generator=self._rng)
            parts.append(idx[pick])
        self._draws += 1
        return torch.cat(parts), {}

    def _empty(self) -> None:
        self._cached_len = -1
        self._by_mode = []

    def state_dict(self) -> dict[str, Any]:
        return {"mode_key": self.mode_key, "ratio": self.ratio, "draws": self._draws, "rank": self.rank,
                "world_size": self.world_size}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.mode_key = state_dict["mode_key"]
        self.ratio = float(state_dict["ratio"])
        self._draws = int(state_dict.get("draws", 0))
        self.rank = int(state_dict.get("rank", 0))
        self.world_size = int(state_dict.get("world_size", 1))
        self._cached_len = -1

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path / self._file_name(), self.state_dict())

    def loads(self, path) -> None:
        self.load_state_dict(json.loads((Path(path) / self._file_name()).read_text()))

    def _file_name(self) -> str:
        """One file per rank, so the ranks of a data-parallel run do not overwrite each other."""
        return "balanced_sampler.json" if self.world_size == 1 else f"balanced_sampler_rank{self.rank}.json"
