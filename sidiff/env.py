"""``PegInHoleEnv``: the TorchRL environment over N peg-in-hole worlds (paper Sec. IV).

Keys (all with leading dimension ``num_envs``; names in :mod:`sidiff.layout`, frames in docs/frames.md):

| key | shape | dtype | meaning |
|---|---|---|---|
| ``observation`` | (n, 36) | float32 | the 36-D model input (order of :mod:`sidiff.layout`), E frame, SI units |
| ``mode`` | (n, 1) | int64 | 0 = search, 1 = insertion |
| ``z_disp`` | (n, 1) | float32 | TCP displacement into the hole since the trial's start [m] |
| ``wrench_ext`` / ``wrench_in`` / ``wrench_res`` | (n, 6) | float32 | tau_ext, tau_in, F_res = F_in + F_ext [N, N m] |
| ``wrench_ext_mean`` | (n, 6) | float32 | tau_ext averaged over the tick's 1 kHz steps [N, N m] |
| ``wrench_ext_raw`` | (n, 6) | float32 | the contact wrench itself, before the sensor model [N, N m] |
| ``pose_error`` | (n, 5) | float32 | the trial's pose errors [rad]: grasp tilt x, y, hole tilt x, y, hole yaw |
| ``reflex`` | (n, 1) | bool | the Franka-like reflex stopped the trial (sensed wrench or joint speed beyond limits) |
| ``tip_pose`` | (n, 6) | float32 | peg tip centre from the hole's top-surface centre, B [m]; E's rotation vector |
| ``time`` | (n, 1) | float32 | time since the trial's start [s] |
| ``success`` | (n, 1) | bool | reached the insertion depth |
| ``trial`` | (n, 1) | int64 | id of the world's current trial (``trial_seed`` given), else -1 |
| ``action`` | (n, 6) | float32 | F_ff [N, N m] in E, held for ``decimation`` 1 kHz steps through the low-pass filter |
| ``reward`` | (n, 1) | float32 | progress into the hole per tick / insertion depth, +1 on success |
| ``done``, ``terminated``, ``truncated`` | (n, 1) | bool | success terminates; cut-off, reflex, blow-up truncate |

The task (switch depth and hold, cut-off, success tolerance, offset range) is one
:class:`~sidiff.config.TaskConfig` (``envs/task.toml``). Reset inputs (optional, in the reset TensorDict):
``offset`` (n, 2) [m], the x-y misalignment per world (evaluation); without it offsets are drawn uniformly
over the disk of radius ``task.max_offset``. ``reset_pose_error`` (n, 5) [rad], the trial's pose errors; without it
they are drawn from the scene's ``[pose_error]`` (:func:`sidiff.placement.sample_pose_errors`).
``reset_trial`` (n,) or (n, 1) int64 >= 0, the ids of the trials the reset worlds start (needs ``trial_seed``):
what evaluation gives with its own offsets, so that the trials are numbered as in collection.

Insertion along z (``task.insertion_z``): ``"impedance"`` keeps Eq. 2 with the desired pose shifted into the
hole; ``"feedforward"`` sets the z stiffness to 0 from the switch (from the start on the single-stage
schedule), so that the push is the policy's F_ff,z alone, as the real 1kHz-BT expert ran.

Trial ids (``trial_seed``): world i runs trials ``trial_offset + i + j * trial_stride`` (j = 0, 1, ...,
from the first id >= ``trial_start``), one per reset, and trial k's misalignment is drawn from its own
generator, seeded by ``(trial_seed, k)`` (:func:`sidiff.placement.trial_generator`), and so are its pose
errors. Its sensor noise comes from its own stream too (:func:`sidiff.placement.noise_seed` of
``(trial_seed, k)``; on the CPU, where each world has its own generator), and a randomized teacher draws its
parameters from ``(seed, k)``. A trial is then the same whichever world runs it, whenever, and however many
worlds run beside it: collection keeps trials by id and resumes exactly (:mod:`sidiff.collection`), and an
evaluation gives the same trials for any ``--num-envs``.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from sidiff import layout as L
from sidiff.config import SceneConfig, TaskConfig, load_task_config
from sidiff.layout import INSERTION, SEARCH
from sidiff.placement import noise_seed, sample_offsets, sample_pose_errors, trial_generator
from sidiff.sim import GRAPH_MODES, PegInHoleSim, resolve_backend

__all__ = ["PegInHoleEnv", "SEARCH", "INSERTION", "SCHEDULES"]

#: How a trial is staged (:class:`PegInHoleEnv`).
SCHEDULES = ("two_stage", "single_stage", "search_only")


class PegInHoleEnv(EnvBase):
    """N peg-in-hole worlds as a TorchRL ``EnvBase`` with ``batch_size=[num_envs]``.

    Args:
        shape: shape spec name (``envs/shapes``) or spec file. clearance: override [m] (default: the spec's).
        num_envs: worlds. device: ``"cpu"`` or ``"cuda[:k]"``; the env's tensors live there. seed:
            placement RNG seed.
        backend: ``"auto"`` (MuJoCo C on the CPU, MuJoCo Warp on CUDA), ``"mujoco"`` or ``"warp"``
            (MuJoCo Warp also runs on Warp's CPU device, slowly: how the tests check it).
        graph: MuJoCo Warp on CUDA only: ``"auto"``, ``"whole"``, ``"split"`` or ``"off"``, how a step
            uses CUDA graphs (:mod:`sidiff.sim.graphs`).
        fused: MuJoCo Warp only: the controller and sensing as two Warp kernels a physics step
            (:mod:`sidiff.sim.fused`) instead of the torch step; the same equations in float32. ``None``
            (the default): on MuJoCo Warp on CUDA, not elsewhere (:func:`sidiff.sim.core.resolve_fused`).
        newton_fk: MuJoCo Warp only: keep Newton's forward kinematics after every physics step (its body
            poses, which the env never reads; default ``False``, skipped: :class:`~sidiff.sim.PegInHoleSim`).
        schedule: ``"two_stage"`` (SI-Diff: search until the z displacement reaches ``task.switch_depth``
            and has stayed there ``task.switch_hold``, then mode 1 with the desired position moved to the
            TCP's position at the switch and shifted by ``-(insertion_depth - switch_depth)`` along z_E;
            ``task.insertion_base``) or ``"single_stage"`` (TacDiffusion baseline: mode 1
            throughout, desired pose at ``start - single_stage_depth``) or ``"search_only"`` (search
            demonstrations: mode 0 throughout; success, and the end of the trial, once the z displacement
            has stayed at or beyond ``switch_depth`` for ``task.search_hold``).
        task: the task config (default ``envs/task.toml``).
        decimation: 1 kHz steps per env step (default: ``[controller].decimation``, 10 = 100 Hz).
        scene_cfg: scene config override.
        switch_depth, switch_hold, max_time, max_offset, success_tolerance: overrides of the task's
            fields of those names (``None``: the task's value).
        trial_seed, trial_offset, trial_stride, trial_start: per-trial placements (module docstring);
            ``trial_stride`` defaults to ``num_envs``.
    """

    batch_locked = True

    def __init__(self, shape: str = "cuboid", *, clearance: float | None = None, num_envs: int = 1,
                 device: str | torch.device = "cpu", seed: int = 0, schedule: str = "two_stage",
                 task: TaskConfig | None = None, decimation: int | None = None,
                 scene_cfg: SceneConfig | None = None, backend: str = "auto", graph: str = "auto",
                 switch_depth: float | None = None, switch_hold: float | None = None,
                 max_time: float | None = None, max_offset: float | None = None,
                 success_tolerance: float | None = None, trial_seed: int | None = None, trial_offset: int = 0,
                 trial_stride: int | None = None, trial_start: int = 0, fused: bool | None = None,
                 newton_fk: bool = False) -> None:
        backend = resolve_backend(backend, device)
        device = torch.device(device)
        if graph not in GRAPH_MODES:
            raise ValueError(f"graph must be one of {GRAPH_MODES}, got {graph!r}")
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if decimation is not None and (isinstance(decimation, bool) or not isinstance(decimation, int)
                                       or decimation < 1):
            raise ValueError(f"decimation must be a positive int, got {decimation!r}")
        overrides = {k: v for k, v in (("switch_depth", switch_depth), ("switch_hold", switch_hold),
                                       ("max_time", max_time), ("max_offset", max_offset),
                                       ("success_tolerance", success_tolerance)) if v is not None}
        self.task = task = dataclasses.replace(task or load_task_config(), **overrides)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.sim = PegInHoleSim(shape, clearance=clearance, num_envs=num_envs, scene_cfg=scene_cfg,
                                backend=backend, device=device, graph=graph, fused=fused, newton_fk=newton_fk)
        self.backend = backend
        spec = self.sim.spec
        if schedule == "two_stage" and task.switch_depth >= spec.insertion_depth:
            raise ValueError(f"task.switch_depth {task.switch_depth} m must be below the insertion depth "
                             f"{spec.insertion_depth} m of {spec.name!r}")
        self.num_envs = num_envs
        self.schedule = schedule
        self.switch_depth = float(task.switch_depth)
        self.switch_hold = float(task.search_hold if schedule == "search_only" else task.switch_hold)
        self.max_time = float(task.max_time)
        self.max_offset = float(task.max_offset)
        self.success_depth = spec.insertion_depth - task.success_tolerance
        self.decimation = decimation or self.sim.cfg.controller.decimation
        #: Length of one env step [s]: what a teacher's ``tick_dt`` must be.
        self.tick_dt = L.tick_seconds(self.sim.dt, self.decimation)
        self._rng = torch.Generator().manual_seed(seed)
        n = num_envs
        dev, fdt = self.sim.device, self.sim.dtype  # float64 on MuJoCo C, float32 on MuJoCo Warp
        self._mode = torch.full((n,), INSERTION if schedule == "single_stage" else SEARCH, dtype=torch.long,
                                device=dev)
        self._start_z = torch.zeros(n, dtype=fdt, device=dev)
        self._z_prev = torch.zeros(n, dtype=fdt, device=dev)
        self._success = torch.zeros(n, dtype=torch.bool, device=dev)
        self._reached = torch.full((n,), float("inf"), dtype=fdt, device=dev)  # time z first passed switch_depth
        self.trial_seed = trial_seed
        stride = num_envs if trial_stride is None else trial_stride
        for name, val in (("trial_offset", trial_offset), ("trial_stride", stride), ("trial_start", trial_start)):
            if isinstance(val, bool) or not isinstance(val, int) or val < (1 if name == "trial_stride" else 0):
                raise ValueError(f"{name} must be a {'positive' if name == 'trial_stride' else 'non-negative'} int, "
                                 f"got {val!r}")
        base = torch.arange(n, dtype=torch.long) + trial_offset
        skip = torch.clamp(torch.div(trial_start - base + stride - 1, stride, rounding_mode="floor"), min=0)
        self._next_trial = base + skip * stride  # host: the next id each world runs
        self._trial_stride = stride
        self._trial = torch.full((n,), -1, dtype=torch.long, device=dev)
        self._make_specs()

    def _check_trial_ids(self, value) -> torch.Tensor:
        """A reset's ``reset_trial`` as (n,) int64 on the host, checked."""
        n = self.num_envs
        if self.trial_seed is None:
            raise ValueError("reset 'reset_trial' needs an env with trial_seed (PegInHoleEnv(trial_seed=...))")
        ids = torch.as_tensor(value)
        if ids.dtype not in (torch.int32, torch.int64) or ids.numel() != n:
            raise ValueError(f"reset 'reset_trial' must be ({n},) or ({n}, 1) integer trial ids, got dtype "
                             f"{ids.dtype} shape {tuple(ids.shape)}")
        ids = ids.reshape(n).to("cpu", torch.long)
        if bool((ids < 0).any()):
            raise ValueError(f"reset 'reset_trial' must be >= 0, got {ids.tolist()}")
        return ids

    def _trial_offsets(self, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Misalignments (n, 2) [m] and pose errors (n, 5) [rad] of the next trial of every world in ``mask``
        (host bool), drawn from each trial's own generator; advances those worlds' trial ids."""
        n = self.num_envs
        off = torch.zeros(n, 2, dtype=torch.float64)
        err = torch.zeros(n, 5, dtype=torch.float64)
        ids = self._trial.cpu()
        for i in torch.nonzero(mask).flatten().tolist():
            k = int(self._next_trial[i])
            g = trial_generator(self.trial_seed, k)
            off[i] = sample_offsets(1, self.max_offset, g)[0]
            err[i] = sample_pose_errors(1, self.sim.cfg.pose_error, g)[0]
            ids[i] = k
            self._next_trial[i] = k + self._trial_stride
        self._trial.copy_(ids.to(self._trial.device))
        return off, err

    # -- specs ------------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n = self.num_envs
        f32 = torch.float32
        self.observation_spec = Composite(
            observation=Unbounded((n, L.OBS_DIM), dtype=f32),
            mode=Categorical(L.NUM_MODES, (n, 1), dtype=torch.int64),
            z_disp=Unbounded((n, 1), dtype=f32),
            wrench_ext=Unbounded((n, 6), dtype=f32),
            wrench_ext_mean=Unbounded((n, 6), dtype=f32),
            wrench_ext_raw=Unbounded((n, 6), dtype=f32),
            pose_error=Unbounded((n, 5), dtype=f32),
            reflex=Categorical(2, (n, 1), dtype=torch.bool),
            tip_pose=Unbounded((n, 6), dtype=f32),
            wrench_in=Unbounded((n, 6), dtype=f32),
            wrench_res=Unbounded((n, 6), dtype=f32),
            time=Unbounded((n, 1), dtype=f32),
            success=Categorical(2, (n, 1), dtype=torch.bool),
            trial=Unbounded((n, 1), dtype=torch.int64),
            shape=(n,),
        )
        # Bounded only so that random policies draw sensible wrenches; the env accepts any finite F_ff.
        self.action_spec = Bounded(low=-10.0, high=10.0, shape=(n, L.ACT_DIM), dtype=f32)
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

    def _obs_td(self, tcp: tuple[torch.Tensor, torch.Tensor]) -> TensorDict:
        """The observation keys from the sim's state; ``tcp``: the TCP pose (n, 3), (n, 3, 3) just computed."""
        sig = self.sim.signals
        n = self.num_envs
        f32 = torch.float32
        if sig is None:
            zeros = torch.zeros(n, 6, dtype=f32, device=self.sim.device)
            ext = inn = raw = zeros
        else:  # copies: the sim updates its buffers in place (and a CUDA graph replays into them)
            ext, inn = sig.f_ext.to(f32, copy=True), sig.f_in.to(f32, copy=True)
            raw = sig.f_ext_raw.to(f32, copy=True)
        return TensorDict({
            "observation": self.sim.observation().to(f32),
            "mode": self._mode[:, None].clone(),
            "z_disp": self._z_disp(tcp[0][:, 2])[:, None].to(f32),
            "wrench_ext": ext, "wrench_in": inn, "wrench_res": inn + ext,
            "wrench_ext_mean": self.sim.f_ext_mean.to(f32, copy=True),
            "wrench_ext_raw": raw,
            "pose_error": self.sim.pose_error.to(f32, copy=True),
            "reflex": self.sim.reflexed[:, None].clone(),
            "tip_pose": self.sim.tip_pose(tcp).to(f32),
            "time": self.sim.time[:, None].to(f32, copy=True),
            "success": self._success[:, None].clone(),
            "trial": self._trial[:, None].clone(),
        }, batch_size=self.batch_size)

    # -- EnvBase ----------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        mask = None
        offsets = pose_error = None
        ids = None
        if tensordict is not None:
            if "reset_trial" in tensordict.keys():
                ids = self._check_trial_ids(tensordict["reset_trial"])
            if "reset_pose_error" in tensordict.keys():
                pose_error = tensordict["reset_pose_error"].to(torch.float64)
            if "_reset" in tensordict.keys():
                mask = tensordict["_reset"].reshape(n).to(self.sim.device, torch.bool)
            if "offset" in tensordict.keys():
                offsets = tensordict["offset"]
                if not (offsets.is_floating_point() or offsets.dtype in (torch.int32, torch.int64)):
                    raise ValueError(f"reset 'offset' must be a real (n, 2) tensor [m], got dtype {offsets.dtype}")
                offsets = offsets.to(torch.float64)
                if tuple(offsets.shape) != (n, 2) or not bool(torch.isfinite(offsets).all()):
                    raise ValueError(f"reset 'offset' must be a finite ({n}, 2) tensor [m], got shape "
                                     f"{tuple(offsets.shape)}")
                too_far = offsets.norm(dim=1) > 0.02
                if bool(too_far.any()):
                    worlds = torch.nonzero(too_far).flatten().tolist()
                    raise ValueError(f"reset 'offset' beyond 20 mm for worlds {worlds}")
        if mask is None:
            mask = torch.ones(n, dtype=torch.bool, device=self.sim.device)
        if ids is not None:  # the caller numbers the trials: they start now, drawing what is not given
            self._next_trial = torch.where(mask.cpu(), ids, self._next_trial)
        if self.trial_seed is not None and (offsets is None or ids is not None):
            drawn_offsets, drawn = self._trial_offsets(mask.cpu())
            offsets = drawn_offsets if offsets is None else offsets
        else:
            if offsets is None:
                offsets = sample_offsets(n, self.max_offset, self._rng)
            drawn = sample_pose_errors(n, self.sim.cfg.pose_error, self._rng)
        pose_error = drawn if pose_error is None else pose_error
        self.sim.reset(offsets, mask=mask, pose_error=pose_error.to(self.sim.device, self.sim.dtype))
        if self.trial_seed is not None and self.sim.device.type == "cpu":  # each numbered trial's own noise
            trial = self._trial.cpu()
            numbered = mask.cpu() & (trial >= 0)
            if bool(numbered.any()):
                seeds = torch.tensor([noise_seed(self.trial_seed, int(k)) if k >= 0 else 0 for k in trial.tolist()],
                                     dtype=torch.long)
                self.sim.seed_noise(seeds, mask=numbered)
        tcp = self.sim.tcp_pose()
        p = tcp[0]
        if self.schedule == "single_stage":
            self.sim.shift_desired_along_z(-self.sim.spec.single_stage_depth, mask=mask)
            if self.task.insertion_z == "feedforward":
                self.zero_z_stiffness(mask)
        self._mode = torch.where(mask, INSERTION if self.schedule == "single_stage" else SEARCH, self._mode)
        self._start_z = torch.where(mask, p[:, 2], self._start_z)
        self._z_prev = torch.where(mask, 0.0, self._z_prev)
        self._success = self._success & ~mask
        self._reached = torch.where(mask, float("inf"), self._reached)
        out = self._obs_td(tcp)
        false = torch.zeros(n, 1, dtype=torch.bool, device=self.sim.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        if tensordict is not None and not bool(mask.all()):
            # TorchRL merges a partial reset into the input TensorDict and pads the keys it lacks with zeros:
            # give it the current state of every world, so the worlds not reset keep theirs
            for key, val in out.items():
                if key not in tensordict.keys():
                    tensordict.set(key, val.clone())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"]
        n = self.num_envs
        if tuple(action.shape) != (n, L.ACT_DIM):
            raise ValueError(f"action must have shape ({n}, {L.ACT_DIM}), got {tuple(action.shape)}")
        self.sim.policy_step(action, self.decimation)  # validated there, cast to the sim's dtype
        tcp = self.sim.tcp_pose()
        z = self._z_disp(tcp[0][:, 2])
        t = self.sim.time
        self._reached = torch.where(torch.isinf(self._reached) & (z >= self.switch_depth), t, self._reached)
        held = t - self._reached >= self.switch_hold - 1e-9
        if self.schedule == "two_stage":
            switch = (self._mode == SEARCH) & held  # masked updates: no host sync on the hot path
            shift = -(self.sim.spec.insertion_depth - self.switch_depth)
            if self.task.insertion_base == "current":  # the insertion start pose, shifted into the hole
                self.sim.rebase_desired(shift, mask=switch)
            else:
                self.sim.shift_desired_along_z(shift, mask=switch)
            if self.task.insertion_z == "feedforward":
                self.zero_z_stiffness(switch)
            self._mode = torch.where(switch, INSERTION, self._mode)
        reached = held if self.schedule == "search_only" else z >= self.success_depth
        newly = reached & ~self._success
        self._success = self._success | newly
        reward = (z - self._z_prev) / self.sim.spec.insertion_depth + newly.to(z.dtype)
        self._z_prev = z
        blown = self.sim.blown_up | self.sim.reflexed
        terminated = self._success.clone()
        truncated = ((self.sim.time >= self.max_time - 1e-9) | blown) & ~terminated
        out = self._obs_td(tcp)
        out.update({
            "reward": reward[:, None].to(torch.float32),
            "terminated": terminated[:, None],
            "truncated": truncated[:, None],
            "done": (terminated | truncated)[:, None],
        })
        return out

    def zero_z_stiffness(self, mask: torch.Tensor) -> None:
        """K_z = 0 for the worlds in ``mask`` (the feed-forward insertion), until their next reset."""
        k = self.sim.stiffness.clone()
        k[:, 2] = 0.0
        self.sim.set_gains(stiffness=k, mask=mask)

    def _set_seed(self, seed: int | None) -> None:
        self._rng = torch.Generator().manual_seed(0 if seed is None else int(seed))
