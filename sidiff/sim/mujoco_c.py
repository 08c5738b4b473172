"""The MuJoCo C backend: CPU, float64, one ``MjData`` per world on one compiled ``MjModel``.

Newton builds the model and ``SolverMuJoCo`` compiles it; Newton's MuJoCo C path simulates one world per
model and its ``step`` copies the whole state through Warp kernels twice per step (~0.6 ms on 2 cores,
more than the physics itself), so this backend drives the ``MjData`` directly with ``mj_step1`` /
``mj_step2``: positions, velocities and ``qfrc_bias`` are read at the start of the step (after
``mj_step1``), the core's torques go into ``qfrc_applied``, and ``qfrc_constraint`` of the same step, less
the joints' friction-loss rows, is the contact torque.
"""

from __future__ import annotations

import numpy as np
import torch

from sidiff.config import SceneConfig
from sidiff.scene import build_model
from sidiff.shapes import ShapeSpec
from sidiff.sim.backend import (
    OVERFLOW_CONTACTS,
    OVERFLOW_ROWS,
    PhysicsBackend,
    canonical_dof_order,
    finger_slice,
    hole_geom_ids,
    hole_geom_poses,
    make_mujoco_solver,
    mj_dof_indices,
    patch_contacts_host,
)

__all__ = ["MujocoCBackend"]


