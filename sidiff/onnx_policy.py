"""A user's policy given as an ONNX file with the TacDiffusion interface, run through onnxruntime.

Interface: the graph takes the 36-D observation (N, 36) float32 and returns F_ff (N, 6) float32, the whole
sampling chain inside the graph. A graph with a second input gets standard-normal noise of that input's
shape each call (``N`` for its first dimension), drawn from the policy's own seeded generator, so a run is
reproducible. Needs the optional extra: ``pip install -e ".[onnx]"``.

Frames and signs. sidiff's observation is docs/frames.md's: 18 values now, then the same 18 from 7 ms
earlier, each ``[f_ext (3), m_ext (3), f_in (3), m_in (3), v (3), w (3)]`` in the EE frame, f_ext > 0
along z when the peg presses on the hole. Another convention maps in through :class:`OnnxMapping`: the
graph sees ``obs[:, obs_order] * obs_sign`` and sidiff applies ``out[:, action_order] * action_sign`` as
F_ff (EE frame, F_ff,z < 0 presses). The mapping is given in Python or in a sidecar TOML file next to the
model (``model.onnx.toml``)::

    schedule = "single_stage"          # or "two_stage" (the env's stage switch; the graph sees no mode)
    [observation]
    order = [0, 1, 2, ...]             # 36 indices into sidiff's observation (default: identity)
    sign = [1.0, 1.0, -1.0, ...]       # 36 factors (default: all 1)
    [action]
    order = [0, 1, 2, 3, 4, 5]
    sign = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from sidiff.layout import ACT_DIM, OBS_DIM

__all__ = ["OnnxMapping", "OnnxPolicy", "load_mapping"]


@dataclass(frozen=True)
class OnnxMapping:
    """Index order and sign factors between sidiff's observation/F_ff and a graph's (identity by default);
    ``schedule``: the env schedule the policy runs under."""

    obs_order: tuple[int, ...] = tuple(range(OBS_DIM))
    obs_sign: tuple[float, ...] = (1.0,) * OBS_DIM
    action_order: tuple[int, ...] = tuple(range(ACT_DIM))
    action_sign: tuple[float, ...] = (1.0,) * ACT_DIM
    schedule: str = "single_stage"

    def __post_init__(self) -> None:
        for name, vals, n, is_index in (("obs_order", self.obs_order, OBS_DIM, True),
                                        ("obs_sign", self.obs_sign, OBS_DIM, False),
                                        ("action_order", self.action_order, ACT_DIM, True),
                                        ("action_sign", self.action_sign, ACT_DIM, False)):
            if len(vals) != n:
                raise ValueError(f"OnnxMapping.{name} needs {n} values, got {len(vals)}")
            if is_index and not all(isinstance(v, int) and 0 <= v < n for v in vals):
                raise ValueError(f"OnnxMapping.{name}: indices must be integers in [0, {n}), got {list(vals)}")
            if not is_index and not all(isinstance(v, (int, float)) and v == v for v in vals):
                raise ValueError(f"OnnxMapping.{name}: factors must be numbers, got {list(vals)}")
        from sidiff.env import SCHEDULES  # noqa: PLC0415

        if self.schedule not in SCHEDULES:
            raise ValueError(f"OnnxMapping.schedule must be one of {SCHEDULES}, got {self.schedule!r}")


def load_mapping(model: str | Path) -> OnnxMapping:
    """The mapping of ``model``'s sidecar ``<model>.toml`` (identity without one). Errors name the file."""
    side = Path(str(model) + ".toml")
    if not side.is_file():
        return OnnxMapping()
    try:
        raw = tomllib.loads(side.read_text())
        obs, act = raw.get("observation", {}), raw.get("action", {})
        d = OnnxMapping()
        return OnnxMapping(obs_order=tuple(obs.get("order", d.obs_order)), obs_sign=tuple(obs.get("sign", d.obs_sign)),
                           action_order=tuple(act.get("order", d.action_order)),
                           action_sign=tuple(act.get("sign", d.action_sign)), schedule=raw.get("schedule", d.schedule))
    except (tomllib.TOMLDecodeError, ValueError, TypeError) as exc:
        raise ValueError(f"{side}: {exc}") from exc


class OnnxPolicy(TensorDictModuleBase):
    """An ONNX policy as a TensorDict module: in_keys ``observation`` (N, 36), out_key ``action`` (N, 6)."""

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(self, model: str | Path, mapping: OnnxMapping | None = None, *, seed: int = 0,
                 providers: tuple[str, ...] = ("CPUExecutionProvider",)) -> None:
        super().__init__()
        try:
            import onnxruntime as ort  # noqa: PLC0415
        except ImportError as exc:  # pragma: no cover - the optional extra
            raise ImportError("an ONNX policy needs onnxruntime: pip install -e \".[onnx]\"") from exc
        path = Path(model)
        if not path.is_file():
            raise FileNotFoundError(f"ONNX policy {str(path)!r} does not exist")
        self.mapping = mapping or load_mapping(path)
        self.session = ort.InferenceSession(str(path), providers=list(providers))
        inputs = self.session.get_inputs()
        if not 1 <= len(inputs) <= 2:
            raise ValueError(f"{path}: expected 1 input (observation) or 2 (observation, noise), got {len(inputs)}")
        self._obs_name = inputs[0].name
        self._noise = inputs[1] if len(inputs) == 2 else None
        self._gen = torch.Generator().manual_seed(seed)
        m = self.mapping
        self._obs_order = torch.tensor(m.obs_order)
        self._obs_sign = torch.tensor(m.obs_sign, dtype=torch.float32)
        self._act_order = torch.tensor(m.action_order)
        self._act_sign = torch.tensor(m.action_sign, dtype=torch.float32)
        self.path = path

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td["observation"]
        if obs.shape[-1] != OBS_DIM:
            raise ValueError(f"OnnxPolicy: observation must be (N, {OBS_DIM}), got {tuple(obs.shape)}")
        x = (obs.detach().to("cpu", torch.float32)[:, self._obs_order] * self._obs_sign).numpy()
        feed = {self._obs_name: x}
        if self._noise is not None:
            shape = [x.shape[0] if not isinstance(s, int) or i == 0 else s for i, s in enumerate(self._noise.shape)]
            feed[self._noise.name] = torch.randn(shape, generator=self._gen).numpy()
        out = torch.from_numpy(self.session.run(None, feed)[0]).to(torch.float32)
        if out.shape != (x.shape[0], ACT_DIM):
            raise ValueError(f"{self.path}: the graph returned {tuple(out.shape)}, expected ({x.shape[0]}, {ACT_DIM})")
        if not bool(torch.isfinite(out).all()):
            raise ValueError(f"{self.path}: the graph returned a non-finite F_ff")
        act = out[:, self._act_order] * self._act_sign
        td.set("action", act.to(obs.device))
        return td
