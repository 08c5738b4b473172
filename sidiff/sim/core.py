"""The simulator core: N peg-in-hole worlds with the impedance controller in the loop, over any
:class:`~sidiff.sim.backend.PhysicsBackend`.

What the core owns (the same code on every backend): the second-order low-pass filter from the policy's
F_ff to 1 kHz, the Eq. 2 impedance law and its torques, the sensed wrenches of Eq. 4, the observation
history, the desired pose, placement by IK, the policy tick (optionally replayed as a CUDA graph,
:mod:`sidiff.sim.graphs`) and blow-up handling. What the backend owns: the physics state and its step.

Frames (docs/frames.md): B = robot base = world; E = EE frame, origin at the TCP, z_E pointing out of the
hole (up) when the peg is aligned. Every wrench and twist is in E about the TCP.

Dtype and device: those of the backend (float64 on the CPU for MuJoCo C, float32 for MuJoCo Warp, on its
device); :attr:`PegInHoleSim.device` and :attr:`PegInHoleSim.dtype` say which.

Blow-ups: a world whose coordinates turn non-finite or whose arm or finger joint speed exceeds
``safety.max_joint_velocity`` is restored to its start state at rest and flagged in :attr:`blown_up`. On a
CPU device the core also records ``(world, time, why)`` in :attr:`blowup_events` and warns
(:class:`SimulationBlowUp`); on CUDA it does neither (that would need a host sync per step): read
:attr:`blown_up`. A blow-up is a failure of the numerics, never an outcome of the task.

Reflexes (the Franka's): a world whose sensed external wrench or arm joint speed exceeds its limits
(:attr:`reflex_wrench`, :attr:`reflex_joint_velocity`, per world, defaults from ``[safety]``) is flagged in
:attr:`reflexed` (events in :attr:`reflex_events` on the CPU); the env ends its trial as a ``reflex`` outcome.

Sensing (``[sensor]``): the f_ext of the observation is a model of the Franka's external-wrench estimate, the
contact wrench through a second-order low-pass plus white noise; the raw contact wrench is
:attr:`Signals.f_ext_raw`.

Pose errors (``[pose_error]``, drawn by the env per trial): the peg's tilt in the grasp (held by a preload
of the grasp's tilt springs) and the hole's tilt and yaw about the centre of its top surface.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

from sidiff.config import SceneConfig, load_scene_config
from sidiff.controller import (
    LowPassFilter,
    check_wrench,
    ee_twist,
    impedance_torques,
    impedance_wrench,
    jjt_factor,
    pose_error,
    wrench_from_joint_torques,
)
from sidiff.kinematics import ArmKinematics
from sidiff.layout import FRAME_DIM, tick_seconds
from sidiff.placement import noise_seed
from sidiff.scene import tip_offset
from sidiff.shapes import ShapeSpec, resolve_spec
from sidiff.sim.backend import BACKENDS, PhysicsBackend, quat_multiply

__all__ = ["PegInHoleSim", "PegInHoleSimWarp", "Signals", "SimulationBlowUp", "GRAPH_MODES", "make_sim",
           "make_backend", "resolve_backend", "resolve_fused", "rotation_vector"]

#: Sensor-noise samples a host world draws at a time (per-world streams: :meth:`PegInHoleSim.seed_noise`).
_NOISE_BLOCK = 64
_SEED_MASK = 0x7FFFFFFFFFFFFFFF

#: How :meth:`PegInHoleSim.policy_step` uses CUDA graphs on a graph-capable backend (:mod:`sidiff.sim.graphs`).
GRAPH_MODES = ("auto", "whole", "split", "off")


def rotation_vector(r: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (n, 3) [rad] of rotation matrices (n, 3, 3) (the log map; angles below pi)."""
    vee = torch.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], dim=1) / 2
    s = vee.norm(dim=1, keepdim=True)
    c = ((r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2] - 1) / 2)[:, None]
    angle = torch.atan2(s, c)
    scale = torch.where(s > 1e-9, angle / s.clamp_min(1e-12), 1.0 + s * s / 6)  # angle/sin(angle) -> 1 at 0
    return vee * scale


class SimulationBlowUp(RuntimeWarning):
    """A world's state became non-finite or ran away; it was reset to its last start state."""


@dataclass
class Signals:
    """Signals of the last control step, all (num_envs, ...) tensors of the sim's dtype and device.

    Attributes:
        f_ext: sensed external wrench on the EE (the sensor model on the contact wrench) (num_envs, 6)
            [N, N m] in E.
        f_ext_raw: the contact wrench itself, unfiltered and noise-free (num_envs, 6) [N, N m] in E.
        f_in: internal wrench from the applied torques, Eq. 4 (num_envs, 6) [N, N m] in E.
        twist: EE twist (num_envs, 6) [m/s, rad/s] in E.
        command: the wrench F_ff + K e + D e_dot the controller commanded (num_envs, 6) in E.
        f_ff: the feed-forward wrench applied at this step (after the filter) (num_envs, 6).
        error: pose error e (num_envs, 6) [m, rad] in E.
        tcp_pos: TCP position (num_envs, 3) [m] in B. rot: orientation of E in B (num_envs, 3, 3).
    """

    f_ext: torch.Tensor
    f_ext_raw: torch.Tensor
    f_in: torch.Tensor
    twist: torch.Tensor
    command: torch.Tensor
    f_ff: torch.Tensor
    error: torch.Tensor
    tcp_pos: torch.Tensor
    rot: torch.Tensor


