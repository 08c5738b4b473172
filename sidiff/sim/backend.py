"""The physics-backend protocol: what the simulator core (:mod:`sidiff.sim.core`) asks of a physics engine,
and nothing more. Two backends implement it: MuJoCo C (:mod:`sidiff.sim.mujoco_c`, CPU, float64, one
``MjData`` per world) and MuJoCo Warp (:mod:`sidiff.sim.mujoco_warp`, CUDA or Warp's CPU device, float32,
every world in one batched model). Both compile the same Newton model (:func:`sidiff.scene.build_model`).

One 1 kHz step, as the core drives it::

    backend.begin_step()          # state at the step's start -> the views below
    ... core checks for blow-ups, backend.restore(bad) ...
    ... core computes Eq. 2 from the views, writes tau_arm and tau_fingers ...
    backend.end_step()            # apply the torques, advance dt, contact torques -> contact_arm

Views: torch tensors of shape ``(num_envs, k)`` on :attr:`device` with :attr:`dtype`, updated in place
(a captured CUDA graph replays into them; never rebind them):

| view | k | meaning |
|---|---|---|
| ``q_arm``, ``qd_arm`` | 7 | arm joint positions [rad] and velocities [rad/s] |
| ``bias_arm`` | 7 | C(q, qd) qd + g(q) [N m] (MuJoCo's ``qfrc_bias``) |
| ``contact_arm`` | 7 | joint torques of the contacts alone [N m] (``qfrc_constraint`` less the joints' friction) |
| ``q_fingers``, ``qd_fingers``, ``bias_fingers`` | 2 | the two finger slides [m, m/s, N] |
| ``tau_arm``, ``tau_fingers`` | 7, 2 | the core's joint torques for the step [N m, N] |
| ``tau_grasp`` | 2 or 0 | torques on the grasp's tilt hinges [N m] (the preload of a grasp tilt; not the slide) |
| ``q_raw``, ``qd_raw`` | nq | every coordinate in the backend's own order: for order-free checks only |

The one documented coordinate layout of :meth:`qpos` (both backends): columns 0-6 the arm joints 1-7,
7-8 the fingers, and with a compliant grasp (``robot.grasp_stiffness > 0``) 9-10 the peg's tilt about the
TCP's x and y axes [rad]; with a grasp slide too (``robot.grasp_slide_stiffness > 0``) 9 is the peg's slide
along z_TCP [m] and 10-11 the tilt. ``nq`` is 9, 11 or 12.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable
from contextlib import AbstractContextManager

import numpy as np
import torch

__all__ = ["PhysicsBackend", "BACKENDS", "make_mujoco_solver", "skip_newton_fk", "mj_dof_indices", "finger_slice",
           "canonical_dof_order", "quat_multiply", "quat_rotate", "quat_to_matrix", "hole_geom_poses", "hole_geom_ids",
           "warp_capacities"]

#: Names of the implemented backends.
BACKENDS = ("mujoco", "warp")


class PhysicsBackend(ABC):
    """N worlds of the peg-in-hole scene behind the step protocol of the module docstring.

    Attributes (set by every implementation): ``name`` (one of :data:`BACKENDS`), ``num_envs``, ``dt`` [s],
    ``device`` (torch device of the views), ``dtype`` (float64 on MuJoCo C, float32 on MuJoCo Warp),
    ``nq`` (coordinates per world, 9, 11 or 12), ``mj_model`` (the compiled host ``MjModel``, for inspection),
    the views of the module docstring, and ``graph_capable`` (True where :meth:`joined_capture` and
    :meth:`capture_physics` work: MuJoCo Warp on CUDA).
    """

    name: str
    num_envs: int
    dt: float
    device: torch.device
    dtype: torch.dtype
    nq: int
    graph_capable: bool = False
    q_arm: torch.Tensor
    qd_arm: torch.Tensor
    bias_arm: torch.Tensor
    contact_arm: torch.Tensor
    q_fingers: torch.Tensor
    qd_fingers: torch.Tensor
    bias_fingers: torch.Tensor
    tau_arm: torch.Tensor
    tau_fingers: torch.Tensor
    tau_grasp: torch.Tensor
    q_raw: torch.Tensor
    qd_raw: torch.Tensor

    @abstractmethod
    def begin_step(self) -> None:
        """Read the state at the start of a step into the views (positions, velocities, bias torques)."""

    def end_step(self) -> None:
        """Apply ``tau_arm``/``tau_fingers``, advance every world by ``dt`` and read the contact torques
        into ``contact_arm``: :meth:`physics` then :meth:`sense`."""
        self.physics()
        self.sense()

    @abstractmethod
    def physics(self) -> None:
        """Advance every world by ``dt`` with the written torques (engine work only)."""

    @abstractmethod
    def sense(self) -> None:
        """Contact torques of the step just taken into ``contact_arm``."""

    @abstractmethod
    def reset(self, q_arm: torch.Tensor, mask: torch.Tensor, grasp_tilt: torch.Tensor | None = None) -> None:
        """Put the worlds in ``mask`` (num_envs,) bool at rest at arm configuration ``q_arm`` (num_envs, 7)
        [rad] (rows outside ``mask`` are ignored), fingers at the holding opening, grasp tilt ``grasp_tilt``
        (num_envs, 2) [rad] about x_TCP, y_TCP (default 0; ignored without a compliant grasp); this becomes
        their start state for :meth:`restore`. Afterwards the views show the new state."""

    @abstractmethod
    def set_hole_pose(self, quat: torch.Tensor, mask: torch.Tensor) -> None:
        """Turn the hole of the worlds in ``mask`` (num_envs,) bool by the unit quaternions ``quat``
        (num_envs, 4) (w, x, y, z), in B, about the centre of its top surface (the nominal pose is the
        identity). Takes effect from the next step's collision detection."""

    @abstractmethod
    def restore(self, mask: torch.Tensor) -> None:
        """Put the worlds in ``mask`` (num_envs,) bool back to their start state at rest (after a blow-up) and
        refresh their views. Masked work only on a graph-capable backend (no host sync)."""

    @abstractmethod
    def qpos(self) -> np.ndarray:
        """Coordinates of all worlds (num_envs, nq) in the layout of the module docstring; a float64 host copy."""

    @abstractmethod
    def body_names(self) -> list[str]:
        """Names of the bodies of :meth:`body_poses`, in order (MuJoCo body names, world body excluded)."""

    @abstractmethod
    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World poses of the bodies of :meth:`body_names`: positions (num_envs, nb, 3) [m] and quaternions
        (num_envs, nb, 4) (w, x, y, z), in B; host copies (for recording)."""

    def overflow(self) -> torch.Tensor:
        """Per-world capacity overflows since each world's last :meth:`reset`: (num_envs,) int32 on the CPU,
        a bitmask of :data:`OVERFLOW_CONTACTS` (contacts dropped: the engine's contact buffer was full),
        :data:`OVERFLOW_ROWS` (constraint rows dropped) and :data:`OVERFLOW_OTHER` (another of the engine's
        fixed buffers); 0 where none. A world with a bit set ran on incomplete contacts: its trial does not
        measure the task (raise ``[contact] nconmax`` / ``njmax``, docs/physics.md). Solver iteration limits
        are not overflows. One host copy per call."""
        return torch.zeros(self.num_envs, dtype=torch.int32)

    def overflowed_episodes(self) -> int:
        """The number of world resets whose world had an :meth:`overflow` bit set, since the backend was built:
        the episodes that ended having run on dropped contacts or rows, a count that auto-resets (a collector's)
        do not clear. One host read per call."""
        return 0

    def engine_overflow(self) -> torch.Tensor:
        """The engine's own flags behind :meth:`overflow`, per world since its last :meth:`reset`: (num_envs,)
        int32 on the CPU, bits of the engine's flag set (MuJoCo Warp: ``mujoco_warp.OverflowType``, its
        solver and line-search iteration limits included; MuJoCo C: ``1 << mjtWarning``), spelled by
        :meth:`engine_overflow_names`. It tells which of the engine's buffers or limits a trial hit."""
        return self.overflow()

    def engine_overflow_names(self, bits: int) -> list[str]:
        """The names of the :meth:`engine_overflow` flags set in ``bits``."""
        return overflow_names(bits)

    def joined_capture(self, stream, torch_capture: AbstractContextManager) -> AbstractContextManager:
        """A context that enters ``torch_capture`` (a ``torch.cuda.graph`` capturing on ``stream``) inside the
        backend's own stream scope, so that the backend's launches join that capture."""
        raise NotImplementedError(f"the {self.name} backend cannot join a CUDA-graph capture")

    def capture_physics(self, stream) -> Callable[[], None]:
        """A replay function of :meth:`physics` alone, captured on ``stream`` as the engine's own graph."""
        raise NotImplementedError(f"the {self.name} backend cannot capture its physics")


#: :meth:`PhysicsBackend.overflow` bits: contacts dropped, constraint rows dropped, another fixed buffer full
OVERFLOW_CONTACTS, OVERFLOW_ROWS, OVERFLOW_OTHER = 1, 2, 4


def overflow_names(bits: int) -> list[str]:
    """The names of the :meth:`PhysicsBackend.overflow` bits set in ``bits``."""
    return [name for bit, name in ((OVERFLOW_CONTACTS, "contacts"), (OVERFLOW_ROWS, "constraint rows"),
                                   (OVERFLOW_OTHER, "other buffers")) if int(bits) & bit]


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions (..., 4) (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4) (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions ``q`` (..., 4) (w, x, y, z)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
                       dim=-1).reshape(*q.shape[:-1], 3, 3)


def hole_geom_poses(pos0: torch.Tensor, quat0: torch.Tensor, quat: torch.Tensor,
                    pivot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of the hole's geoms turned by ``quat`` (n, 4) about ``pivot`` (3,): nominal geom positions
    ``pos0`` (k, 3) and quaternions ``quat0`` (k, 4) in B -> positions (n, k, 3), quaternions (n, k, 4)."""
    q = quat[:, None, :].expand(-1, pos0.shape[0], 4)
    pos = pivot + quat_rotate(q, (pos0 - pivot)[None].expand(quat.shape[0], -1, 3))
    return pos, quat_multiply(q, quat0[None].expand_as(q))


def hole_geom_ids(mj_model) -> list[int]:
    """The colliding geoms of the world body (the hole's walls and floor) in a compiled ``MjModel``."""
    return [g for g in range(mj_model.ngeom) if mj_model.geom_bodyid[g] == 0
            and (mj_model.geom_contype[g] or mj_model.geom_conaffinity[g])]


#: MuJoCo Warp's default contact points per world for this scene, which it keeps fixed: contacts beyond
#: it are dropped, not grown as MuJoCo C grows its buffers (its default constraint rows here: 64).
WARP_DEFAULT_NCONMAX = 48


def warp_capacities(hole_geoms: int, nconmax: int = 0, njmax: int = 0) -> tuple[int | None, int | None]:
    """MuJoCo Warp's ``(nconmax, njmax)`` per world for a hole of ``hole_geoms`` colliding geoms; ``None``
    keeps MuJoCo Warp's default. Non-zero ``nconmax``/``njmax`` (``[contact]``) are taken as given; 0 sizes
    them: 4 contact points per hole geom + 16 (the peg's face on every wall segment's rim, 4 points each
    under multi-CCD) and 3 rows per contact (the elliptic cone's condim 3) + 64, where the contacts exceed
    the default. The cuboid's 5 hole geoms keep the defaults; the cylinder's 129 get 532 and 1,660."""
    con = nconmax or 4 * hole_geoms + 16
    if not nconmax and con <= WARP_DEFAULT_NCONMAX:
        con = None
    rows = njmax or (None if con is None else 3 * con + 64)
    return con, rows


#: the EPA horizon a hole beyond MuJoCo Warp's default capacities gets (the cylinder: 0 of 96 overflowed at 64)
WARP_SIZED_EPA_HORIZON = 64


def warp_epa_horizon(hole_geoms: int, epa_horizon: int = 0) -> int:
    """The EPA horizon to raise MuJoCo Warp's to (:func:`raise_epa_horizon`; 0 keeps its 24) for a hole of
    ``hole_geoms`` colliding geoms: a non-zero ``[contact] epa_horizon`` as given, else
    :data:`WARP_SIZED_EPA_HORIZON` for a hole that :func:`warp_capacities` sizes beyond the defaults (the
    cylinder's 129 wall segments, which overflowed 24 in 5 of 96 Teacher-R trials) and 0 for the others (the
    cuboid, prisms and USB-A never overflowed it; the buffer is ``4 x nconmax x worlds`` bytes per edge)."""
    if epa_horizon:
        return int(epa_horizon)
    return WARP_SIZED_EPA_HORIZON if warp_capacities(hole_geoms)[0] is not None else 0


def raise_epa_horizon(size: int) -> int:
    """Raise MuJoCo Warp's EPA horizon buffer (edges per convex pair; 24 in mujoco-warp 3.17) to ``size``, for
    the whole process; ``0`` or a smaller size keeps it. Returns the size in force. The buffer is allocated by
    MuJoCo Warp's convex collision at each call (on CUDA once, in the graph capture), from the module constant
    this sets, so it takes effect for any step run after it. At 24, the cylinder's peg on its 129-segment
    hole overflowed it in about 5-7 % of the trials (``EPA_HORIZON``): EPA gave up on that pair, its contact
    was dropped for the step (docs/physics.md)."""
    from mujoco_warp._src import collision_convex  # noqa: PLC0415

    if not hasattr(collision_convex, "MJ_MAX_EPAHORIZON"):
        raise RuntimeError("contact.epa_horizon: this mujoco-warp has no MJ_MAX_EPAHORIZON to raise (the project "
                           "pins mujoco-warp 3.17); set [contact] epa_horizon = 0")
    if size > collision_convex.MJ_MAX_EPAHORIZON:
        collision_convex.MJ_MAX_EPAHORIZON = int(size)
    return int(collision_convex.MJ_MAX_EPAHORIZON)


def make_mujoco_solver(model, *, newton_fk: bool = True, **kwargs):
    """``newton.solvers.SolverMuJoCo(model, **kwargs)``, silencing Newton's warning that the joint order is
    not depth-first: with a compliant grasp the peg's tilt joint comes after the fingers, and the backends
    read MuJoCo's own state only (neither Newton's FK nor its body poses), so the order cannot diverge them.
    ``newton_fk=False``: the solver's ``step`` leaves Newton's body poses alone (:func:`skip_newton_fk`)."""
    import newton  # noqa: PLC0415

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Joint order is not in depth-first")
        solver = newton.solvers.SolverMuJoCo(model, **kwargs)
    if not newton_fk:
        skip_newton_fk(solver)
    return solver


def _no_fk(*args, **kwargs) -> None:
    """Stands in for Newton's ``eval_fk`` inside :func:`skip_newton_fk`'s scope: no launch."""


def skip_newton_fk(solver) -> bool:
    """Make ``solver.step`` (a Newton ``SolverMuJoCo``) skip Newton's forward kinematics, which it runs after
    every MuJoCo Warp step to fill ``State.body_q`` and ``body_qd`` from the new joint coordinates (one
    ``eval_articulation_fk`` launch a step: 14 % of the device time of a zero-action tick at 16,384 worlds on an
    H200, docs/benchmarks.md). The joint coordinates, velocities and every MuJoCo Warp array are unchanged;
    Newton's body poses keep the values they had (the backends read MuJoCo's kinematics, never these).

    Newton 1.8 has no switch for it: the solver's state pull (its private ``_update_newton_state``) calls the
    module's ``eval_fk``, which this swaps for a no-op for the length of that call on this solver only. A
    Newton without that method or that name keeps its FK, with a warning; the return value says whether the
    FK is skipped."""
    import sys  # noqa: PLC0415

    module = sys.modules.get(type(solver).__module__)
    pull = getattr(solver, "_update_newton_state", None)
    if module is None or pull is None or not callable(getattr(module, "eval_fk", None)):
        warnings.warn("this Newton's SolverMuJoCo has no _update_newton_state calling eval_fk: its forward "
                      "kinematics stays on (newton_fk=False has no effect)", RuntimeWarning, stacklevel=2)
        return False

    def pull_without_fk(*args, **kwargs):
        fk = module.eval_fk
        module.eval_fk = _no_fk
        try:
            return pull(*args, **kwargs)
        finally:
            module.eval_fk = fk

    solver._update_newton_state = pull_without_fk
    return True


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


def canonical_dof_order(mj_model, arm_labels: tuple[str, ...], finger_labels: tuple[str, ...]) -> list[int]:
    """MuJoCo dof addresses in the layout of :meth:`PhysicsBackend.qpos`: arm, fingers, then the rest (the
    grasp's tilt) in MuJoCo's order."""
    arm = mj_dof_indices(mj_model, arm_labels)
    fingers = mj_dof_indices(mj_model, finger_labels)
    rest = [i for i in range(mj_model.nv) if i not in arm and i not in fingers]
    return arm + fingers + rest


def patch_contacts_host(mj_model, contact) -> None:
    """``ContactConfig`` values (solref, solimp, friction) on every colliding geom of a host ``MjModel``
    (Newton's default solref of 0.02 s is far too soft for a 0.1 mm clearance at 1 ms steps)."""
    for g in range(mj_model.ngeom):
        if mj_model.geom_contype[g] or mj_model.geom_conaffinity[g]:
            mj_model.geom_solref[g] = (contact.timeconst, contact.dampratio)
            mj_model.geom_solimp[g] = contact.solimp
            mj_model.geom_friction[g] = (contact.friction, contact.torsional_friction, contact.rolling_friction)
