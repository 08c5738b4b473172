"""Batched peg-in-hole simulation: Newton scene, MuJoCo physics, impedance control at 1 kHz and the
measured signals of paper Eq. 3-4.

Backend (docs/physics.md): Newton builds the model and ``SolverMuJoCo`` compiles it to MuJoCo. On
the CPU, Newton's MuJoCo C backend simulates a single world per model, so this class keeps one
``MjData`` per world on the compiled ``MjModel`` and drives it with ``mj_step1``/``mj_step2``:
positions, velocities and ``qfrc_bias`` (= C q_dot + g) are read at the start of the step, the
controller's torques go into ``qfrc_applied``, and ``qfrc_constraint`` of the same step, less the
joints' friction-loss rows, is the external joint torque. Newton's own ``SolverMuJoCo.step`` copies
the whole state through Warp kernels twice per step (~0.6 ms on 2 cores), more than the physics itself.

Frames: B = robot base = world; E = EE frame (docs/frames.md): origin at the TCP, z_E pointing
out of the hole (up) when the peg is aligned. Every wrench and twist is in E about the TCP.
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
    pose_error,
    wrench_from_joint_torques,
)
from sidiff.kinematics import ArmKinematics
from sidiff.scene import SceneInfo, build_model, tip_offset
from sidiff.shapes import ShapeSpec, load_shape

__all__ = ["PegInHoleSim", "Signals", "SimulationBlowUp", "OBS_KEYS", "resolve_spec"]

#: Names of the 18 values of one observation frame, in order (SPEC.md section 2).
OBS_KEYS = (
    "f_x_ext", "f_y_ext", "f_z_ext", "tau_x_ext", "tau_y_ext", "tau_z_ext",
    "f_x_in", "f_y_in", "f_z_in", "tau_x_in", "tau_y_in", "tau_z_in",
    "v_x", "v_y", "v_z", "w_x", "w_y", "w_z",
)

_EFFORT = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)


def resolve_spec(shape: str | ShapeSpec, cfg: SceneConfig, *, clearance: float | None = None,
                 chamfer: float | None = None) -> ShapeSpec:
    """The spec of ``shape`` (a name in ``envs/shapes`` or a :class:`ShapeSpec`) with the overrides;
    a named spec without its own chamfer (angle) takes ``cfg.hole.chamfer`` (``cfg.hole.chamfer_angle``)."""
    if isinstance(shape, ShapeSpec):
        return shape if clearance is None else shape.with_clearance(clearance)
    return load_shape(shape, clearance=clearance, chamfer=chamfer, default_chamfer=cfg.hole.chamfer,
                      default_chamfer_angle=cfg.hole.chamfer_angle)


def make_mujoco_solver(model, **kwargs):
    """``newton.solvers.SolverMuJoCo(model, **kwargs)``, silencing Newton's warning that the joint order is
    not depth-first: with a compliant grasp the peg's tilt joint comes after the fingers, and the sims read
    MuJoCo's own state only (neither Newton's FK nor its body poses), so the order cannot diverge them."""
    import newton  # noqa: PLC0415

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Joint order is not in depth-first")
        return newton.solvers.SolverMuJoCo(model, **kwargs)


def mj_dof_indices(mj_model, labels: tuple[str, ...]) -> list[int]:
    """MuJoCo dof addresses of the Newton joints ``labels`` in a compiled ``MjModel``."""
    import mujoco  # noqa: PLC0415

    out = []
    for lab in labels:
        name = lab.replace("/", "_")
        jid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise RuntimeError(f"joint {name!r} not found in the compiled MuJoCo model")
        out.append(int(mj_model.jnt_dofadr[jid]))
    return out


def finger_slice(dofs: list[int]) -> slice:
    """The two finger dofs as a slice (a slice, not a list: no host-to-device index copy, CUDA-graph
    safe); 7, 8, or 9, 10 behind a compliant grasp's tilt dofs in MuJoCo's order."""
    if len(dofs) != 2 or dofs[1] != dofs[0] + 1:
        raise RuntimeError(f"expected two adjacent finger dofs, got {dofs}")
    return slice(dofs[0], dofs[0] + 2)


class SimulationBlowUp(RuntimeWarning):
    """A world's state became non-finite or ran away; it was reset to its last start state."""