def resolve_fused(fused: bool | None, backend: str, device: str | torch.device) -> bool:
    """Whether a sim runs the fused step (:mod:`sidiff.sim.fused`): ``fused`` as given, or for ``None`` (the
    default) on MuJoCo Warp on a CUDA device only. A ValueError names the value for a non-bool, or for
    ``True`` off MuJoCo Warp."""
    if fused is not None and not isinstance(fused, bool):
        raise ValueError(f"fused must be True, False or None (auto), got {fused!r}")
    name = resolve_backend(backend, device)
    if fused is None:
        return name == "warp" and torch.device(device).type == "cuda"
    if fused and name != "warp":
        raise ValueError(f"fused=True needs the MuJoCo Warp backend (backend='warp'), got backend={backend!r} "
                         f"on {device}")
    return fused


def resolve_backend(backend: str, device: str | torch.device) -> str:
    """The backend name for ``backend`` on ``device`` (``"auto"``: MuJoCo C on the CPU, MuJoCo Warp on CUDA);
    a ValueError naming the value for an unknown backend or device, or MuJoCo C off the CPU."""
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be 'cpu' or 'cuda[:k]', got {device!r}") from exc
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda[:k]', got {str(device)!r}")
    if backend == "auto":
        backend = "mujoco" if device.type == "cpu" else "warp"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be 'auto' or one of {BACKENDS}, got {backend!r}")
    if backend == "mujoco" and device.type != "cpu":
        raise ValueError(f"the MuJoCo C backend runs on the CPU, not on {device}; use backend='warp'")
    return backend


def make_backend(spec: ShapeSpec, cfg: SceneConfig, num_envs: int, *, backend: str = "auto",
                 device: str | torch.device = "cpu", newton_fk: bool = False) -> PhysicsBackend:
    """The physics backend ``backend`` (``"auto"``: MuJoCo C on the CPU, MuJoCo Warp on CUDA) on ``device``;
    ``newton_fk`` as :class:`PegInHoleSim` (MuJoCo Warp only; a ValueError names it for MuJoCo C)."""
    if not isinstance(newton_fk, bool):
        raise ValueError(f"newton_fk must be True or False, got {newton_fk!r}")
    if resolve_backend(backend, device) == "mujoco":
        if newton_fk:
            raise ValueError(f"newton_fk=True needs the MuJoCo Warp backend (backend='warp'), got backend={backend!r} "
                             f"on {device}")
        from sidiff.sim.mujoco_c import MujocoCBackend  # noqa: PLC0415

        return MujocoCBackend(spec, cfg, num_envs)
    from sidiff.sim.mujoco_warp import MujocoWarpBackend  # noqa: PLC0415

    return MujocoWarpBackend(spec, cfg, num_envs, device=device, newton_fk=newton_fk)


