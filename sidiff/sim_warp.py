"""The MuJoCo Warp backend of :class:`~sidiff.sim.PegInHoleSim`: N separate Newton worlds stepped by
``SolverMuJoCo`` (MuJoCo Warp) on a CUDA device (or, slowly, Warp's CPU device), with the same
controller and observations, all in float32 torch tensors that alias Warp's arrays (no copies).

Differences from the MuJoCo C path (docs/physics.md):
- C q_dot + g is MuJoCo Warp's ``qfrc_bias`` of the previous step (1 ms old): the solver computes it
  inside ``step`` and there is no split step to read it at the current state.
- Blow-ups are detected and the worlds reset on the device without a host sync; ``blown_up`` is set,
  no warning is raised (read ``blown_up`` when you want to know).
- On CUDA, :meth:`policy_step` replays a CUDA graph of the whole policy tick (``decimation`` filtered
  control + physics steps) captured on the second call (the first runs eagerly and loads every
  kernel). ``graph="whole"`` captures the tick into one torch graph with Warp joining the capture
  (``wp.capture_begin(external=True)``); ``"split"`` replays, per 1 ms step, a torch graph of the
  controller, a Warp graph of the physics and a torch graph of the sensing; ``"auto"`` tries them in
  that order and falls back to eager stepping with a warning; ``"off"`` never captures. Every buffer
  the graph touches is updated in place, so reading state between ticks is always current.
"""

from __future__ import annotations

import os
import traceback
import warnings

import torch

from sidiff.config import SceneConfig, load_scene_config
from sidiff.controller import LowPassFilter, check_wrench
from sidiff.kinematics import ArmKinematics
from sidiff.scene import build_model, tip_offset
from sidiff.shapes import ShapeSpec
from sidiff.sim import (
    _EFFORT,
    PegInHoleSim,
    Signals,
    finger_slice,
    make_mujoco_solver,
    mj_dof_indices,
    resolve_spec,
)

__all__ = ["GRAPH_MODES", "PegInHoleSimWarp"]

#: How :meth:`PegInHoleSimWarp.policy_step` uses CUDA graphs (module docstring).
GRAPH_MODES = ("auto", "whole", "split", "off")


