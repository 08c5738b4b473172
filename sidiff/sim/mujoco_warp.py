"""The MuJoCo Warp backend: N separate Newton worlds stepped by ``SolverMuJoCo`` (MuJoCo Warp) on a CUDA
device (or, slowly, Warp's CPU device), float32, the views aliasing Warp's arrays (no copies).

Differences from MuJoCo C (docs/physics.md):
- ``bias_arm`` (C q_dot + g) is MuJoCo Warp's ``qfrc_bias`` of the previous step (1 ms old): the solver
  computes it inside ``step`` and there is no split step to read it at the current state.
- Resets and restores are masked device writes, without a host sync; graph-capable on CUDA.
- :meth:`body_poses` are those of the last step's kinematics (computed at its start, 1 ms old).
- Newton's own forward kinematics after each step (``State.body_q``) is skipped unless ``newton_fk=True``
  (:func:`~sidiff.sim.backend.skip_newton_fk`): nothing here reads Newton's body poses.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager

import numpy as np
import torch

from sidiff.config import SceneConfig
from sidiff.scene import build_model, quiet_warp
from sidiff.shapes import ShapeSpec
from sidiff.sim.backend import (
    OVERFLOW_CONTACTS,
    OVERFLOW_OTHER,
    OVERFLOW_ROWS,
    PhysicsBackend,
    finger_slice,
    hole_geom_ids,
    hole_geom_poses,
    make_mujoco_solver,
    mj_dof_indices,
    quat_to_matrix,
    raise_epa_horizon,
    warp_capacities,
    warp_epa_horizon,
)

__all__ = ["MujocoWarpBackend"]

_OR_KERNEL: list = []


def _or_kernel(wp):
    """A Warp kernel ``dst[i] |= src[i]`` over int32 arrays (built once per process)."""
    if not _OR_KERNEL:
        @wp.kernel(enable_backward=False)
        def or_into(src: wp.array(dtype=wp.int32), dst: wp.array(dtype=wp.int32)):
            i = wp.tid()
            dst[i] = dst[i] | src[i]

        _OR_KERNEL.append(or_into)
    return _OR_KERNEL[0]


class MujocoWarpBackend(PhysicsBackend):
    """``num_envs`` worlds of ``spec`` on MuJoCo Warp on ``device`` (``"cuda[:k]"`` or ``"cpu"``, Warp's CPU
    device), see :class:`~sidiff.sim.backend.PhysicsBackend`."""

    name = "warp"

    def __init__(self, spec: ShapeSpec, cfg: SceneConfig, num_envs: int, device: str | torch.device = "cuda:0",
                 newton_fk: bool = False) -> None:
        import mujoco  # noqa: PLC0415

        wp = quiet_warp()
        self._wp = wp
        self.cfg = cfg
        self.num_envs = n = num_envs
        self.dt = cfg.controller.dt
        self.device, self.dtype = torch.device(device), torch.float32
        self.graph_capable = self.device.type == "cuda"
        wp_device = str(self.device) if self.device.type == "cuda" else "cpu"
        self.model, self.info = build_model(spec, cfg, num_worlds=n, device=wp_device, separate_worlds=True)
        c = cfg.contact
        holes = len(self.info.hole_shapes)
        self.nconmax, self.njmax = warp_capacities(holes, c.nconmax, c.njmax)
        self.epa_horizon = raise_epa_horizon(warp_epa_horizon(holes, c.epa_horizon))
        self._solver = make_mujoco_solver(self.model, use_mujoco_cpu=False, separate_worlds=True, cone=c.cone,
                                          iterations=c.iterations, ls_iterations=c.ls_iterations,
                                          enable_multiccd=True, nconmax=self.nconmax, njmax=self.njmax,
                                          newton_fk=newton_fk)
        self.mj_model = self._solver.mj_model
        from mujoco_warp import OverflowType as O  # noqa: PLC0415, N817

        # solver and line-search iteration limits are recorded per world (engine_overflow) and counted per trial
        # by run_trials; MuJoCo Warp's own print of them, once a tick per world, is silenced (capacity
        # overflows still print). The mask is compiled into the kernels, so it is set before the first step.
        opt = self._solver.mjw_model.opt
        opt.warn_overflow = int(opt.warn_overflow) & ~int(O.ITERATIONS | O.LS_ITERATIONS)
        self._patch_contacts()
        self._state, self._state_next = self.model.state(), self.model.state()
        self._ctrl = self.model.control()
        nq = self.model.joint_coord_count // n
        nv = self.model.joint_dof_count // n
        grasp = (2 if cfg.robot.grasp_stiffness > 0 else 0) + (1 if cfg.robot.grasp_slide_stiffness > 0 else 0)
        if nq != 9 + grasp or nv != 9 + grasp:
            raise RuntimeError(f"expected {9 + grasp} coordinates per world (7 arm, 2 fingers, {grasp} grasp), "
                               f"got {nq}, {nv}")
        self.nq = nq
        to_t = wp.to_torch
        data = self._solver.mjw_data
        # Newton's order (joint_q, joint_qd, joint_f: arm, fingers, grasp slide, grasp tilt) is the protocol's layout;
        # MuJoCo's (qfrc_*: the grasp's dofs under the hand, before the fingers) agrees on the arm only
        t_q = to_t(self._state.joint_q).view(n, nq)
        t_qd = to_t(self._state.joint_qd).view(n, nv)
        t_bias = to_t(data.qfrc_bias).view(n, nv)
        self._t_cons_all = to_t(data.qfrc_constraint).view(n, nv)
        self._has_joint_friction = bool((self.mj_model.dof_frictionloss > 0).any())
        # contact torques only: qfrc_constraint itself, or a copy less the friction rows (sense)
        self._t_cons = torch.zeros_like(self._t_cons_all) if self._has_joint_friction else self._t_cons_all
        self._friction_row = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)  # MuJoCo Warp numbers them alike
        if self._has_joint_friction:  # aliased views of MuJoCo Warp's constraint rows (int32 ids)
            efc = data.efc
            self._efc_type = to_t(efc.type).view(n, -1)
            self._efc_id = to_t(efc.id).view(n, -1)
            self._efc_force = to_t(efc.force).view(n, -1)
            self._nefc = to_t(data.nefc).view(n, 1)
            self._efc_row = torch.arange(self._efc_type.shape[1], device=self._efc_type.device)[None]
        t_tau = to_t(self._ctrl.joint_f).view(n, nv)
        fs = slice(7, 9)
        fbias = finger_slice(mj_dof_indices(self.mj_model, self.info.finger_joint_labels))
        self._t_q, self._t_qd, self._t_bias = t_q, t_qd, t_bias
        self.q_raw, self.qd_raw = t_q, t_qd
        self.q_arm, self.qd_arm, self.bias_arm = t_q[:, :7], t_qd[:, :7], t_bias[:, :7]
        self.contact_arm, self.tau_arm = self._t_cons[:, :7], t_tau[:, :7]
        self.q_fingers, self.qd_fingers, self.bias_fingers = t_q[:, fs], t_qd[:, fs], t_bias[:, fbias]
        self.tau_fingers = t_tau[:, fs]
        self._t_tau, self._finger_bias_col = t_tau, fbias.start
        # Newton's order: the tilt hinges last (empty without a grasp)
        self.tau_grasp = t_tau[:, nq - 2:nq] if cfg.robot.grasp_stiffness > 0 else t_tau[:, 0:0]
        self._start_q = torch.zeros(n, nq, dtype=self.dtype, device=self.device)
        # the hole's geoms: MuJoCo Warp keeps geom poses per world, so a turned hole is a masked device write
        mjw = self._solver.mjw_model
        self._hole = torch.tensor(hole_geom_ids(self.mj_model), dtype=torch.long, device=self.device)
        self._t_geom_pos = to_t(mjw.geom_pos).view(n, -1, 3)
        self._t_geom_quat = to_t(mjw.geom_quat).view(n, -1, 4)
        # ... and the world-frame poses the collision reads: MuJoCo Warp's kinematics does not recompute the
        # world body's geoms (they keep the poses of the first forward pass), so a turned hole is written into
        # the data too (world body at the origin: world pose = model pose)
        self._t_geom_xpos = to_t(data.geom_xpos).view(n, -1, 3)
        self._t_geom_xmat = to_t(data.geom_xmat).view(n, -1, 3, 3)
        self._hole_pos0 = self._t_geom_pos[0, self._hole].to(torch.float64).clone()
        self._hole_quat0 = self._t_geom_quat[0, self._hole].to(torch.float64).clone()
        self._pivot = torch.tensor(cfg.hole.position, dtype=torch.float64, device=self.device)
        self._graph_refs: list = []  # Warp graphs of captures, kept alive with the captures that use them
        # MuJoCo Warp's per-world overflow bitmask (OverflowType) of each step (Newton clears it before the
        # step), OR-ed into an accumulator by a Warp kernel after it (graph-safe); reset() clears it per world
        self._overflow_acc = wp.zeros(n, dtype=wp.int32, device=wp_device)
        self._t_overflow = to_t(self._overflow_acc)
        self._or_into = _or_kernel(wp)
        self._step_overflow = data.overflow
        contacts = O.BROADPHASE | O.NARROWPHASE | O.CCD | O.HFIELD | O.EPA_HORIZON
        rows = O.NEFC | O.NJMAX_NNZ
        other = O.ALL & ~(contacts | rows | O.ITERATIONS | O.LS_ITERATIONS)  # iteration limits are no overflow
        self._overflow_bits = ((int(contacts), OVERFLOW_CONTACTS), (int(rows), OVERFLOW_ROWS),
                               (int(other), OVERFLOW_OTHER))
        self._capacity_bits = int(contacts | rows | other)
        self._ovf_episodes = torch.zeros((), dtype=torch.int64, device=self.device)  # overflowed_episodes()

    def _patch_contacts(self) -> None:
        """``ContactConfig`` on every colliding geom of every world of the MuJoCo Warp model."""
        c = self.cfg.contact
        m = self._solver.mjw_model
        wp = self._wp
        colliding = self.mj_model.geom_contype != 0
        for name, value in (("geom_solref", (c.timeconst, c.dampratio)), ("geom_solimp", c.solimp),
                            ("geom_friction", (c.friction, c.torsional_friction, c.rolling_friction))):
            arr = getattr(m, name)
            host = arr.numpy()
            host[..., colliding, :] = value
            getattr(m, name).assign(wp.array(host, dtype=arr.dtype, device=arr.device))

    # -- protocol -----------------------------------------------------------------------------------
    def begin_step(self) -> None:
        """Nothing to read: the views alias the solver's state (bias of the previous step)."""

    def physics(self) -> None:
        """One MuJoCo Warp step of every world (Warp work only: what a Warp graph can hold)."""
        self._solver.step(self._state, self._state_next, self._ctrl, None, self.dt)
        self._wp.copy(self._state.joint_q, self._state_next.joint_q)
        self._wp.copy(self._state.joint_qd, self._state_next.joint_qd)
        self._wp.launch(self._or_into, dim=self.num_envs, inputs=[self._step_overflow], outputs=[self._overflow_acc],
                        device=self._overflow_acc.device)

    def sense(self) -> None:
        """``qfrc_constraint`` less the friction-loss rows, so the wrist sensor sees contacts only."""
        if self._has_joint_friction:
            self._t_cons.copy_(self._t_cons_all)
            rows = (self._efc_type == self._friction_row) & (self._efc_row < self._nefc)
            ids = torch.where(rows, self._efc_id, 0).long()
            self._t_cons.scatter_add_(1, ids, -torch.where(rows, self._efc_force, 0.0))

    def reset(self, q_arm: torch.Tensor, mask: torch.Tensor, grasp_tilt: torch.Tensor | None = None) -> None:
        n = self.num_envs
        full = torch.zeros(n, self.nq, dtype=self.dtype, device=self.device)  # the grasp's tilt starts at 0
        full[:, :7] = q_arm.to(self.device, self.dtype)
        full[:, 7:9] = self.cfg.robot.finger_opening
        if grasp_tilt is not None and self.tau_grasp.shape[1]:
            full[:, self.nq - 2:] = grasp_tilt.to(self.device, self.dtype)
        m1 = mask.reshape(n, 1).to(self.device)
        self._start_q.copy_(torch.where(m1, full, self._start_q))
        self._t_q.copy_(torch.where(m1, full, self._t_q))
        for t in (self._t_qd, self._t_bias, self._t_cons):
            t.masked_fill_(m1, 0.0)
        reset = mask.reshape(n).to(self.device)
        self._ovf_episodes += ((self._t_overflow & self._capacity_bits) != 0).logical_and(reset).sum()  # no sync
        self._t_overflow.masked_fill_(reset, 0)

    def overflow(self) -> torch.Tensor:
        raw = self._t_overflow.to("cpu", torch.int32)
        out = torch.zeros_like(raw)
        for engine, ours in self._overflow_bits:
            out |= torch.where((raw & engine) != 0, ours, 0).to(torch.int32)
        return out

    def overflowed_episodes(self) -> int:
        return int(self._ovf_episodes)

    def engine_overflow(self) -> torch.Tensor:
        return self._t_overflow.to("cpu", torch.int32)

    def engine_overflow_names(self, bits: int) -> list[str]:
        from mujoco_warp import OverflowType  # noqa: PLC0415

        return [f.name for f in OverflowType if f.value and (f.value & (f.value - 1)) == 0 and int(bits) & f.value]

    def restore(self, mask: torch.Tensor) -> None:
        m1 = mask.reshape(-1, 1)
        q, qd = self._t_q, self._t_qd
        q.copy_(torch.where(m1, self._start_q, q))
        qd.copy_(torch.where(m1, torch.zeros_like(qd), qd))
        self._t_bias.copy_(torch.nan_to_num(self._t_bias, nan=0.0, posinf=0.0, neginf=0.0))

    def set_hole_pose(self, quat: torch.Tensor, mask: torch.Tensor) -> None:
        pos, qq = hole_geom_poses(self._hole_pos0, self._hole_quat0, quat.to(self.device, torch.float64),
                                  self._pivot)
        m = mask.reshape(-1).to(self.device)
        idx = self._hole
        rot = quat_to_matrix(qq)
        for dst, val in ((self._t_geom_pos, pos), (self._t_geom_quat, qq), (self._t_geom_xpos, pos),
                         (self._t_geom_xmat, rot)):
            dst[:, idx] = torch.where(m.view(-1, *[1] * (val.dim() - 1)), val.to(self.dtype), dst[:, idx])

    def qpos(self) -> np.ndarray:
        return self._t_q.detach().cpu().numpy().astype(np.float64)

    def body_names(self) -> list[str]:
        import mujoco  # noqa: PLC0415

        m = self.mj_model
        return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body_{b}" for b in range(1, m.nbody)]

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        d = self._solver.mjw_data
        pos = self._wp.to_torch(d.xpos).detach().cpu().numpy()[:, 1:].astype(np.float64)
        quat = self._wp.to_torch(d.xquat).detach().cpu().numpy()[:, 1:].astype(np.float64)
        return pos, quat

    def fused_views(self) -> dict:
        """The full-width tensors a fused step (:mod:`sidiff.sim.fused`) reads and writes: ``q``, ``qd``,
        ``start_q`` (n, nq) and ``tau`` (n, nv) in Newton's order; ``bias``, ``cons_all`` (``qfrc_constraint``)
        and ``cons`` (the contact torques) (n, nv) in MuJoCo's; ``finger_bias_col``, the fingers' first column
        of ``bias``; ``efc``: (type, id, force, nefc) of the constraint rows where the joints have friction
        loss (else None); ``friction_type``, the friction-loss row type."""
        efc = ((self._efc_type, self._efc_id, self._efc_force, self._nefc) if self._has_joint_friction else None)
        return {"q": self._t_q, "qd": self._t_qd, "bias": self._t_bias, "start_q": self._start_q, "tau": self._t_tau,
                "cons_all": self._t_cons_all, "cons": self._t_cons, "finger_bias_col": self._finger_bias_col,
                "efc": efc, "friction_type": self._friction_row}

    # -- CUDA graphs --------------------------------------------------------------------------------
    def stream_scope(self, stream):
        """A context in which Warp launches go to the torch CUDA ``stream`` (made before a capture on it)."""
        wp = self._wp
        return wp.ScopedStream(wp.stream_from_torch(stream))

    def joined_capture(self, stream, torch_capture):
        wp = self._wp
        wstream = wp.stream_from_torch(stream)  # before the capture begins: making a Warp stream is not capturable

        @contextmanager
        def joined():
            with wp.ScopedStream(wstream), torch_capture:
                wp.capture_begin(stream=wstream, external=True)
                try:
                    yield
                finally:
                    self._graph_refs.append(wp.capture_end(stream=wstream))  # Warp frees a capture's memory with it

        return joined()

    def capture_physics(self, stream) -> Callable[[], None]:
        wp = self._wp
        wstream = wp.stream_from_torch(stream)
        with wp.ScopedStream(wstream), wp.ScopedCapture(stream=wstream) as cap:
            self.physics()
        graph = cap.graph
        self._graph_refs.append(graph)
        device = self.device

        def replay() -> None:
            wp.capture_launch(graph, stream=wp.stream_from_torch(torch.cuda.current_stream(device)))

        return replay