class MujocoCBackend(PhysicsBackend):
    """``num_envs`` worlds of ``spec`` on MuJoCo C (see :class:`~sidiff.sim.backend.PhysicsBackend`).

    Extra attributes: ``datas`` (one ``MjData`` per world) and ``mj_model``, for inspection and tests.
    """

    name = "mujoco"

    def __init__(self, spec: ShapeSpec, cfg: SceneConfig, num_envs: int) -> None:
        import mujoco  # noqa: PLC0415

        self._mj = mujoco
        self.cfg = cfg
        self.num_envs = n = num_envs
        self.dt = cfg.controller.dt
        self.device, self.dtype = torch.device("cpu"), torch.float64
        self.model, self.info = build_model(spec, cfg, num_worlds=1, device="cpu")
        c = cfg.contact
        self._solver = make_mujoco_solver(self.model, use_mujoco_cpu=True, cone=c.cone, iterations=c.iterations,
                                          ls_iterations=c.ls_iterations, enable_multiccd=True)
        m = self._solver.mj_model
        patch_contacts_host(m, c)
        m.opt.timestep = self.dt
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)  # the core detects blow-ups per world
        self.mj_model = m
        self.nq = m.nq
        self._has_joint_friction = bool((m.dof_frictionloss > 0).any())
        self._friction_row = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
        arm = mj_dof_indices(m, self.info.arm_joint_labels)
        if arm != list(range(7)):
            raise RuntimeError(f"expected arm dofs 0..6, got {arm}")
        self._finger_dof = mj_dof_indices(m, self.info.finger_joint_labels)
        fs = finger_slice(self._finger_dof)
        self._order = canonical_dof_order(m, self.info.arm_joint_labels, self.info.finger_joint_labels)
        self.datas = [mujoco.MjData(m) for _ in range(n)]
        self._ovf_episodes = 0  # overflowed_episodes()
        nv = m.nv
        self._qpos, self._qvel = np.zeros((n, m.nq)), np.zeros((n, nv))
        self._bias, self._cons, self._tau = np.zeros((n, nv)), np.zeros((n, nv)), np.zeros((n, nv))
        self._start_qpos = np.zeros((n, m.nq))
        t_q, t_qd = torch.from_numpy(self._qpos), torch.from_numpy(self._qvel)
        t_bias, t_cons, t_tau = (torch.from_numpy(a) for a in (self._bias, self._cons, self._tau))
        self.q_raw, self.qd_raw = t_q, t_qd
        self.q_arm, self.qd_arm, self.bias_arm = t_q[:, :7], t_qd[:, :7], t_bias[:, :7]
        self.contact_arm, self.tau_arm = t_cons[:, :7], t_tau[:, :7]
        self.q_fingers, self.qd_fingers, self.bias_fingers = t_q[:, fs], t_qd[:, fs], t_bias[:, fs]
        self.tau_fingers = t_tau[:, fs]
        # the grasp's dofs under the hand, in the canonical layout's order: the slide along z_TCP (MuJoCo's
        # dof 7, with a grasp slide), then the two tilt hinges (7, 8, or 8, 9 behind the slide)
        rc = cfg.robot
        slide = [7] if rc.grasp_slide_stiffness > 0 else []
        tilt = [7 + len(slide), 8 + len(slide)] if rc.grasp_stiffness > 0 else []
        if self._order[9:] != slide + tilt:
            raise RuntimeError(f"expected the grasp's dofs at {slide + tilt} (slide, tilt), got {self._order[9:]}")
        self._grasp_dof = tilt
        self.tau_grasp = t_tau[:, tilt[0]:tilt[-1] + 1] if tilt else t_tau[:, 0:0]
        # the hole: nominal geom poses, and per world the turned ones (written into the shared model before
        # each world's position stage while any world's hole is turned)
        self._hole = hole_geom_ids(m)
        self._hole_pos0 = torch.from_numpy(m.geom_pos[self._hole].copy())
        self._hole_quat0 = torch.from_numpy(m.geom_quat[self._hole].copy())
        self._hole_pos = np.repeat(m.geom_pos[self._hole][None], n, axis=0)
        self._hole_quat = np.repeat(m.geom_quat[self._hole][None], n, axis=0)
        self._hole_turned = np.zeros(n, dtype=bool)
        self._any_turned = False
        self._pivot = torch.tensor(cfg.hole.position, dtype=torch.float64)

    # -- protocol -----------------------------------------------------------------------------------
    def _read(self, i: int, d) -> None:
        """World ``i``'s positions, velocities and bias torques into the views."""
        self._qpos[i] = d.qpos
        self._qvel[i] = d.qvel
        self._bias[i] = d.qfrc_bias

    def _step2(self, i: int, d) -> None:
        """Apply world ``i``'s torques and finish its step; the views show the state after it (tcp_pose)."""
        d.qfrc_applied[:] = self._tau[i]
        self._mj.mj_step2(self.mj_model, d)
        self._qpos[i] = d.qpos
        self._qvel[i] = d.qvel

    def _place_hole(self, i: int) -> None:
        """World ``i``'s hole pose into the shared model (only while some world's hole is turned)."""
        if self._any_turned:
            self.mj_model.geom_pos[self._hole] = self._hole_pos[i]
            self.mj_model.geom_quat[self._hole] = self._hole_quat[i]

    def begin_step(self) -> None:
        mj, m = self._mj, self.mj_model
        for i, d in enumerate(self.datas):
            self._place_hole(i)
            mj.mj_step1(m, d)
            self._read(i, d)

    def sense(self) -> None:
        for i, d in enumerate(self.datas):
            self._cons[i] = self._contact_torques(d)

    def physics(self) -> None:
        for i, d in enumerate(self.datas):
            self._step2(i, d)

    def end_step(self) -> None:
        for i, d in enumerate(self.datas):  # one pass over the worlds: physics and sensing per world
            self._step2(i, d)
            self._cons[i] = self._contact_torques(d)

    def reset(self, q_arm: torch.Tensor, mask: torch.Tensor, grasp_tilt: torch.Tensor | None = None) -> None:
        mj, m = self._mj, self.mj_model
        idx = torch.nonzero(mask.reshape(-1)).flatten().tolist()
        q = q_arm.detach().to("cpu", torch.float64).numpy()
        tilt = (None if grasp_tilt is None or not self._grasp_dof
                else grasp_tilt.detach().to("cpu", torch.float64).numpy())
        for i in idx:
            d = self.datas[i]
            self._ovf_episodes += bool(self._overflow_of(d))  # overflowed_episodes(): before mj_resetData clears it
            mj.mj_resetData(m, d)
            d.qpos[:7] = q[i]
            d.qpos[self._finger_dof] = self.cfg.robot.finger_opening
            if tilt is not None:
                d.qpos[m.jnt_qposadr[m.dof_jntid[self._grasp_dof]]] = tilt[i]
            self._start_qpos[i] = d.qpos
            self._place_hole(i)
            mj.mj_forward(m, d)
        # every world's views (the state after mj_forward for the reset ones), contact torques included
        for i, d in enumerate(self.datas):
            self._cons[i] = self._contact_torques(d)
            self._read(i, d)

    def overflow(self) -> torch.Tensor:
        """MuJoCo C's own buffer warnings since each world's last reset (``mj_resetData`` clears them): a full
        contact buffer (``mjWARN_CONTACTFULL``) and a full constraint buffer (``mjWARN_CNSTRFULL``)."""
        return torch.tensor([self._overflow_of(d) for d in self.datas], dtype=torch.int32)

    def _overflow_of(self, d) -> int:
        """One world's :meth:`overflow` bits, from its ``MjData`` warnings."""
        w = self._mj.mjtWarning
        return ((OVERFLOW_CONTACTS if d.warning[w.mjWARN_CONTACTFULL].number else 0)
                | (OVERFLOW_ROWS if d.warning[w.mjWARN_CNSTRFULL].number else 0))

    def overflowed_episodes(self) -> int:
        return self._ovf_episodes

    def engine_overflow(self) -> torch.Tensor:
        return torch.tensor([sum(1 << k for k in range(len(d.warning)) if d.warning[k].number) for d in self.datas],
                            dtype=torch.int32)

    def engine_overflow_names(self, bits: int) -> list[str]:
        return [self._mj.mjtWarning(k).name for k in range(int(self._mj.mjtWarning.mjNWARNING))
                if int(bits) >> k & 1]

    def restore(self, mask: torch.Tensor) -> None:
        mj, m = self._mj, self.mj_model
        for i in torch.nonzero(mask.reshape(-1)).flatten().tolist():
            d = self.datas[i]
            mj.mj_resetData(m, d)
            d.qpos[:] = self._start_qpos[i]
            self._place_hole(i)
            mj.mj_step1(m, d)
            self._read(i, d)

    def set_hole_pose(self, quat: torch.Tensor, mask: torch.Tensor) -> None:
        idx = torch.nonzero(mask.reshape(-1).cpu()).flatten()
        if idx.numel() == 0:
            return
        q = quat.detach().to("cpu", torch.float64)[idx]
        pos, qq = hole_geom_poses(self._hole_pos0, self._hole_quat0, q, self._pivot)
        self._hole_pos[idx.numpy()] = pos.numpy()
        self._hole_quat[idx.numpy()] = qq.numpy()
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
        self._hole_turned[idx.numpy()] = ~torch.isclose(q, identity, rtol=0.0, atol=1e-15).all(dim=1).numpy()
        self._any_turned = bool(self._hole_turned.any())
        if not self._any_turned:  # every hole back at its nominal pose: restore the shared model once
            self.mj_model.geom_pos[self._hole] = self._hole_pos0.numpy()
            self.mj_model.geom_quat[self._hole] = self._hole_quat0.numpy()

    def qpos(self) -> np.ndarray:
        return np.stack([d.qpos[self._order] for d in self.datas])

    def body_names(self) -> list[str]:
        mj, m = self._mj, self.mj_model
        return [mj.mj_id2name(m, mj.mjtObj.mjOBJ_BODY, b) or f"body_{b}" for b in range(1, m.nbody)]

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        pos = np.stack([d.xpos[1:].copy() for d in self.datas])
        quat = np.stack([d.xquat[1:].copy() for d in self.datas])
        return pos, quat

    # -- helpers ------------------------------------------------------------------------------------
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