class PegInHoleSimWarp(PegInHoleSim):
    """Same API as :class:`PegInHoleSim`, physics in MuJoCo Warp. Args as there, plus ``device``
    (a Warp/torch device string, e.g. ``"cuda:0"``) and ``graph`` (``"auto"``, ``"whole"``, ``"split"``
    or ``"off"``: how :meth:`policy_step` uses CUDA graphs; ignored on the CPU)."""

    def __init__(self, shape: str | ShapeSpec = "cuboid", *, clearance: float | None = None,
                 chamfer: float | None = None, num_envs: int = 1, seed: int = 0,
                 scene_cfg: SceneConfig | None = None, device: str = "cuda:0", graph: str = "auto") -> None:
        import mujoco  # noqa: PLC0415
        import warp as wp  # noqa: PLC0415

        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if graph not in GRAPH_MODES:
            raise ValueError(f"graph must be one of {GRAPH_MODES}, got {graph!r}")
        self.cfg = scene_cfg or load_scene_config()
        self.spec = resolve_spec(shape, self.cfg, clearance=clearance, chamfer=chamfer)
        self.num_envs, self.seed = num_envs, seed
        self.dt = self.cfg.controller.dt
        self._wp = wp
        self.device = torch.device(device)
        wp_device = str(self.device) if self.device.type == "cuda" else "cpu"
        self.model, self.info = build_model(self.spec, self.cfg, num_worlds=num_envs, device=wp_device,
                                             separate_worlds=True)
        c = self.cfg.contact
        self._solver = make_mujoco_solver(
            self.model, use_mujoco_cpu=False, separate_worlds=True, cone=c.cone, iterations=c.iterations,
            ls_iterations=c.ls_iterations, enable_multiccd=True,
        )
        self._patch_contacts_warp()
        self._state, self._state_next = self.model.state(), self.model.state()
        self._ctrl = self.model.control()
        n = num_envs
        nq = self.model.joint_coord_count // n
        nv = self.model.joint_dof_count // n
        grasp = 2 if self.cfg.robot.grasp_stiffness > 0 else 0
        if nq != 9 + grasp or nv != 9 + grasp:
            raise RuntimeError(f"expected {9 + grasp} coordinates per world (7 arm, 2 fingers, {grasp} grasp), "
                               f"got {nq}, {nv}")
        to_t = wp.to_torch
        self._t_qpos = to_t(self._state.joint_q).view(n, nq)
        self._t_qvel = to_t(self._state.joint_qd).view(n, nv)
        self._t_bias = to_t(self._solver.mjw_data.qfrc_bias).view(n, nv)
        self._t_cons_all = to_t(self._solver.mjw_data.qfrc_constraint).view(n, nv)
        efc = self._solver.mjw_data.efc
        self._has_joint_friction = bool((self._solver.mj_model.dof_frictionloss > 0).any())
        # contact torques only: qfrc_constraint itself, or a copy less the friction rows (_physics_end)
        self._t_cons = torch.zeros_like(self._t_cons_all) if self._has_joint_friction else self._t_cons_all
        self._friction_row = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)  # MuJoCo Warp numbers them alike
        if self._has_joint_friction:  # aliased views of MuJoCo Warp's constraint rows (int32 ids)
            self._efc_type = to_t(efc.type).view(n, -1)
            self._efc_id = to_t(efc.id).view(n, -1)
            self._efc_force = to_t(efc.force).view(n, -1)
            self._nefc = to_t(self._solver.mjw_data.nefc).view(n, 1)
            self._efc_row = torch.arange(self._efc_type.shape[1], device=self._efc_type.device)[None]
        self._t_tau = to_t(self._ctrl.joint_f).view(n, nv)
        # Newton's order (joint_q, joint_qd, joint_f: arm, fingers, grasp) and MuJoCo's (qfrc_*: the grasp's
        # tilt dofs sit under the hand, before the fingers) agree on the arm only
        self._finger_slice = slice(7, 9)
        self._finger_bias_slice = finger_slice(mj_dof_indices(self._solver.mj_model, self.info.finger_joint_labels))
        dev, f32 = self.device, torch.float32
        ctl = self.cfg.controller
        self.kin = ArmKinematics(dev, f32)
        self._kin64 = ArmKinematics("cpu", torch.float64)  # the centred start configuration, once
        self.stiffness = torch.tensor(ctl.stiffness, dtype=f32, device=dev)
        self.damping = torch.tensor(ctl.damping, dtype=f32, device=dev)
        self.q_home = torch.tensor(self.cfg.robot.home_q, dtype=f32, device=dev)
        self.effort = torch.tensor(_EFFORT, dtype=f32, device=dev)
        self.filter = LowPassFilter(ctl.filter_cutoff, self.dt, (n, 6), dtype=f32, device=dev)
        self.hole_pos = torch.tensor(self.cfg.hole.position, dtype=torch.float64)
        self.tip_offset = tip_offset(self.spec, self.cfg)
        self.p_des = torch.zeros(n, 3, dtype=f32, device=dev)
        self.r_des = torch.eye(3, dtype=f32, device=dev).repeat(n, 1, 1)
        self._history = torch.zeros(ctl.history_steps + 1, n, 18, dtype=f32, device=dev)  # oldest first
        self.time = torch.zeros(n, dtype=f32, device=dev)
        self.blown_up = torch.zeros(n, dtype=torch.bool, device=dev)
        self.blowup_events = []
        self._start_q = torch.zeros(n, nq, dtype=f32, device=dev)
        self.signals: Signals | None = None
        self.f_ext_mean = torch.zeros(n, 6, dtype=f32, device=dev)
        self._q_start_guess = None
        self.graph_mode = graph if self.device.type == "cuda" else "off"
        self._f_hold = torch.zeros(n, 6, dtype=f32, device=dev)  # the tick's F_ff, read by the graphs
        self._ticks: dict[int, object] = {}  # decimation -> replay function (or None: eager)
        self._warm = False  # the first tick runs eagerly: every kernel gets loaded before a capture
        self._graph_refs: list[tuple] = []  # graphs, streams and their static tensors, kept alive
        self.graph_used = "off"  # which capture the ticks replay: "whole", "split" or "off" (eager)
        self.reset()

    def _patch_contacts_warp(self) -> None:
        """``ContactConfig`` on every colliding geom of every world of the MuJoCo Warp model."""
        c = self.cfg.contact
        m = self._solver.mjw_model
        wp = self._wp
        colliding = self._solver.mj_model.geom_contype != 0
        for name, value in (("geom_solref", (c.timeconst, c.dampratio)), ("geom_solimp", c.solimp),
                            ("geom_friction", (c.friction, c.torsional_friction, c.rolling_friction))):
            arr = getattr(m, name)
            host = arr.numpy()
            host[..., colliding, :] = value
            getattr(m, name).assign(wp.array(host, dtype=arr.dtype, device=arr.device))

    # -- placement --------------------------------------------------------------------------------
    def reset(self, offsets_xy: torch.Tensor | None = None, *, mask: torch.Tensor | None = None,
              lift: float = 1.0e-4) -> None:
        """As :meth:`PegInHoleSim.reset`, on the sim's device without a host sync: masked writes, and an
        IK of a fixed 12 damped least-squares steps in float32 from the centred start configuration
        (solved once, on the host, in float64). Offsets within 20 mm converge to well under 1 um."""
        n = self.num_envs
        dev, f32 = self.device, torch.float32
        if offsets_xy is None:
            offsets_xy = torch.zeros(n, 2, dtype=f32, device=dev)
        offsets_xy = torch.as_tensor(offsets_xy)
        host_bad = offsets_xy.device.type == "cpu" and not bool(torch.isfinite(offsets_xy).all())  # free on the host
        if tuple(offsets_xy.shape) != (n, 2) or host_bad:
            raise ValueError(f"offsets_xy must be a finite ({n}, 2) tensor [m], got shape {tuple(offsets_xy.shape)}")
        offsets_xy = offsets_xy.to(dev, f32)
        mask = (torch.ones(n, dtype=torch.bool, device=dev) if mask is None
                else torch.as_tensor(mask).to(dev, torch.bool).reshape(n))
        centre = self.start_pose(torch.zeros(1, 2, dtype=torch.float64), lift)  # host, a few flops
        if self._q_start_guess is None:  # once, at construction
            q_home = torch.tensor(self.cfg.robot.home_q, dtype=torch.float64)[None]
            q0 = self._kin64.inverse(centre, torch.eye(3, dtype=torch.float64)[None], q_home)[0]
            self._q_start_guess = q0.to(dev, f32)
        # non-finite device offsets would poison the IK: such worlds start centred and are flagged as blown up
        finite = torch.isfinite(offsets_xy).all(dim=1)
        offsets_xy = torch.where(finite[:, None], offsets_xy, 0.0)
        p = centre.to(dev, f32).expand(n, 3).clone()
        p[:, :2] += offsets_xy
        eye = torch.eye(3, dtype=f32, device=dev).expand(n, 3, 3)
        q = self.kin.inverse(p, eye, self._q_start_guess.expand(n, 7), iterations=12, check=False)
        full = torch.zeros(n, self._t_qpos.shape[1], dtype=f32, device=dev)  # the grasp's tilt starts at 0
        full[:, :7] = q
        full[:, self._finger_slice] = self.cfg.robot.finger_opening
        m1 = mask[:, None]
        self._start_q.copy_(torch.where(m1, full, self._start_q))
        self._t_qpos.copy_(torch.where(m1, full, self._t_qpos))
        for t in (self._t_qvel, self._t_bias, self._t_cons):
            t.masked_fill_(m1, 0.0)
        self.p_des.copy_(torch.where(m1, p, self.p_des))
        self.r_des.copy_(torch.where(mask[:, None, None], eye, self.r_des))
        self.filter.reset(mask=mask)
        self.time.masked_fill_(mask, 0.0)
        self.blown_up.copy_(torch.where(mask, ~finite, self.blown_up))
        # the first control step after a reset uses gravity-only bias from a zero-torque probe step
        _, _, _, _, jac_e, twist, f_in = self._control(torch.zeros(n, 6, dtype=f32, device=dev))
        frame = self._frame(jac_e, f_in, twist)[1]
        self._history.copy_(torch.where(m1[None], frame[None], self._history))

    # -- stepping ---------------------------------------------------------------------------------
    def _physics_begin(self) -> None:
        q, qd = self._t_qpos, self._t_qvel
        vmax = self.cfg.safety.max_joint_velocity
        bad = ~(torch.isfinite(q).all(dim=1) & torch.isfinite(qd).all(dim=1)) | (qd.abs().amax(dim=1) > vmax)
        # restore blown-up worlds to their start state, on the device, without a host sync
        q.copy_(torch.where(bad[:, None], self._start_q, q))
        qd.copy_(torch.where(bad[:, None], torch.zeros_like(qd), qd))
        self._t_bias.copy_(torch.nan_to_num(self._t_bias, nan=0.0, posinf=0.0, neginf=0.0))
        self.blown_up |= bad

    def _physics_end(self) -> None:
        self._solver_step()
        self._contact_rows()

    def _solver_step(self) -> None:
        """One MuJoCo Warp step of every world (Warp work only: what a Warp graph can hold)."""
        self._solver.step(self._state, self._state_next, self._ctrl, None, self.dt)
        self._wp.copy(self._state.joint_q, self._state_next.joint_q)
        self._wp.copy(self._state.joint_qd, self._state_next.joint_qd)

    def _contact_rows(self) -> None:
        """Contact torques into ``_t_cons``: ``qfrc_constraint`` less the friction-loss rows, so the wrist
        sensor sees contacts only (as PegInHoleSim)."""
        if self._has_joint_friction:
            self._t_cons.copy_(self._t_cons_all)
            rows = (self._efc_type == self._friction_row) & (self._efc_row < self._nefc)
            ids = torch.where(rows, self._efc_id, 0).long()
            self._t_cons.scatter_add_(1, ids, -torch.where(rows, self._efc_force, 0.0))

    # -- CUDA graphs --------------------------------------------------------------------------------
    def policy_step(self, f_ff: torch.Tensor, decimation: int | None = None) -> Signals:
        """As :meth:`PegInHoleSim.policy_step`; on CUDA the tick is a CUDA-graph replay (module docstring)."""
        f_ff = check_wrench(f_ff, self.num_envs).to(self.p_des)
        steps = decimation or self.cfg.controller.decimation
        if self.graph_mode == "off":
            return self._tick(f_ff, steps)
        if steps not in self._ticks:
            if not self._warm:
                self._warm = True
                return self._tick(f_ff, steps)
            self._ticks[steps] = self._capture(steps)
        replay = self._ticks[steps]
        if replay is None:
            return self._tick(f_ff, steps)
        self._f_hold.copy_(f_ff)
        replay()
        return self.signals

    def _capture(self, steps: int):
        """A replay function for a tick of ``steps`` steps, or ``None`` (eager) when no capture works."""
        modes = ("whole", "split") if self.graph_mode == "auto" else (self.graph_mode,)
        errors = []
        for mode in modes:
            try:
                replay = self._capture_whole(steps) if mode == "whole" else self._capture_split(steps)
                self.graph_used = mode
                return replay
            except Exception as exc:  # noqa: BLE001 - reported below, the sim falls back to eager steps
                if os.environ.get("SIDIFF_DEBUG_GRAPH"):
                    traceback.print_exc()
                errors.append(f"{mode}: {type(exc).__name__}: {exc}")
                torch.cuda.synchronize(self.device)
        self.graph_used = "off"
        warnings.warn("CUDA-graph capture failed, stepping eagerly (" + "; ".join(errors) + ")", stacklevel=3)
        return None

    def _capture_stream(self):
        """A side stream for capturing, ordered after the current one, as a torch and a Warp stream."""
        stream = torch.cuda.Stream(self.device)
        stream.wait_stream(torch.cuda.current_stream(self.device))
        return stream, self._wp.stream_from_torch(stream)

    def _capture_whole(self, steps: int):
        """One torch graph holding the whole tick; Warp's launches join torch's capture."""
        wp = self._wp
        stream, wstream = self._capture_stream()
        graph = torch.cuda.CUDAGraph()
        with wp.ScopedStream(wstream), torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local"):
            wp.capture_begin(stream=wstream, external=True)
            try:
                self._tick(self._f_hold, steps)
            finally:
                wgraph = wp.capture_end(stream=wstream)  # kept: Warp frees its capture's memory with it
        torch.cuda.current_stream(self.device).wait_stream(stream)
        self._graph_refs.append((graph, wgraph, stream))
        return graph.replay

    def _capture_split(self, steps: int):
        """Per 1 ms step: a torch graph of filter + controller, a Warp graph of the physics, a torch
        graph of the sensing; replayed ``steps`` times on the current stream."""
        wp = self._wp
        stream, wstream = self._capture_stream()
        pre, post = torch.cuda.CUDAGraph(), torch.cuda.CUDAGraph()
        with torch.cuda.graph(pre, stream=stream, capture_error_mode="thread_local"):
            u = self.filter(self._f_hold)
            self._physics_begin()
            ctl = self._control(u)
        with wp.ScopedStream(wstream), wp.ScopedCapture(stream=wstream) as cap:
            self._solver_step()
        with torch.cuda.graph(post, stream=stream, capture_error_mode="thread_local"):
            self._contact_rows()
            self._finish_step(u, *ctl)
            self.f_ext_mean += self.signals.f_ext
        torch.cuda.current_stream(self.device).wait_stream(stream)
        physics = cap.graph
        self._graph_refs.append((pre, post, physics, stream, u, ctl))

        def replay() -> None:
            cur = wp.stream_from_torch(torch.cuda.current_stream(self.device))
            self.f_ext_mean.zero_()
            for _ in range(steps):
                pre.replay()
                wp.capture_launch(physics, stream=cur)
                post.replay()
            self.f_ext_mean /= steps

        return replay

    def tcp_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        p, r, _ = self.kin.forward(self._t_qpos[:, :7])
        return p, r

    def depth(self) -> torch.Tensor:
        p, _ = self.tcp_pose()
        return float(self.hole_pos[2]) + self.tip_offset - p[:, 2]

    def qpos(self):
        return self._t_qpos.detach().cpu().numpy().copy()

    @property
    def datas(self):  # pragma: no cover - the MuJoCo C structures do not exist here
        raise AttributeError("PegInHoleSimWarp has no per-world MjData; use qpos() and the signals")
