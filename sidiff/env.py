"""``PegInHoleEnv``: the TorchRL environment over N peg-in-hole worlds (paper Sec. IV).

Keys (all with leading dimension ``num_envs``; frames in docs/frames.md):

| key | shape | dtype | meaning |
|---|---|---|---|
| ``observation`` | (n, 36) | float32 | the 36-D model input (SPEC order), E frame, SI units |
| ``mode`` | (n, 1) | int64 | 0 = search, 1 = insertion |
| ``z_disp`` | (n, 1) | float32 | TCP displacement into the hole since the trial's start [m] |
| ``wrench_ext`` / ``wrench_in`` / ``wrench_res`` | (n, 6) | float32 | tau_ext, tau_in, F_res = F_in + F_ext [N, N m] |
| ``wrench_ext_mean`` | (n, 6) | float32 | tau_ext averaged over the tick's 1 kHz steps [N, N m] |
| ``time`` | (n, 1) | float32 | time since the trial's start [s] |
| ``success`` | (n, 1) | bool | reached the insertion depth |
| ``action`` | (n, 6) | float32 | F_ff [N, N m] in E, held for ``decimation`` 1 kHz steps through the low-pass filter |
| ``reward`` | (n, 1) | float32 | progress into the hole per tick / insertion depth, +1 on success |
| ``done``, ``terminated``, ``truncated`` | (n, 1) | bool | success terminates; 6 s or a blow-up truncates |

Reset inputs (optional, in the reset TensorDict): ``offset`` (n, 2) [m], the x-y misalignment per world
(evaluation); without it offsets are drawn uniformly over the disk of radius ``max_offset``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from sidiff.config import SceneConfig
from sidiff.placement import sample_offsets
from sidiff.sim import PegInHoleSim
from sidiff.sim_warp import GRAPH_MODES, PegInHoleSimWarp

__all__ = ["PegInHoleEnv", "SEARCH", "INSERTION"]

SEARCH, INSERTION = 0, 1
_SCHEDULES = ("two_stage", "single_stage", "search_only")


class PegInHoleEnv(EnvBase):
    """N peg-in-hole worlds as a TorchRL ``EnvBase`` with ``batch_size=[num_envs]``.

    Args:
        shape: shape spec name (``envs/shapes``). clearance: override [m] (default: the spec's).
        num_envs: worlds. device: ``"cpu"`` or ``"cuda[:k]"``; the env's tensors live there. seed:
            placement RNG seed.
        backend: ``"auto"`` (MuJoCo C on the CPU, MuJoCo Warp on CUDA), ``"mujoco"`` or ``"warp"``
            (MuJoCo Warp also runs on Warp's CPU device, slowly: how the tests check it).
        graph: MuJoCo Warp on CUDA only: ``"auto"``, ``"whole"``, ``"split"`` or ``"off"``, how a step
            uses CUDA graphs (:class:`~sidiff.sim_warp.PegInHoleSimWarp`).
        schedule: ``"two_stage"`` (SI-Diff: search until the z displacement reaches ``switch_depth``,
            then mode 1 with the desired pose shifted by ``-(insertion_depth - switch_depth)``) or
            ``"single_stage"`` (TacDiffusion baseline: mode 1 throughout, desired pose at
            ``start - single_stage_depth``) or ``"search_only"`` (search demonstrations: mode 0
            throughout; success, and the end of the trial, once the z displacement has stayed at or
            beyond ``switch_depth`` for ``switch_hold`` seconds).
        switch_hold: time the peg must stay past ``switch_depth`` before the stage switch [s]
            (0: switch at once, as SI-Diff executes; 0.25 s reproduces Algorithm 1's hold in demos).
        switch_depth: z displacement of the mode switch [m] (3 mm).
        max_time: trial cut-off [s] (6 s); a trial without success by then is truncated.
        max_offset: radius of the sampled misalignment [m] (5 mm).
        success_tolerance: success once z_disp >= insertion_depth - tolerance [m] (0.5 mm): the
            impedance law approaches its desired pose asymptotically.
        decimation: 1 kHz steps per env step (default: ``[controller].decimation``, 10 = 100 Hz).
        scene_cfg: scene config override.
    """

    batch_locked = True

    def __init__(self, shape: str = "cuboid", *, clearance: float | None = None, num_envs: int = 1,
                 device: str | torch.device = "cpu", seed: int = 0, schedule: str = "two_stage",
                 switch_depth: float = 3.0e-3, max_time: float = 6.0, max_offset: float = 5.0e-3,
                 success_tolerance: float = 5.0e-4, decimation: int | None = None, switch_hold: float = 0.0,
                 scene_cfg: SceneConfig | None = None, backend: str = "auto", graph: str = "auto") -> None:
        device = torch.device(device)
        if backend == "auto":
            backend = "mujoco" if device.type == "cpu" else "warp"
        if backend not in ("mujoco", "warp"):
            raise ValueError(f"backend must be 'auto', 'mujoco' or 'warp', got {backend!r}")
        if backend == "mujoco" and device.type != "cpu":
            raise ValueError(f"the MuJoCo C backend runs on the CPU, not on {device}; use backend='warp'")
        if graph not in GRAPH_MODES:
            raise ValueError(f"graph must be one of {GRAPH_MODES}, got {graph!r}")
        if schedule not in _SCHEDULES:
            raise ValueError(f"schedule must be one of {_SCHEDULES}, got {schedule!r}")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        for name, val in (("max_time", max_time), ("switch_depth", switch_depth), ("max_offset", max_offset)):
            if not (isinstance(val, (int, float)) and val > 0):
                raise ValueError(f"{name} must be positive, got {val!r}")
        if not (isinstance(switch_hold, (int, float)) and switch_hold >= 0):
            raise ValueError(f"switch_hold must be >= 0, got {switch_hold!r}")
        if decimation is not None and (not isinstance(decimation, int) or decimation < 1):
            raise ValueError(f"decimation must be a positive int, got {decimation!r}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.backend = backend
        if backend == "warp":
            self.sim = PegInHoleSimWarp(shape, clearance=clearance, num_envs=num_envs, device=str(device),
                                        scene_cfg=scene_cfg, graph=graph)
        else:
            self.sim = PegInHoleSim(shape, clearance=clearance, num_envs=num_envs, scene_cfg=scene_cfg)
        spec = self.sim.spec
        if schedule == "two_stage" and switch_depth >= spec.insertion_depth:
            raise ValueError(f"switch_depth {switch_depth} m must be below the insertion depth "
                             f"{spec.insertion_depth} m of {spec.name!r}")
        self.num_envs = num_envs
        self.schedule = schedule
        self.switch_depth = float(switch_depth)
        self.switch_hold = float(switch_hold)
        self.max_time = float(max_time)
        self.max_offset = float(max_offset)
        self.success_depth = spec.insertion_depth - success_tolerance
        self.decimation = decimation or self.sim.cfg.controller.decimation
        self._rng = torch.Generator().manual_seed(seed)
        n = num_envs
        dev, fdt = self.sim.p_des.device, self.sim.p_des.dtype  # float64 on MuJoCo C, float32 on Warp
        self._mode = torch.full((n,), INSERTION if schedule == "single_stage" else SEARCH, dtype=torch.long,
                                device=dev)
        self._start_z = torch.zeros(n, dtype=fdt, device=dev)
        self._z_prev = torch.zeros(n, dtype=fdt, device=dev)
        self._success = torch.zeros(n, dtype=torch.bool, device=dev)
        self._reached = torch.full((n,), float("inf"), dtype=fdt, device=dev)  # time z first passed switch_depth
        self.recorder = None
        self._make_specs()

    def attach_recorder(self, recorder) -> None:
        """Log every step of the recorder's worlds (a :class:`sidiff.viz.EpisodeRecorder` on this env's
        sim) with outcomes, also when a collector drives the env. ``None`` detaches it."""
        if recorder is not None and self.backend != "mujoco":
            raise ValueError("recording needs the MuJoCo C backend (per-world MjData); this env uses MuJoCo Warp")
        if recorder is not None and recorder.sim is not self.sim:
            raise ValueError("the recorder must record this env's simulation (EpisodeRecorder(path, env.sim, ...))")
        self.recorder = recorder

    # -- specs ------------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n = self.num_envs
        f32 = torch.float32
        self.observation_spec = Composite(
            observation=Unbounded((n, 36), dtype=f32),
            mode=Categorical(2, (n, 1), dtype=torch.int64),
            z_disp=Unbounded((n, 1), dtype=f32),
            wrench_ext=Unbounded((n, 6), dtype=f32),
            wrench_ext_mean=Unbounded((n, 6), dtype=f32),
            wrench_in=Unbounded((n, 6), dtype=f32),
            wrench_res=Unbounded((n, 6), dtype=f32),
            time=Unbounded((n, 1), dtype=f32),
            success=Categorical(2, (n, 1), dtype=torch.bool),
            shape=(n,),
        )
        # Bounded only so that random policies draw sensible wrenches; the env accepts any finite F_ff.
        self.action_spec = Bounded(low=-10.0, high=10.0, shape=(n, 6), dtype=f32)
        self.reward_spec = Unbounded((n, 1), dtype=f32)
        self.done_spec = Composite(
            done=Categorical(2, (n, 1), dtype=torch.bool),
            terminated=Categorical(2, (n, 1), dtype=torch.bool),
            truncated=Categorical(2, (n, 1), dtype=torch.bool),
            shape=(n,),
        )

    # -- helpers ----------------------------------------------------------------------------------
    def _z_disp(self, tcp_z: torch.Tensor) -> torch.Tensor:
        return self._start_z - tcp_z

    def _obs_td(self, tcp_z: torch.Tensor) -> TensorDict:
        sig = self.sim.signals
        n = self.num_envs
        f32 = torch.float32
        if sig is None:
            zeros = torch.zeros(n, 6, dtype=f32, device=self.sim.p_des.device)
            ext = inn = zeros
        else:  # copies: the sim updates its buffers in place (and a CUDA graph replays into them)
            ext, inn = sig.f_ext.to(f32, copy=True), sig.f_in.to(f32, copy=True)
        return TensorDict({
            "observation": self.sim.observation().to(f32),
            "mode": self._mode[:, None].clone(),
            "z_disp": self._z_disp(tcp_z)[:, None].to(f32),
            "wrench_ext": ext, "wrench_in": inn, "wrench_res": inn + ext,
            "wrench_ext_mean": self.sim.f_ext_mean.to(f32, copy=True),
            "time": self.sim.time[:, None].to(f32, copy=True),
            "success": self._success[:, None].clone(),
        }, batch_size=self.batch_size)

    # -- EnvBase ----------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        mask = None
        offsets = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict["_reset"].reshape(n).to(self.sim.p_des.device, torch.bool)
            if "offset" in tensordict.keys():
                offsets = tensordict["offset"]
                if tuple(offsets.shape) != (n, 2) or not bool(torch.isfinite(offsets).all()):
                    raise ValueError(f"reset 'offset' must be a finite ({n}, 2) tensor [m], got shape "
                                     f"{tuple(offsets.shape)}")
                too_far = offsets.norm(dim=1) > 0.02
                if bool(too_far.any()):
                    worlds = torch.nonzero(too_far).flatten().tolist()
                    raise ValueError(f"reset 'offset' beyond 20 mm for worlds {worlds}")
                offsets = offsets.to(torch.float64)
        if mask is None:
            mask = torch.ones(n, dtype=torch.bool, device=self.sim.p_des.device)
        if offsets is None:
            offsets = sample_offsets(n, self.max_offset, self._rng)
        self.sim.reset(offsets, mask=mask)
        p, _ = self.sim.tcp_pose()
        if self.schedule == "single_stage":
            self.sim.shift_desired_along_z(-self.sim.spec.single_stage_depth, mask=mask)
        self._mode = torch.where(mask, INSERTION if self.schedule == "single_stage" else SEARCH, self._mode)
        self._start_z = torch.where(mask, p[:, 2], self._start_z)
        self._z_prev = torch.where(mask, 0.0, self._z_prev)
        self._success = self._success & ~mask
        self._reached = torch.where(mask, float("inf"), self._reached)
        out = self._obs_td(p[:, 2])
        false = torch.zeros(n, 1, dtype=torch.bool, device=self.sim.p_des.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"]
        n = self.num_envs
        if tuple(action.shape) != (n, 6):
            raise ValueError(f"action must have shape ({n}, 6), got {tuple(action.shape)}")
        self.sim.policy_step(action, self.decimation)  # validated there, cast to the sim's dtype
        p, _ = self.sim.tcp_pose()
        z = self._z_disp(p[:, 2])
        t = self.sim.time
        self._reached = torch.where(torch.isinf(self._reached) & (z >= self.switch_depth), t, self._reached)
        held = t - self._reached >= self.switch_hold - 1e-9
        if self.schedule == "two_stage":
            switch = (self._mode == SEARCH) & held  # masked updates: no host sync on the hot path
            self.sim.shift_desired_along_z(-(self.sim.spec.insertion_depth - self.switch_depth), mask=switch)
            self._mode = torch.where(switch, INSERTION, self._mode)
        reached = held if self.schedule == "search_only" else z >= self.success_depth
        newly = reached & ~self._success
        self._success = self._success | newly
        reward = (z - self._z_prev) / self.sim.spec.insertion_depth + newly.to(z.dtype)
        self._z_prev = z
        blown = self.sim.blown_up.clone()
        terminated = self._success.clone()
        truncated = ((self.sim.time >= self.max_time - 1e-9) | blown) & ~terminated
        out = self._obs_td(p[:, 2])
        if self.recorder is not None:
            rec = self.recorder
            rec.log_tick(float(self.sim.time[rec.worlds[0]]), mode=out["mode"], z_disp=out["z_disp"])
            for w in rec.worlds:
                if bool(terminated[w] | truncated[w]):
                    rec.log_outcome(float(self.sim.time[w]), w, bool(terminated[w]))
        out.update({
            "reward": reward[:, None].to(torch.float32),
            "terminated": terminated[:, None],
            "truncated": truncated[:, None],
            "done": (terminated | truncated)[:, None],
        })
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = torch.Generator().manual_seed(0 if seed is None else int(seed))