@dataclass
class Signals:
    """Signals of the last control step, all (num_envs, ...) tensors, float64.

    Attributes:
        f_ext: external wrench on the EE, applied by the environment (num_envs, 6) [N, N m] in E.
        f_in: internal wrench from the applied torques, Eq. 4 (num_envs, 6) [N, N m] in E.
        twist: EE twist (num_envs, 6) [m/s, rad/s] in E.
        command: the wrench F_ff + K e + D e_dot the controller commanded (num_envs, 6) in E.
        f_ff: the feed-forward wrench applied at this step (after the filter) (num_envs, 6).
        error: pose error e (num_envs, 6) [m, rad] in E.
        tcp_pos: TCP position (num_envs, 3) [m] in B. rot: orientation of E in B (num_envs, 3, 3).
    """

    f_ext: torch.Tensor
    f_in: torch.Tensor
    twist: torch.Tensor
    command: torch.Tensor
    f_ff: torch.Tensor
    error: torch.Tensor
    tcp_pos: torch.Tensor
    rot: torch.Tensor


class PegInHoleSim:
    """N peg-in-hole worlds with the impedance controller in the loop.

    Args:
        shape: name of a spec in ``envs/shapes`` or a :class:`ShapeSpec`.
        clearance: override of the spec's clearance [m].
        chamfer: override of the hole's entrance chamfer [m].
        num_envs: number of worlds.
        seed: seed of the simulation (MuJoCo is deterministic; kept for API symmetry).
        scene_cfg: scene config (default ``envs/scene.toml``).
    """

    def __init__(self, shape: str | ShapeSpec = "cuboid", *, clearance: float | None = None,
                 chamfer: float | None = None, num_envs: int = 1, seed: int = 0,
                 scene_cfg: SceneConfig | None = None) -> None:
        import mujoco  # noqa: PLC0415

        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.cfg = scene_cfg or load_scene_config()
        self.spec = spec = resolve_spec(shape, self.cfg, clearance=clearance, chamfer=chamfer)
        self.num_envs = num_envs
        self.seed = seed
        self.dt = self.cfg.controller.dt
        self._mj = mujoco
        self.model, self.info = build_model(spec, self.cfg, num_worlds=1, device="cpu")
        c = self.cfg.contact
        self._solver = make_mujoco_solver(
            self.model, use_mujoco_cpu=True, cone=c.cone, iterations=c.iterations, ls_iterations=c.ls_iterations,
            enable_multiccd=True,
        )
        m = self._solver.mj_model
        self._patch_contacts(m, self.info)
        m.opt.timestep = self.dt
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)  # we detect blow-ups per world
        self.mj_model = m
        self._has_joint_friction = bool((m.dof_frictionloss > 0).any())
        self._friction_row = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
        self._arm_dof = mj_dof_indices(m, self.info.arm_joint_labels)
        self._finger_dof = mj_dof_indices(m, self.info.finger_joint_labels)
        if self._arm_dof != list(range(7)):
            raise RuntimeError(f"expected arm dofs 0..6, got {self._arm_dof}")
        self._finger_slice = finger_slice(self._finger_dof)
        self._finger_bias_slice = self._finger_slice  # qfrc_* share qpos' order here (not on MuJoCo Warp)
        self.datas = [mujoco.MjData(m) for _ in range(num_envs)]
        n, nv = num_envs, m.nv
        self._qpos = np.zeros((n, m.nq))
        self._qvel = np.zeros((n, nv))
        self._bias = np.zeros((n, nv))
        self._cons = np.zeros((n, nv))
        self._tau = np.zeros((n, nv))
        self._t_qpos = torch.from_numpy(self._qpos)
        self._t_qvel = torch.from_numpy(self._qvel)
        self._t_bias = torch.from_numpy(self._bias)
        self._t_cons = torch.from_numpy(self._cons)
        self._t_tau = torch.from_numpy(self._tau)

        ctl = self.cfg.controller
        f64 = torch.float64
        self.kin = ArmKinematics("cpu", f64)
        self.stiffness = torch.tensor(ctl.stiffness, dtype=f64)
        self.damping = torch.tensor(ctl.damping, dtype=f64)
        self.q_home = torch.tensor(self.cfg.robot.home_q, dtype=f64)
        self.effort = torch.tensor(_EFFORT, dtype=f64)
        self.filter = LowPassFilter(ctl.filter_cutoff, self.dt, (n, 6), dtype=f64)
        self.hole_pos = torch.tensor(self.cfg.hole.position, dtype=f64)
        self.tip_offset = tip_offset(spec, self.cfg)
        self.p_des = torch.zeros(n, 3, dtype=f64)
        self.r_des = torch.eye(3, dtype=f64).repeat(n, 1, 1)
        hist = ctl.history_steps + 1
        self._history = torch.zeros(hist, n, 18, dtype=f64)  # oldest frame first, newest last
        self.time = torch.zeros(n, dtype=f64)
        self.blown_up = torch.zeros(n, dtype=torch.bool)
        self.blowup_events: list[tuple[int, float, str]] = []
        self._start_qpos = np.zeros((n, m.nq))
        self.signals: Signals | None = None
        self.f_ext_mean = torch.zeros(n, 6, dtype=torch.float64)
        self._q_start_guess: torch.Tensor | None = None
        self.reset()

    # -- construction helpers -------------------------------------------------------------------
    def _patch_contacts(self, m, info: SceneInfo) -> None:
        """Contact parameters of ``ContactConfig`` on every colliding geom (Newton's default
        solref of 0.02 s is far too soft for a 0.1 mm clearance at 1 ms steps)."""
        c = self.cfg.contact
        for g in range(m.ngeom):
            if m.geom_contype[g] or m.geom_conaffinity[g]:
                m.geom_solref[g] = (c.timeconst, c.dampratio)
                m.geom_solimp[g] = c.solimp
                m.geom_friction[g] = (c.friction, c.torsional_friction, c.rolling_friction)

    # -- placement --------------------------------------------------------------------------------
    def start_pose(self, offsets_xy: torch.Tensor, lift: float | torch.Tensor = 0.0) -> torch.Tensor:
        """TCP positions (n, 3) [m] in B that put the peg tip centre at the hole's top surface centre
        shifted by ``offsets_xy`` (n, 2) [m] and raised by ``lift`` [m], with E aligned to B."""
        n = offsets_xy.shape[0]
        p = self.hole_pos.repeat(n, 1)
        p[:, :2] += offsets_xy
        p[:, 2] += self.tip_offset + torch.as_tensor(lift, dtype=torch.float64)
        return p

    def reset(self, offsets_xy: torch.Tensor | None = None, *, mask: torch.Tensor | None = None,
              lift: float = 1.0e-4) -> None:
        """Place the worlds in ``mask`` (default: all) at rest with the peg tip ``lift`` above the
        hole's top surface, shifted by ``offsets_xy`` (num_envs, 2) [m] in B's x-y (default: 0).
        The desired pose is set to the start pose and the filter to zero."""
        n = self.num_envs
        f64 = torch.float64
        if offsets_xy is None:
            offsets_xy = torch.zeros(n, 2, dtype=f64)
        offsets_xy = torch.as_tensor(offsets_xy, dtype=f64)
        if tuple(offsets_xy.shape) != (n, 2) or not bool(torch.isfinite(offsets_xy).all()):
            raise ValueError(f"offsets_xy must be a finite ({n}, 2) tensor [m], got shape {tuple(offsets_xy.shape)}")
        mask = torch.ones(n, dtype=torch.bool) if mask is None else torch.as_tensor(mask, dtype=torch.bool).reshape(n)
        idx = torch.nonzero(mask).flatten()
        if idx.numel() == 0:
            return
        p = self.start_pose(offsets_xy[idx], lift)
        r = torch.eye(3, dtype=f64).repeat(idx.numel(), 1, 1)
        if self._q_start_guess is None:
            self._q_start_guess = self.kin.inverse(self.start_pose(torch.zeros(1, 2, dtype=f64), lift),
                                                   torch.eye(3, dtype=f64)[None], self.q_home[None])[0]
        q = self.kin.inverse(p, r, self._q_start_guess.repeat(idx.numel(), 1))
        mj = self._mj
        for k, i in enumerate(idx.tolist()):
            d = self.datas[i]
            mj.mj_resetData(self.mj_model, d)
            d.qpos[self._arm_dof] = q[k].numpy()
            d.qpos[self._finger_dof] = self.cfg.robot.finger_opening
            self._start_qpos[i] = d.qpos
            mj.mj_forward(self.mj_model, d)
        self.p_des[idx] = p
        self.r_des[idx] = r
        self.filter.reset(mask=mask)
        self.time[idx] = 0.0
        self.blown_up[idx] = False
        # Fill the observation history with the measured frame at rest.
        self._gather(step1=False)
        _, _, _, _, jac_e, twist, f_in = self._control(torch.zeros(n, 6, dtype=f64))
        self._history[:, idx] = self._frame(jac_e, f_in, twist)[1][idx]

    def set_desired_pose(self, p_des: torch.Tensor, r_des: torch.Tensor | None = None,
                         mask: torch.Tensor | None = None) -> None:
        """Desired TCP position (n, 3) [m] and E orientation (n, 3, 3) in B of Eq. 2."""
        m = (torch.ones(self.num_envs, dtype=torch.bool, device=self.p_des.device) if mask is None
             else mask.reshape(-1).to(self.p_des.device))
        # in place: a captured CUDA graph (PegInHoleSimWarp) reads these very tensors
        self.p_des.copy_(torch.where(m[:, None], p_des.to(self.p_des), self.p_des))
        if r_des is not None:
            self.r_des.copy_(torch.where(m[:, None, None], r_des.to(self.r_des), self.r_des))

    def shift_desired_along_z(self, dz: float | torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Move the desired pose by ``dz`` [m] along z_E of the desired frame (negative = into the hole)."""
        dz = torch.as_tensor(dz).to(self.p_des).reshape(-1, 1).expand(self.num_envs, 1)
        self.set_desired_pose(self.p_des + dz * self.r_des[:, :, 2], mask=mask)

    # -- stepping ---------------------------------------------------------------------------------
    def _gather(self, step1: bool) -> None:
        """Read qpos, qvel and qfrc_bias of every world, after ``mj_step1`` when ``step1``; without
        it (after ``mj_forward``) also the constraint torques, which a step reads after ``mj_step2``."""
        mj, m = self._mj, self.mj_model
        for i, d in enumerate(self.datas):
            if step1:
                mj.mj_step1(m, d)
            else:
                self._cons[i] = self._contact_torques(d)
            self._qpos[i] = d.qpos
            self._qvel[i] = d.qvel
            self._bias[i] = d.qfrc_bias

    def _check_blowup(self) -> None:
        vmax = self.cfg.safety.max_joint_velocity
        finite = np.isfinite(self._qpos).all(axis=1) & np.isfinite(self._qvel).all(axis=1)
        fast = np.abs(np.nan_to_num(self._qvel, nan=np.inf)).max(axis=1) > vmax
        bad = np.nonzero(~finite | fast)[0]
        if bad.size == 0:
            return
        mj = self._mj
        for i in bad.tolist():
            why = "non-finite state" if not finite[i] else f"joint speed above {vmax} rad/s"
            t = float(self.time[i])
            self.blowup_events.append((i, t, why))
            warnings.warn(f"world {i} blew up at t={t:.3f} s ({why}); reset to its start state",
                          SimulationBlowUp, stacklevel=3)
            d = self.datas[i]
            mj.mj_resetData(self.mj_model, d)
            d.qpos[:] = self._start_qpos[i]
            mj.mj_step1(self.mj_model, d)
            self._qpos[i] = d.qpos
            self._qvel[i] = d.qvel
            self._bias[i] = d.qfrc_bias
        self.blown_up[torch.from_numpy(bad)] = True

    def _control(self, f_ff: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Eq. 2 at the gathered state: writes the joint torques for ``mj_step2`` and returns
        ``(command, error, tcp_pos, rot, jac_e, twist, f_in)``."""
        q = self._t_qpos[:, :7]
        qd = self._t_qvel[:, :7]
        bias = self._t_bias[:, :7]
        p, r, jac = self.kin.forward(q)
        jac_e = self.kin.to_ee(jac, r)
        twist = ee_twist(jac_e, qd)
        err = pose_error(self.p_des, self.r_des, p, r)
        cmd = impedance_wrench(f_ff, err, twist, self.stiffness, self.damping)
        ctl = self.cfg.controller
        tau = impedance_torques(cmd, jac_e, bias, qd=qd, q=q, q_home=self.q_home, ns_stiffness=ctl.nullspace_stiffness,
                                ns_damping=ctl.nullspace_damping, effort_limit=self.effort)
        f_in = wrench_from_joint_torques(tau - bias, jac_e)
        self._t_tau[:, :7] = tau
        rc = self.cfg.robot
        fs = self._finger_slice  # a slice, not a list: no host-to-device index copy (CUDA-graph safe)
        self._t_tau[:, fs] = (rc.finger_kp * (rc.finger_opening - self._t_qpos[:, fs])
                              - rc.finger_kd * self._t_qvel[:, fs] + self._t_bias[:, self._finger_bias_slice])
        return cmd, err, p, r, jac_e, twist, f_in

    def _frame(self, jac_e: torch.Tensor, f_in: torch.Tensor, twist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """External wrench from the gathered constraint torques and the 18-D frame (num_envs, 18)."""
        f_ext = wrench_from_joint_torques(self._t_cons[:, :7], jac_e)
        return f_ext, torch.cat([f_ext, f_in, twist], dim=1)

    def _step(self, f_ff: torch.Tensor) -> Signals:
        """One 1 kHz control + physics step with an already validated ``f_ff`` of the sim's dtype."""
        self._physics_begin()
        ctl = self._control(f_ff)
        self._physics_end()
        return self._finish_step(f_ff, *ctl)

    def _finish_step(self, f_ff: torch.Tensor, cmd: torch.Tensor, err: torch.Tensor, p: torch.Tensor,
                     r: torch.Tensor, jac_e: torch.Tensor, twist: torch.Tensor, f_in: torch.Tensor) -> Signals:
        """Sensing after the physics: external wrench, history, clock and :attr:`signals`."""
        f_ext, frame = self._frame(jac_e, f_in, twist)
        self._push_frame(frame)
        self.time += self.dt
        self.signals = Signals(f_ext=f_ext, f_in=f_in, twist=twist, command=cmd, f_ff=f_ff, error=err,
                               tcp_pos=p, rot=r)
        return self.signals

    def _push_frame(self, frame: torch.Tensor) -> None:
        """Shift the frame history by one step and store ``frame`` (num_envs, 18) as the newest. A shift
        rather than a ring index: no Python state changes per step, so a CUDA graph can replay it."""
        self._history[:-1] = self._history[1:].clone()
        self._history[-1] = frame

    def _physics_begin(self) -> None:
        """Positions, velocities and C q_dot + g of every world into the ``_t_*`` views (MuJoCo C:
        ``mj_step1``), with blow-up detection."""
        self._gather(step1=True)
        self._check_blowup()

    def _physics_end(self) -> None:
        """Apply ``_t_tau`` and finish the step (MuJoCo C: ``mj_step2``); constraint torques into
        ``_t_cons``."""
        mj, m = self._mj, self.mj_model
        for i, d in enumerate(self.datas):
            d.qfrc_applied[:] = self._tau[i]
            mj.mj_step2(m, d)
            self._cons[i] = self._contact_torques(d)

    def _contact_torques(self, d) -> np.ndarray:
        """``qfrc_constraint`` without the joints' friction-loss rows: the joint torques of the contacts
        alone, which is what a wrist sensor (or the Franka's link-side torque sensors) measures."""
        if not self._has_joint_friction:
            return d.qfrc_constraint
        out = d.qfrc_constraint.copy()
        k = d.nefc
        rows = d.efc_type[:k] == self._friction_row
        out[d.efc_id[:k][rows]] -= d.efc_force[:k][rows]  # one friction-loss row per dof: ids are unique
        return out

    def control_step(self, f_ff: torch.Tensor) -> Signals:
        """One 1 kHz step: Eq. 2 with the feed-forward wrench ``f_ff`` (num_envs, 6) [N, N m] in E
        applied as given (no filter), then physics. Returns the signals of this step."""
        return self._step(check_wrench(f_ff, self.num_envs).to(self.p_des))

    def policy_step(self, f_ff: torch.Tensor, decimation: int | None = None) -> Signals:
        """Hold the policy's ``f_ff`` (num_envs, 6) for ``decimation`` 1 kHz steps through the
        second-order low-pass filter. Returns the signals of the last step; ``f_ext_mean`` (num_envs, 6)
        holds the external wrench averaged over the tick, as a 1 kHz force reading integrates it."""
        f_ff = check_wrench(f_ff, self.num_envs).to(self.p_des)
        return self._tick(f_ff, decimation or self.cfg.controller.decimation)

    def _tick(self, f_ff: torch.Tensor, steps: int) -> Signals:
        """``steps`` filtered 1 kHz steps holding a validated ``f_ff``; state updated in place only."""
        self.f_ext_mean.zero_()
        for _ in range(steps):
            sig = self._step(self.filter(f_ff))
            self.f_ext_mean += sig.f_ext
        self.f_ext_mean /= steps
        return sig

    # -- observations -----------------------------------------------------------------------------
    def observation(self) -> torch.Tensor:
        """The 36-D model input (num_envs, 36): the 18 values of :data:`OBS_KEYS` now, then the same
        18 values ``history_steps`` ms earlier (SPEC.md section 2)."""
        return torch.cat([self._history[-1], self._history[0]], dim=1)

    def tcp_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current TCP position (n, 3) [m] and E orientation (n, 3, 3) in B."""
        p, r, _ = self.kin.forward(torch.from_numpy(np.stack([d.qpos[:7] for d in self.datas])))
        return p, r

    def depth(self) -> torch.Tensor:
        """Depth of the peg tip below the hole's top surface (n,) [m] (negative: above it)."""
        p, _ = self.tcp_pose()
        return self.hole_pos[2] + self.tip_offset - p[:, 2]

    def qpos(self) -> np.ndarray:
        """Joint positions of all worlds (num_envs, nq) [rad, m]; a copy."""
        return np.stack([d.qpos.copy() for d in self.datas])
