"""Demonstration buffers: the TensorDict replay buffer on disk and its schema check.

Schema (flat, one item per control step): ``observation`` (36,) float32 in the order of :mod:`sidiff.layout`
(docs/frames.md), ``action`` (6,) float32 = F_ff [N, N m] in E, ``mode`` () int64 (0 search, 1 insertion),
``episode`` () int64, ``time`` () float32 [s].
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from sidiff.layout import ACT_DIM, OBS_DIM

__all__ = ["SCHEMA", "DatasetError", "make_buffer", "save_buffer", "load_buffer", "synthetic_two_mode", "file_sha256",
           "write_json_atomic", "select_modes"]

FORMAT_VERSION = 1

SCHEMA = {"observation": ((OBS_DIM,), torch.float32), "action": ((ACT_DIM,), torch.float32), "mode": ((), torch.int64),
          "episode": ((), torch.int64), "time": ((), torch.float32)}


class DatasetError(ValueError):
    """A demonstration buffer is missing, truncated or does not follow the schema."""


def make_buffer(max_size: int, scratch_dir: str | Path | None = None, *, sampler=None, batch_size: int | None = None,
                seed: int | None = None):
    """A ``TensorDictReplayBuffer`` over a ``LazyMemmapStorage`` (on disk when ``scratch_dir``)."""
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer  # noqa: PLC0415

    storage = LazyMemmapStorage(max_size, scratch_dir=None if scratch_dir is None else str(scratch_dir))
    kw = {} if sampler is None else {"sampler": sampler}
    rb = TensorDictReplayBuffer(storage=storage, batch_size=batch_size, **kw)
    if seed is not None:
        rb.set_rng(torch.Generator().manual_seed(seed))
    return rb


def check_schema(td: TensorDict, where: str = "buffer") -> None:
    for key, (shape, dtype) in SCHEMA.items():
        if key not in td.keys():
            raise DatasetError(f"{where}: missing key {key!r}; expected keys {sorted(SCHEMA)}")
        val = td[key]
        if tuple(val.shape[1:]) != shape:
            raise DatasetError(f"{where}: {key!r} has item shape {tuple(val.shape[1:])}, expected {shape}")
        if val.dtype != dtype:
            raise DatasetError(f"{where}: {key!r} has dtype {val.dtype}, expected {dtype}")
    modes = td["mode"]
    if bool(((modes < 0) | (modes > 1)).any()):
        raise DatasetError(f"{where}: mode values {modes.unique().tolist()} outside {{0, 1}}")
    if not bool(torch.isfinite(td["observation"]).all() and torch.isfinite(td["action"]).all()):
        raise DatasetError(f"{where}: non-finite observations or actions")


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file (read in 8 MiB blocks)."""
    import hashlib  # noqa: PLC0415

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 23), b""):
            h.update(block)
    return h.hexdigest()


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file named after this process and a rename: a kill
    leaves the old file or the new one, never a cut one, and two processes writing the same file at once
    leave one whole version (not an interleaving of the two)."""
    import os  # noqa: PLC0415

    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def write_json_atomic(path: str | Path, obj, indent: int | None = None) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (``write_text_atomic``)."""
    import json  # noqa: PLC0415

    return write_text_atomic(path, json.dumps(obj, indent=indent))