class PegInHoleSim:
    """N peg-in-hole worlds with the impedance controller in the loop.

    Args:
        shape: name of a spec in ``envs/shapes`` (or a path to one), or a :class:`ShapeSpec`.
        clearance: override of the spec's clearance [m].
        chamfer: override of the hole's entrance chamfer [m].
        num_envs: number of worlds.
        seed: seed of the simulation (both backends are deterministic; kept for API symmetry).
        scene_cfg: scene config (default ``envs/scene.toml``).
        backend: ``"mujoco"`` (MuJoCo C, the default here), ``"warp"`` (MuJoCo Warp) or ``"auto"`` (by device).
        device: ``"cpu"`` or ``"cuda[:k]"`` (MuJoCo Warp only; ``"cpu"`` runs it on Warp's CPU device).
        graph: on a graph-capable backend, how :meth:`policy_step` uses CUDA graphs (:data:`GRAPH_MODES`).
        fused: MuJoCo Warp only: run the step's controller and sensing as two Warp kernels per step
            (:mod:`sidiff.sim.fused`) instead of about 170 torch launches; the same equations in float32.
            ``None`` (the default): on MuJoCo Warp on CUDA, not elsewhere (:func:`resolve_fused`).
        newton_fk: MuJoCo Warp only: let Newton's solver run its forward kinematics after every step to fill
            Newton's ``State.body_q`` / ``body_qd``, which nothing here reads (default ``False``: skipped, one
            kernel a step less; :func:`sidiff.sim.backend.skip_newton_fk`). For A/B benchmarks.
    """

    def __init__(self, shape: str | ShapeSpec = "cuboid", *, clearance: float | None = None,
                 chamfer: float | None = None, num_envs: int = 1, seed: int = 0,
                 scene_cfg: SceneConfig | None = None, backend: str = "mujoco",
                 device: str | torch.device = "cpu", graph: str = "auto", fused: bool | None = None,
                 newton_fk: bool = False) -> None:
        fused = resolve_fused(fused, backend, device)
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if graph not in GRAPH_MODES:
            raise ValueError(f"graph must be one of {GRAPH_MODES}, got {graph!r}")
        self.cfg = cfg = scene_cfg or load_scene_config()
        self.spec = spec = resolve_spec(shape, cfg, clearance=clearance, chamfer=chamfer)
        self.num_envs = n = num_envs
        self.seed = seed
        self.dt = cfg.controller.dt
        self.backend: PhysicsBackend = make_backend(spec, cfg, n, backend=backend, device=device, newton_fk=newton_fk)
        self.device, self.dtype = dev, dt = self.backend.device, self.backend.dtype
        self._host = dev.type == "cpu"
        ctl = cfg.controller
        self.kin = ArmKinematics(dev, dt)
        self._kin64 = self.kin if dt == torch.float64 and self._host else ArmKinematics("cpu", torch.float64)
        self._stiffness0 = torch.tensor(ctl.stiffness, dtype=dt, device=dev)
        self._damping0 = torch.tensor(ctl.damping, dtype=dt, device=dev)
        #: Eq. 2's K and D per world (n, 6) (reset to ``[controller]`` for every new trial; :meth:`set_gains`).
        self.stiffness = self._stiffness0.repeat(n, 1)
        self.damping = self._damping0.repeat(n, 1)
        sf = cfg.safety
        self._reflex_on = sf.reflex
        #: Reflex limits per world: |sensed wrench| per axis of E (n, 6) [N, N m], |arm joint speed| (n, 7) [rad/s].
        self.reflex_wrench = torch.tensor(sf.reflex_wrench, dtype=dt, device=dev).repeat(n, 1)
        self.reflex_joint_velocity = torch.tensor(sf.reflex_joint_velocity, dtype=dt, device=dev).repeat(n, 1)
        self.reflexed = torch.zeros(n, dtype=torch.bool, device=dev)
        self.reflex_events: list[tuple[int, float, str]] = []
        sc = cfg.sensor
        self.sensor_filter = (LowPassFilter(sc.cutoff, self.dt, (n, 6), dtype=dt, device=dev) if sc.cutoff > 0
                              else None)
        self._noise = (torch.tensor([sc.force_noise] * 3 + [sc.torque_noise] * 3, dtype=dt, device=dev)
                       if sc.force_noise > 0 or sc.torque_noise > 0 else None)
        # On the host every world draws its sensor noise from its own generator, in blocks of
        # _NOISE_BLOCK samples: a world's noise depends on its seed alone, not on how many worlds run beside
        # it (seed_noise gives a trial its own stream). On CUDA it is torch's RNG of the device.
        self._noise_gens = ([torch.Generator().manual_seed(noise_seed(seed, i)) for i in range(n)]
                            if self._host and self._noise is not None else None)
        self._noise_buf = (torch.zeros(n, _NOISE_BLOCK, 6, dtype=dt) if self._noise_gens is not None else None)
        self._noise_pos = torch.full((n,), _NOISE_BLOCK, dtype=torch.long)  # per world; a full block is refilled
        self._noise_common: int | None = _NOISE_BLOCK  # the position of every world while they are in step
        self._noise_rows = torch.arange(n)
        #: Per-world pose errors of the current trial (n, 5) [rad]: grasp tilt about x_TCP, y_TCP, hole tilt
        #: about x_B, y_B, hole yaw about z_B.
        self.pose_error = torch.zeros(n, 5, dtype=dt, device=dev)
        self._grasp_k = cfg.robot.grasp_stiffness
        self.q_home = torch.tensor(cfg.robot.home_q, dtype=dt, device=dev)
        self.effort = torch.tensor(cfg.robot.effort_limit, dtype=dt, device=dev)
        rc = cfg.robot
        self._sigmoid_friction = None  # (phi_1, phi_2, phi_3, tau_f(0) offset) per joint, sigmoid model only
        if rc.joint_friction_model == "sigmoid" and any(rc.joint_friction):
            phi = [torch.tensor(v, dtype=dt, device=dev) for v in
                   (rc.joint_friction, rc.joint_friction_rate, rc.joint_friction_offset)]
            self._sigmoid_friction = (*phi, phi[0] * torch.sigmoid(phi[1] * phi[2]))
        self.filter = LowPassFilter(ctl.filter_cutoff, self.dt, (n, 6), dtype=dt, device=dev)
        self.hole_pos = torch.tensor(cfg.hole.position, dtype=torch.float64)
        self.tip_offset = tip_offset(spec, cfg)
        self.p_des = torch.zeros(n, 3, dtype=dt, device=dev)
        self.r_des = torch.eye(3, dtype=dt, device=dev).repeat(n, 1, 1)
        self._history = torch.zeros(ctl.history_steps + 1, n, FRAME_DIM, dtype=dt, device=dev)  # oldest first
        # fixed views for the shift of every step: frames 0..H-1 take 1..H, the newest lands in frame H
        self._hist_old, self._hist_new, self._hist_last = self._history[:-1], self._history[1:], self._history[-1]
        self.time = torch.zeros(n, dtype=dt, device=dev)
        self.blown_up = torch.zeros(n, dtype=torch.bool, device=dev)
        self.blowup_events: list[tuple[int, float, str]] = []
        self.signals: Signals | None = None
        self.f_ext_mean = torch.zeros(n, 6, dtype=dt, device=dev)
        self._q_start_guess: torch.Tensor | None = None
        from sidiff.sim.graphs import TickGraphs  # noqa: PLC0415

        self.graphs = TickGraphs(self, graph if self.backend.graph_capable else "off")
        #: The fused step (:class:`sidiff.sim.fused.FusedStep`), or None: the torch step.
        self.fused = None
        self.reset()
        if fused:
            from sidiff.sim.fused import FusedStep  # noqa: PLC0415

            self.fused = FusedStep(self, self.graphs.f_hold)

    @property
    def tick_dt(self) -> float:
        """Length of one policy tick at the scene's decimation [s]."""
        return tick_seconds(self.dt, self.cfg.controller.decimation)

    @property
    def graph_mode(self) -> str:
        """The requested CUDA-graph mode (``"off"`` on a backend that cannot capture)."""
        return self.graphs.mode

    @property
    def graph_used(self) -> str:
        """Which capture the ticks replay: ``"whole"``, ``"split"`` or ``"off"`` (eager)."""
        return self.graphs.used

    # -- placement --------------------------------------------------------------------------------
    def start_pose(self, offsets_xy: torch.Tensor, lift: float | torch.Tensor = 0.0) -> torch.Tensor:
        """TCP positions (n, 3) [m] in B, float64 on the host, that put the peg tip centre at the hole's top
        surface centre shifted by ``offsets_xy`` (n, 2) [m] and raised by ``lift`` [m], with E aligned to B."""
        offsets_xy = torch.as_tensor(offsets_xy).to("cpu", torch.float64)
        n = offsets_xy.shape[0]
        p = self.hole_pos.repeat(n, 1)
        p[:, :2] += offsets_xy
        p[:, 2] += self.tip_offset + torch.as_tensor(lift, dtype=torch.float64)
        return p

    def _start_configuration(self, lift: float) -> torch.Tensor:
        """The centred start configuration (7,), solved once on the host in float64."""
        if self._q_start_guess is None:
            f64 = torch.float64
            q_home = torch.tensor(self.cfg.robot.home_q, dtype=f64)[None]
            centre = self.start_pose(torch.zeros(1, 2, dtype=f64), lift)
            self._q_start_guess = self._kin64.inverse(centre, torch.eye(3, dtype=f64)[None], q_home)[0]
        return self._q_start_guess

    def reset(self, offsets_xy: torch.Tensor | None = None, *, mask: torch.Tensor | None = None,
              lift: float = 1.0e-4, pose_error: torch.Tensor | None = None) -> None:
        """Place the worlds in ``mask`` (default: all) at rest with the peg tip ``lift`` above the hole's top
        surface, shifted by ``offsets_xy`` (num_envs, 2) [m] in B's x-y (default: 0). The desired pose is
        set to the start pose, the filters to zero, the gains to ``[controller]``'s and the reflex cleared.

        ``pose_error`` (num_envs, 5) [rad] (default 0): the peg's tilt in the grasp about x_TCP, y_TCP (needs
        a compliant grasp), the hole's tilt about x_B, y_B and its yaw about z_B (both about the centre of
        its top surface). A tilted peg or hole starts higher, by what the tilt lowers the lowest corner.

        On the host (float64) the IK is solved to 1e-10 and checked; on a float32 backend it is a fixed 12
        damped least-squares steps on the sim's device from the centred start configuration, without a
        host sync (well under 1 um within 20 mm); a non-finite device offset starts its world centred and
        flags it in :attr:`blown_up`."""
        n, dev, dt = self.num_envs, self.device, self.dtype
        if offsets_xy is None:
            offsets_xy = torch.zeros(n, 2, dtype=dt, device=dev)
        offsets_xy = torch.as_tensor(offsets_xy)
        host_bad = offsets_xy.device.type == "cpu" and not bool(torch.isfinite(offsets_xy).all())
        if tuple(offsets_xy.shape) != (n, 2) or host_bad:
            raise ValueError(f"offsets_xy must be a finite ({n}, 2) tensor [m], got shape {tuple(offsets_xy.shape)}")
        mask = (torch.ones(n, dtype=torch.bool, device=dev) if mask is None
                else torch.as_tensor(mask).to(dev, torch.bool).reshape(n))
        err = self._check_pose_error(pose_error)
        self.pose_error.copy_(torch.where(mask[:, None], err.to(dev, dt), self.pose_error))
        grasp = self.pose_error[:, :2]
        if self._grasp_k <= 0 and pose_error is not None and bool((err[:, :2] != 0).any()):
            raise ValueError("a grasp tilt error needs a compliant grasp (robot.grasp_stiffness > 0)")
        self.backend.set_hole_pose(self._hole_quat(self.pose_error[:, 2:]), mask)
        # raise a tilted peg (or a peg over a tilted hole) so that no corner starts in the surface
        reach = self.spec.peg_half_widths()
        reach = float((reach[0] ** 2 + reach[1] ** 2) ** 0.5)
        tilt = grasp.norm(dim=1).sin() + self.pose_error[:, 2:4].norm(dim=1).sin()
        lift_w = lift + (reach + offsets_xy.to(tilt).norm(dim=1)) * tilt  # (n,) [m]
        q0 = self._start_configuration(lift)
        eye = torch.eye(3, dtype=dt, device=dev).expand(n, 3, 3)
        if self._host and dt == torch.float64:  # exact and checked, for the masked worlds only
            idx = torch.nonzero(mask).flatten()
            if idx.numel() == 0:
                return
            p_idx = self.start_pose(offsets_xy[idx], lift_w[idx].cpu())
            q = torch.zeros(n, 7, dtype=dt)
            q[idx] = self.kin.inverse(p_idx, eye[: idx.numel()].clone(), q0.repeat(idx.numel(), 1))
            p = torch.zeros(n, 3, dtype=dt)
            p[idx] = p_idx
            finite = torch.ones(n, dtype=torch.bool)
        else:  # fixed-length, masked, on the device
            offsets_xy = offsets_xy.to(dev, dt)
            finite = torch.isfinite(offsets_xy).all(dim=1)
            offsets_xy = torch.where(finite[:, None], offsets_xy, 0.0)
            centre = self.start_pose(torch.zeros(1, 2, dtype=torch.float64), lift)
            p = centre.to(dev, dt).expand(n, 3).clone()
            p[:, :2] += offsets_xy
            p[:, 2] += lift_w - lift
            q = self.kin.inverse(p, eye, q0.to(dev, dt).expand(n, 7), iterations=12, check=False)
        self.backend.reset(q, mask, grasp_tilt=grasp)
        if self.backend.tau_grasp.shape[1]:  # the preload that holds the grasp tilt: k (theta - theta_0); the
            self.backend.tau_grasp.copy_(self._grasp_k * grasp)  # backends keep it until the next reset
        m1 = mask[:, None]
        self.p_des.copy_(torch.where(m1, p, self.p_des))
        self.r_des.copy_(torch.where(mask[:, None, None], eye, self.r_des))
        self.filter.reset(mask=mask)
        self.stiffness.copy_(torch.where(m_gain := mask[:, None], self._stiffness0, self.stiffness))
        self.damping.copy_(torch.where(m_gain, self._damping0, self.damping))
        self.reflexed.masked_fill_(mask, False)
        self.time.masked_fill_(mask, 0.0)
        self.blown_up.copy_(torch.where(mask, ~finite.to(dev), self.blown_up))
        # fill the observation history, the signals and the tick's mean wrench of the reset worlds with what
        # is measured at rest: nothing of a world's previous trial reaches its next one
        zero = torch.zeros(n, 6, dtype=dt, device=dev)
        cmd, err_now, p_now, r_now, jac_e, twist, f_in, lu = self.control(zero)
        f_raw = self._contact_wrench(jac_e, lu)
        if self.sensor_filter is not None:  # the estimate starts settled on what is measured at rest
            self.sensor_filter.reset(f_raw, mask=mask)
        frame = torch.cat([f_raw, f_in, twist], dim=1)
        self._history.copy_(torch.where(m1[None], frame[None], self._history))
        self.f_ext_mean.copy_(torch.where(m1, f_raw, self.f_ext_mean))
        fresh = Signals(f_ext=f_raw, f_ext_raw=f_raw.clone(), f_in=f_in, twist=twist, command=cmd, f_ff=zero,
                        error=err_now, tcp_pos=p_now, rot=r_now)
        if self.signals is None:
            self.signals = fresh
        else:  # in place: a captured CUDA graph replays into these tensors
            for name in ("f_ext", "f_ext_raw", "f_in", "twist", "command", "f_ff", "error", "tcp_pos"):
                getattr(self.signals, name).copy_(torch.where(m1, getattr(fresh, name), getattr(self.signals, name)))
            self.signals.rot.copy_(torch.where(mask[:, None, None], r_now, self.signals.rot))

    def _check_pose_error(self, pose_error: torch.Tensor | None) -> torch.Tensor:
        n = self.num_envs
        if pose_error is None:
            return torch.zeros(n, 5, dtype=self.dtype, device=self.device)
        err = torch.as_tensor(pose_error)
        if tuple(err.shape) != (n, 5) or not err.is_floating_point():
            raise ValueError(f"pose_error must be a real ({n}, 5) tensor [rad] (grasp tilt x, y, hole tilt x, y, "
                             f"hole yaw), got shape {tuple(err.shape)} and dtype {err.dtype}")
        if err.device.type == "cpu":
            big = ~torch.isfinite(err) | (err.abs() > 0.2)
            if bool(big.any()):
                raise ValueError(f"pose_error must be finite and within 0.2 rad, got {err[big].tolist()} in worlds "
                                 f"{torch.nonzero(big.any(dim=1)).flatten().tolist()}")
        return err

    def hole_rotation(self) -> torch.Tensor:
        """The hole's turn in every world (n, 4) (w, x, y, z), float64 on the host: the current trial's hole
        tilt and yaw (``pose_error[:, 2:]``), a rotation about ``hole_pos`` in B (identity without pose errors)."""
        return self._hole_quat(self.pose_error[:, 2:].detach().cpu())

    @staticmethod
    def _hole_quat(tilt_yaw: torch.Tensor) -> torch.Tensor:
        """Quaternions (n, 4) (w, x, y, z) of the hole's turn: tilt (axis-angle about a horizontal axis,
        components about x_B, y_B) after yaw about z_B, from ``tilt_yaw`` (n, 3) [rad]."""
        t = tilt_yaw.to(torch.float64)
        tx, ty, yaw = t.unbind(-1)
        ang = torch.sqrt(tx * tx + ty * ty)
        s = torch.where(ang > 0, torch.sin(0.5 * ang) / torch.where(ang > 0, ang, 1.0), 0.5)
        q_tilt = torch.stack([torch.cos(0.5 * ang), s * tx, s * ty, torch.zeros_like(ang)], dim=-1)
        z = torch.zeros_like(yaw)
        q_yaw = torch.stack([torch.cos(0.5 * yaw), z, z, torch.sin(0.5 * yaw)], dim=-1)
        return quat_multiply(q_tilt, q_yaw)

    @property
    def nominal_gains(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``[controller]``'s K and D (each (6,), sim dtype and device): what a reset restores."""
        return self._stiffness0, self._damping0

    def seed_noise(self, seed: int | torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Restart the wrench sensor's noise of the worlds in ``mask`` (default all). ``seed``: an int (world
        i's stream then starts from :func:`noise_seed` of ``(seed, i)``) or one seed per world (num_envs,)
        int64, e.g. a trial's own (the env gives each numbered trial :func:`noise_seed` of
        ``(trial_seed, trial)``). On the host each world has its own generator, so that a world's noise does
        not depend on the other worlds. On CUDA the noise is drawn from torch's RNG of the device, which the
        caller seeds (``torch.manual_seed``); this call does nothing there."""
        if self._noise_gens is None:
            return
        n = self.num_envs
        if isinstance(seed, torch.Tensor):
            seeds = seed.reshape(-1).to("cpu", torch.long)
            if seeds.numel() != n:
                raise ValueError(f"seed_noise: expected {n} per-world seeds, got shape {tuple(seed.shape)}")
            seeds = seeds.tolist()
        else:
            seeds = [noise_seed(int(seed), i) for i in range(n)]
        worlds = (list(range(n)) if mask is None
                  else torch.nonzero(torch.as_tensor(mask).reshape(n).cpu()).flatten().tolist())
        if not worlds:
            return
        if self._noise_common is not None:  # leave the in-step path: positions per world from here
            self._noise_pos.fill_(self._noise_common)
            self._noise_common = None
        for i in worlds:
            self._noise_gens[i].manual_seed(int(seeds[i]) & _SEED_MASK)
            self._noise_pos[i] = _NOISE_BLOCK
        if len(worlds) == n:  # all restarted together: in step again
            self._noise_common = _NOISE_BLOCK

    def set_gains(self, stiffness: torch.Tensor | None = None, damping: torch.Tensor | None = None,
                  mask: torch.Tensor | None = None) -> None:
        """Eq. 2's K and/or D (each (6,) or (num_envs, 6)) for the worlds in ``mask`` (default all), until
        their next reset. In place: graph-safe."""
        m = (torch.ones(self.num_envs, 1, dtype=torch.bool, device=self.device) if mask is None
             else mask.reshape(-1, 1).to(self.device))
        for name, val in (("stiffness", stiffness), ("damping", damping)):
            if val is not None:
                cur = getattr(self, name)
                cur.copy_(torch.where(m, torch.as_tensor(val).to(cur).expand_as(cur), cur))

    def set_desired_pose(self, p_des: torch.Tensor, r_des: torch.Tensor | None = None,
                         mask: torch.Tensor | None = None) -> None:
        """Desired TCP position (n, 3) [m] and E orientation (n, 3, 3) in B of Eq. 2."""
        n = self.num_envs
        p_des = torch.as_tensor(p_des)
        r_shape = None if r_des is None else tuple(torch.as_tensor(r_des).shape)
        if tuple(p_des.shape) != (n, 3) or (r_shape is not None and r_shape != (n, 3, 3)):
            raise ValueError(f"desired pose must be p_des ({n}, 3) [m] and r_des ({n}, 3, 3), got "
                             f"{tuple(p_des.shape)} and {r_shape}")
        if p_des.device.type == "cpu" and not bool(torch.isfinite(p_des).all()):  # free on the host
            raise ValueError(f"desired pose p_des must be finite, got non-finite values in worlds "
                             f"{torch.nonzero(~torch.isfinite(p_des).all(dim=1)).flatten().tolist()}")
        self._write_desired(p_des, r_des, mask)

    def _write_desired(self, p_des: torch.Tensor, r_des: torch.Tensor | None, mask: torch.Tensor | None) -> None:
        """The masked write of the desired pose, unchecked (the env's stage switch calls it every tick)."""
        m = (torch.ones(self.num_envs, dtype=torch.bool, device=self.device) if mask is None
             else mask.reshape(-1).to(self.device))
        # in place: a captured CUDA graph reads these very tensors
        self.p_des.copy_(torch.where(m[:, None], p_des.to(self.p_des), self.p_des))
        if r_des is not None:
            self.r_des.copy_(torch.where(m[:, None, None], r_des.to(self.r_des), self.r_des))

    def shift_desired_along_z(self, dz: float | torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Move the desired pose by ``dz`` [m] along z_E of the desired frame (negative = into the hole)."""
        dz = torch.as_tensor(dz).to(self.p_des).reshape(-1, 1).expand(self.num_envs, 1)
        self._write_desired(self.p_des + dz * self.r_des[:, :, 2], None, mask)

    def rebase_desired(self, dz: float | torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Move the desired position to the TCP's current position, then by ``dz`` [m] along z_E of the desired
        frame (negative = into the hole); the desired orientation is kept. The insertion stage's start: the
        pose where the insertion begins, shifted into the hole (masked, no host sync)."""
        p, _ = self.tcp_pose()
        dz = torch.as_tensor(dz).to(self.p_des).reshape(-1, 1).expand(self.num_envs, 1)
        self._write_desired(p.to(self.p_des) + dz * self.r_des[:, :, 2], None, mask)

    # -- one 1 kHz step: begin_step, control, backend.end_step, finish_step ---------------------------
    # (public pieces: the CUDA-graph capture of sidiff.sim.graphs records them one by one)
    def begin_step(self) -> None:
        """The step's start state from the backend, then blow-up handling."""
        b = self.backend
        b.begin_step()
        vmax = self.cfg.safety.max_joint_velocity
        q, qd = b.q_raw, b.qd_raw
        # the arm's and fingers' speeds: the peg may swing faster in a compliant grasp without any fault
        fast = torch.maximum(b.qd_arm.abs().amax(dim=1), b.qd_fingers.abs().amax(dim=1)) > vmax
        bad = ~torch.isfinite(q.sum(dim=1) + qd.sum(dim=1)) | fast
        if self._host:
            idx = torch.nonzero(bad).flatten()
            if idx.numel() == 0:
                return
            for i in idx.tolist():
                self._record_blowup(i, finite=bool(torch.isfinite(q[i]).all() & torch.isfinite(qd[i]).all()))
        b.restore(bad)  # masked: a no-op for the worlds that are fine, graph-safe on the device
        self.blown_up |= bad

    def control(self, f_ff: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Eq. 2 at the backend's state: writes the joint torques for the step and returns
        ``(command, error, tcp_pos, rot, jac_e, twist, f_in, lu)``; ``lu``: the LU factors of J J^T that the
        CPU makes once per step for its three solves (``None`` on CUDA: one solve each, graph-friendly)."""
        b = self.backend
        q, qd, bias = b.q_arm, b.qd_arm, b.bias_arm
        p, r, jac = self.kin.forward(q)
        jac_e = self.kin.to_ee(jac, r)
        twist = ee_twist(jac_e, qd)
        err = pose_error(self.p_des, self.r_des, p, r)
        cmd = impedance_wrench(f_ff, err, twist, self.stiffness, self.damping)
        ctl = self.cfg.controller
        lu = jjt_factor(jac_e) if self._host else None
        tau = impedance_torques(cmd, jac_e, bias, qd=qd, q=q, q_home=self.q_home, ns_stiffness=ctl.nullspace_stiffness,
                                ns_damping=ctl.nullspace_damping, effort_limit=self.effort, lu=lu)
        f_in = wrench_from_joint_torques(tau - bias, jac_e, lu)
        if self._sigmoid_friction is not None:  # the joints' own friction: in the torque, not in f_in or f_ext
            a, k, c, zero = self._sigmoid_friction
            b.tau_arm.copy_(tau - (a * torch.sigmoid(k * (qd + c)) - zero))
        else:
            b.tau_arm.copy_(tau)
        rc = self.cfg.robot
        b.tau_fingers.copy_(rc.finger_kp * (rc.finger_opening - b.q_fingers) - rc.finger_kd * b.qd_fingers
                            + b.bias_fingers)
        return cmd, err, p, r, jac_e, twist, f_in, lu

    def _contact_wrench(self, jac_e: torch.Tensor,
                        lu: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """The raw external wrench (num_envs, 6) in E from the backend's contact torques (``lu``: the
        step's factors of J J^T, when the CPU made them)."""
        return wrench_from_joint_torques(self.backend.contact_arm, jac_e, lu)

    def _sense(self, f_raw: torch.Tensor) -> torch.Tensor:
        """One 1 kHz sample of the wrench estimate: low-pass and noise on the raw wrench (``[sensor]``)."""
        f = f_raw if self.sensor_filter is None else self.sensor_filter(f_raw)
        if self._noise is not None:
            f = f + self._noise_sample(f) * self._noise
        return f

    def _noise_sample(self, f: torch.Tensor) -> torch.Tensor:
        """One standard-normal sample (num_envs, 6) of the sensor noise: on the host the next of each world's
        own stream (refilled a block at a time), on CUDA from the device's RNG."""
        if self._noise_gens is None:
            return torch.randn(f.shape, dtype=f.dtype, device=f.device)
        k = self._noise_common
        if k is not None:  # every world at the same position: a slice, refilled together
            if k >= _NOISE_BLOCK:
                self._refill_noise(range(self.num_envs))
                k = 0
            self._noise_common = k + 1
            return self._noise_buf[:, k].to(f.dtype, copy=True)
        pos = self._noise_pos
        full = torch.nonzero(pos >= _NOISE_BLOCK).flatten().tolist()
        if full:
            self._refill_noise(full)
            pos[full] = 0
        out = self._noise_buf[self._noise_rows, pos]
        pos += 1
        return out.to(f.dtype)

    def _refill_noise(self, worlds) -> None:
        """The next block of each of ``worlds``' noise streams into its row of the buffer."""
        for i in worlds:
            self._noise_buf[i] = torch.randn(_NOISE_BLOCK, 6, dtype=self._noise_buf.dtype,
                                             generator=self._noise_gens[i])

    def _reflex(self, f_ext: torch.Tensor) -> None:
        """Flag the worlds whose sensed wrench or arm joint speed is beyond their reflex limits."""
        if not self._reflex_on:
            return
        if self._host and not ((np.abs(f_ext.numpy()) > self.reflex_wrench.numpy()).any()
                               or (np.abs(self.backend.qd_arm.numpy()) > self.reflex_joint_velocity.numpy()).any()):
            return  # the common case, no world beyond a limit, told by NumPy on views (a third of torch's cost)
        over_f = (f_ext.abs() > self.reflex_wrench).any(dim=1)
        over_v = (self.backend.qd_arm.abs() > self.reflex_joint_velocity).any(dim=1)
        new = (over_f | over_v) & ~self.reflexed
        if self._host and bool(new.any()):
            for i in torch.nonzero(new).flatten().tolist():
                self._record_reflex(i, f_ext[i], force=bool(over_f[i]), t=float(self.time[i]))
        self.reflexed |= new

    def _record_blowup(self, i: int, *, finite: bool, stacklevel: int = 5) -> None:
        """Host bookkeeping of world ``i``'s blow-up at its current time: the event and the warning."""
        why = ("non-finite state" if not finite
               else f"arm or finger joint speed above {self.cfg.safety.max_joint_velocity} rad/s")
        t = float(self.time[i])
        self.blowup_events.append((i, t, why))
        warnings.warn(f"world {i} blew up at t={t:.3f} s ({why}); reset to its start state", SimulationBlowUp,
                      stacklevel=stacklevel)

    def _record_reflex(self, i: int, f_ext: torch.Tensor, *, force: bool, t: float) -> None:
        """Host bookkeeping of world ``i``'s reflex at time ``t`` [s]: over its wrench limit (``force``,
        ``f_ext`` (6,) the sensed wrench) or its joint-speed limit."""
        qd = [round(v, 2) for v in self.backend.qd_arm[i].tolist()]
        why = (f"external wrench {[round(v, 1) for v in f_ext.tolist()]} beyond its limits" if force
               else f"arm joint speed {qd} beyond its limits")
        self.reflex_events.append((i, t, why))

    def _step(self, f_ff: torch.Tensor) -> Signals:
        """One 1 kHz control + physics step with an already validated ``f_ff`` of the sim's dtype."""
        self.begin_step()
        ctl = self.control(f_ff)
        self.backend.end_step()
        return self.finish_step(f_ff, *ctl)

    def finish_step(self, f_ff: torch.Tensor, cmd: torch.Tensor, err: torch.Tensor, p: torch.Tensor,
                     r: torch.Tensor, jac_e: torch.Tensor, twist: torch.Tensor, f_in: torch.Tensor,
                     lu: tuple[torch.Tensor, torch.Tensor] | None = None) -> Signals:
        """Sensing after the physics: external wrench (raw and sensed), reflexes, history, clock and
        :attr:`signals`."""
        f_raw = self._contact_wrench(jac_e, lu)
        f_ext = self._sense(f_raw)
        self._reflex(f_ext)
        self._hist_old.copy_(self._hist_new.clone())  # a shift, not a ring index: graph-replayable
        torch.cat([f_ext, f_in, twist], dim=1, out=self._hist_last)
        self.time += self.dt
        fresh = Signals(f_ext=f_ext, f_ext_raw=f_raw, f_in=f_in, twist=twist, command=cmd, f_ff=f_ff, error=err,
                        tcp_pos=p, rot=r)
        if self.fused is None:
            self.signals = fresh
        else:  # the fused step's fixed buffers stay the signals
            for name in self.fused.buffers:
                getattr(self.signals, name).copy_(getattr(fresh, name))
        return self.signals

    def control_step(self, f_ff: torch.Tensor) -> Signals:
        """One 1 kHz step: Eq. 2 with the feed-forward wrench ``f_ff`` (num_envs, 6) [N, N m] in E
        applied as given (no filter), then physics. Returns the signals of this step."""
        return self._step(check_wrench(f_ff, self.num_envs).to(self.p_des))

    def policy_step(self, f_ff: torch.Tensor, decimation: int | None = None) -> Signals:
        """Hold the policy's ``f_ff`` (num_envs, 6) for ``decimation`` 1 kHz steps through the second-order
        low-pass filter (a CUDA-graph replay where the backend can capture). Returns the signals of the
        last step; ``f_ext_mean`` (num_envs, 6) holds the external wrench averaged over the tick, as a
        1 kHz force reading integrates it."""
        if decimation is None:
            decimation = self.cfg.controller.decimation
        if isinstance(decimation, bool) or not isinstance(decimation, int) or decimation < 1:
            raise ValueError(f"decimation must be a positive int (1 kHz steps per tick), got {decimation!r}")
        f_ff = check_wrench(f_ff, self.num_envs).to(self.p_des)
        return self.graphs.tick(f_ff, decimation)

    def eager_tick(self, f_ff: torch.Tensor, steps: int) -> Signals:
        """``steps`` filtered 1 kHz steps holding a validated ``f_ff``, without graphs; state updated in place
        only (so that a capture of it replays)."""
        self.f_ext_mean.zero_()
        if self.fused is not None:
            hold = self.fused.f_hold
            if f_ff.data_ptr() != hold.data_ptr():
                hold.copy_(f_ff)
            for _ in range(steps):
                self.fused.step()  # the tick's sum of the sensed wrench accumulates in the kernel
        else:
            for _ in range(steps):
                self.f_ext_mean += self._step(self.filter(f_ff)).f_ext
        self.f_ext_mean /= steps
        return self.signals

    # -- observations -----------------------------------------------------------------------------
    def observation(self) -> torch.Tensor:
        """The 36-D model input (num_envs, 36): the 18 values of :data:`sidiff.layout.OBS_KEYS` now, then
        the same 18 values ``history_steps`` ms earlier."""
        return torch.cat([self._history[-1], self._history[0]], dim=1)

    def tcp_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current TCP position (n, 3) [m] and E orientation (n, 3, 3) in B (sim dtype and device)."""
        p, r, _ = self.kin.forward(self.backend.q_arm)
        return p, r

    def tip_pose(self, tcp: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """The peg tip's pose (n, 6): its centre relative to the hole's top-surface centre, in B [m], then
        E's orientation in B as a rotation vector [rad] (zero at a trial's start). Privileged state (a real
        robot does not know where the hole is): rewards and FORGE-style estimates read it (sidiff.forge).
        ``tcp``: :meth:`tcp_pose`'s result when the caller has it (saves the forward kinematics)."""
        p, r = tcp if tcp is not None else self.tcp_pose()
        tip = p - self.tip_offset * r[:, :, 2] - self.hole_pos.to(p)
        return torch.cat([tip, rotation_vector(r)], dim=1)

    def depth(self) -> torch.Tensor:
        """Depth of the peg tip below the hole's top surface (n,) [m] (negative: above it)."""
        p, _ = self.tcp_pose()
        return float(self.hole_pos[2]) + self.tip_offset - p[:, 2]

    def qpos(self) -> np.ndarray:
        """Coordinates of all worlds (num_envs, nq), a host copy, in the one layout of both backends: arm
        joints 1-7 [rad], the two fingers [m], then (compliant grasp) the peg's slide along z_TCP [m] if it has
        one and its tilt about x_TCP, y_TCP [rad]."""
        return self.backend.qpos()


class PegInHoleSimWarp(PegInHoleSim):
    """:class:`PegInHoleSim` on MuJoCo Warp (``backend="warp"``), on ``device`` (default ``"cuda:0"``)."""

    def __init__(self, shape: str | ShapeSpec = "cuboid", *, device: str | torch.device = "cuda:0",
                 graph: str = "auto", **kwargs) -> None:
        super().__init__(shape, backend="warp", device=device, graph=graph, **kwargs)


def make_sim(shape: str | ShapeSpec = "cuboid", *, backend: str = "auto", device: str | torch.device = "cpu",
             **kwargs) -> PegInHoleSim:
    """A :class:`PegInHoleSim` of ``shape`` on ``backend`` (``"auto"``: MuJoCo C on the CPU, MuJoCo Warp on
    CUDA) and ``device``; other keyword arguments as :class:`PegInHoleSim`."""
    return PegInHoleSim(shape, backend=backend, device=device, **kwargs)