def save_buffer(rb, path: str | Path, **extra) -> Path:
    """Dump ``rb`` to ``path`` (``rb.dumps``) with a ``sidiff_buffer.json`` sidecar: format version,
    capacity, item count, schema and ``extra`` (e.g. per-episode bookkeeping)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if len(rb):  # an empty buffer is only its sidecar (nothing was kept yet)
        check_schema(rb.storage[: len(rb)], "buffer to save")
        rb.dumps(str(path))
    sums = {key: file_sha256(path / "storage" / f"{key}.memmap") for key in SCHEMA} if len(rb) else {}
    meta = {"format_version": FORMAT_VERSION, "max_size": int(rb.storage.max_size), "len": len(rb),
            "schema": {k: list(v[0]) for k, v in SCHEMA.items()}, "sha256": sums, **extra}
    write_json_atomic(path / "sidiff_buffer.json", meta, indent=2)
    return path


def load_buffer(path: str | Path, *, sampler=None, batch_size: int | None = None, seed: int | None = None):
    """Load a buffer written by :func:`save_buffer` and check it; raises ``DatasetError`` saying what
    is wrong with a missing, truncated or malformed one."""
    import json  # noqa: PLC0415

    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"no replay buffer at {path}")
    sidecar = path / "sidiff_buffer.json"
    if not sidecar.is_file():
        raise DatasetError(f"{path} is not a sidiff demonstration buffer (no sidiff_buffer.json)")
    try:
        info = json.loads(sidecar.read_text())
        max_size, length = int(info["max_size"]), int(info["len"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{sidecar}: damaged sidecar ({type(exc).__name__}: {exc}); cut short?") from exc
    if info.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: buffer format version {info.get('format_version')!r}, expected {FORMAT_VERSION}")
    if length == 0:
        raise DatasetError(f"{path}: the buffer is empty (no episode was kept)")
    for key, (shape, dtype) in SCHEMA.items():
        f = path / "storage" / f"{key}.memmap"
        want = max_size * int(torch.Size(shape).numel()) * torch.empty((), dtype=dtype).element_size()
        if not f.is_file():
            raise DatasetError(f"{path}: storage file for {key!r} is missing")
        if f.stat().st_size < want:
            raise DatasetError(f"{path}: {f.name} holds {f.stat().st_size} bytes, expected {want}; truncated?")
        expected = info.get("sha256", {}).get(key)
        if expected is not None and file_sha256(f) != expected:
            raise DatasetError(f"{f}: checksum mismatch (the file changed after it was saved: corrupted?)")
    rb = make_buffer(max_size, sampler=sampler, batch_size=batch_size, seed=seed)
    try:
        rb.loads(str(path))
        data = rb.storage[: len(rb)]
    except Exception as exc:  # noqa: BLE001 - any reader failure means a damaged dump
        raise DatasetError(f"{path}: cannot read the buffer ({type(exc).__name__}: {exc}); truncated?") from exc
    if len(rb) != length:
        raise DatasetError(f"{path}: holds {len(rb)} items, its sidecar says {length}; truncated?")
    check_schema(data, str(path))
    return rb


def synthetic_two_mode(n: int, *, seed: int = 0, noise: float = 0.05) -> TensorDict:
    """A two-mode dataset whose action depends on the observation differently in each mode:
    mode 0: a = [2 o0, -o1, 3, 0, 0, 0]; mode 1: a = [-2 o0, o1, -3, o2, 0, 0] (+ noise). ``n`` >= 2."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"synthetic_two_mode needs n >= 2 samples (one per mode), got {n!r}")
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS_DIM, generator=g)
    mode = (torch.arange(n) % 2).long()
    a0 = torch.stack([2 * obs[:, 0], -obs[:, 1], torch.full((n,), 3.0), 0 * obs[:, 0], 0 * obs[:, 0],
                      0 * obs[:, 0]], 1)
    a1 = torch.stack([-2 * obs[:, 0], obs[:, 1], torch.full((n,), -3.0), obs[:, 2], 0 * obs[:, 0],
                      0 * obs[:, 0]], 1)
    act = torch.where(mode[:, None] == 0, a0, a1) + noise * torch.randn(n, ACT_DIM, generator=g)
    return TensorDict({"observation": obs, "action": act, "mode": mode, "episode": torch.arange(n) // 100,
                       "time": torch.zeros(n)}, batch_size=[n])


def select_modes(data, modes) -> TensorDict:
    """The samples of ``data`` (a TensorDict of samples or a replay buffer) whose ``mode`` is in ``modes``,
    as a TensorDict (M, ...). Raises :class:`DatasetError` naming the modes when none is left."""
    if not isinstance(data, TensorDict):
        data = data.storage[: len(data.storage)]
    keep = torch.isin(data["mode"].reshape(-1).long(), torch.tensor(sorted(set(modes)), dtype=torch.long))
    if not bool(keep.any()):
        raise DatasetError(f"no samples of modes {sorted(set(modes))} in the data (modes present: "
                           f"{sorted(set(data['mode'].reshape(-1).tolist()))})")
    return data[keep]
