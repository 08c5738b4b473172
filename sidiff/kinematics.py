"""Batched Franka kinematics from pytorch-kinematics' parse of the URDF.

pytorch-kinematics parses ``panda.urdf`` into a serial chain (base ``panda_link0`` to
``panda_hand_tcp``); this module keeps that chain's static offsets and joint axes and evaluates
forward kinematics and the geometric Jacobian in one fused pass per call, batched over worlds.
``Chain.jacobian`` + ``Chain.forward_kinematics`` cost ~0.8 ms per call at batch 1 on the
2-core CPU, more than a whole 1 kHz control period; the fused pass gives the same numbers
(tests/test_kinematics.py checks them against pytorch-kinematics to 1e-9) in a fraction of it.

Frames: B = robot base (``panda_link0``), T = ``panda_hand_tcp`` (z along the approach direction),
E = the task/EE frame used everywhere else in sidiff: E = T rotated by pi about its x axis, so
z_E points *out of* the hole when the peg points down (docs/frames.md).
"""

from __future__ import annotations

import glob
import logging
import site
import sys
from functools import cache
from pathlib import Path

import torch

__all__ = ["panda_urdf_path", "ArmKinematics", "R_TCP_TO_EE"]

_log = logging.getLogger(__name__)

#: Rotation from the EE frame E to the TCP frame T (pi about x): v_T = R_TCP_TO_EE @ v_E.
R_TCP_TO_EE = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))


@cache
def panda_urdf_path() -> Path:
    """Path of the Franka Panda URDF shipped by the ``example-robot-data`` wheel."""
    rel = "cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf"
    roots = [*site.getsitepackages(), site.getusersitepackages(), *(p for p in sys.path if p)]
    for root in roots:
        hits = glob.glob(f"{root}/{rel}")
        if hits:
            return Path(hits[0])
    raise FileNotFoundError(f"panda.urdf not found under {roots}: is example-robot-data installed?")


def _quiet_parse(pk, urdf: bytes):
    """The serial chain to ``panda_hand_tcp``. The example-robot-data URDF carries the Franka's friction
    and gain parameters as extra attributes of ``<dynamics>`` (K, D, mu_coulomb, mu_viscous) that the URDF
    parser does not know: it would print one line per attribute and joint (28) on every build. Those go
    to this module's logger at DEBUG; any other parser message still goes to stderr."""
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core  # noqa: PLC0415

    def on_error(message: str) -> None:
        if message.startswith("Unknown attribute") and message.endswith("/dynamics"):
            _log.debug(message)
        else:
            sys.stderr.write(message + "\n")

    previous, core.on_error = core.on_error, on_error
    try:
        return pk.build_serial_chain_from_urdf(urdf, "panda_hand_tcp")
    finally:
        core.on_error = previous


@cache
def _chain_data(dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    import pytorch_kinematics as pk  # noqa: PLC0415 - heavy, imported on first use

    chain = _quiet_parse(pk, panda_urdf_path().read_bytes())
    chain = chain.to(dtype=dtype)
    eye = torch.eye(4, dtype=dtype)
    local = []
    for lo, jo in zip(chain.link_offsets, chain.joint_offsets, strict=True):
        lo = eye if lo is None else lo.reshape(4, 4)
        jo = eye if jo is None else jo.reshape(4, 4)
        local.append(lo @ jo)
    types = chain.joint_type_indices.tolist()
    moving = [i for i, t in enumerate(types) if t != 0]
    if len(moving) != 7 or any(types[i] != 1 for i in moving):
        raise RuntimeError(f"expected 7 revolute joints in the Panda chain, got types {types}")
    if moving != list(range(moving[0], moving[0] + 7)):
        raise RuntimeError("expected the 7 revolute joints to be consecutive in the chain")
    head = eye.clone()
    for i in range(moving[0]):
        head = head @ local[i]
    tail = eye.clone()
    for i in range(moving[-1] + 1, len(local)):
        tail = tail @ local[i]
    offsets = torch.stack([local[i] for i in moving])  # (7, 4, 4)
    offsets[0] = head @ offsets[0]
    axes = chain.axes.to(dtype).reshape(7, 3)
    return offsets, axes, tail, torch.tensor(R_TCP_TO_EE, dtype=dtype)


class ArmKinematics:
    """FK and Jacobians of the 7 arm joints, batched.

    Args:
        device: torch device of all outputs.
        dtype: float64 by default: 0.1 mm clearances leave no room for float32 round-off on the CPU.
    """

    def __init__(self, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float64) -> None:
        offsets, axes, tail, r_te = _chain_data(dtype)
        self.device = torch.device(device)
        self.dtype = dtype
        self._offsets = offsets.to(self.device)
        self._axes = axes.to(self.device)
        self._tail = tail.to(self.device)
        self._r_te = r_te.to(self.device)
        self._skew = torch.zeros(7, 3, 3, dtype=dtype, device=self.device)
        a = self._axes
        self._skew[:, 0, 1], self._skew[:, 0, 2] = -a[:, 2], a[:, 1]
        self._skew[:, 1, 0], self._skew[:, 1, 2] = a[:, 2], -a[:, 0]
        self._skew[:, 2, 0], self._skew[:, 2, 1] = -a[:, 1], a[:, 0]
        self._outer = a[:, :, None] * a[:, None, :]
        self._eye3 = torch.eye(3, dtype=dtype, device=self.device)

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pose of E and the geometric Jacobian.

        Args:
            q: joint angles (num_envs, 7) [rad].

        Returns:
            p: TCP position in B (num_envs, 3) [m];
            R: orientation of E in B (num_envs, 3, 3) (columns are E's axes);
            J: geometric Jacobian in B about the TCP (num_envs, 6, 7), rows [v; w].
        """
        n = q.shape[0]
        c, s = torch.cos(q), torch.sin(q)
        # Rodrigues, all joints at once: R = c I + s [a]x + (1 - c) a a^T, shape (n, 7, 3, 3).
        rot = (c[..., None, None] * self._eye3 + s[..., None, None] * self._skew
               + (1.0 - c)[..., None, None] * self._outer)
        joint = torch.zeros(n, 7, 4, 4, dtype=q.dtype, device=q.device)
        joint[..., :3, :3] = rot
        joint[..., 3, 3] = 1.0
        local = self._offsets @ joint  # (n, 7, 4, 4)
        frames = []
        t = local[:, 0]
        frames.append(t)
        for i in range(1, 7):
            t = t @ local[:, i]
            frames.append(t)
        tcp = t @ self._tail
        f = torch.stack(frames, dim=1)  # (n, 7, 4, 4): frame of joint i after its rotation
        z = f[..., :3, :3] @ self._axes[:, :, None]  # (n, 7, 3, 1) joint axes in B
        z = z[..., 0]
        p_tcp = tcp[:, :3, 3]
        jv = torch.linalg.cross(z, p_tcp[:, None, :] - f[..., :3, 3], dim=-1)
        jac = torch.cat([jv, z], dim=-1).transpose(1, 2)  # (n, 6, 7)
        r_e = tcp[:, :3, :3] @ self._r_te
        return p_tcp, r_e, jac

    @staticmethod
    def to_ee(jac: torch.Tensor, r_e: torch.Tensor) -> torch.Tensor:
        """Express a base-frame Jacobian (n, 6, 7) in E: rows [R^T J_v; R^T J_w]."""
        rt = r_e.transpose(1, 2)
        return torch.cat([rt @ jac[:, :3], rt @ jac[:, 3:]], dim=1)

    def inverse(self, p_target: torch.Tensor, r_target: torch.Tensor, q0: torch.Tensor, *,
                iterations: int = 100, damping: float = 1e-4, tol: float = 1e-10, check: bool = True) -> torch.Tensor:
        """Damped least-squares IK for the pose of E.

        Args:
            p_target: TCP position in B (n, 3) [m]. r_target: orientation of E in B (n, 3, 3).
            q0: start configuration (n, 7) [rad].
            check: stop early at ``tol`` and verify the result (host syncs). ``False`` runs exactly
                ``iterations`` steps on the device and returns without looking (for GPU resets).

        Returns: joint angles (n, 7) [rad]. Raises ``ValueError`` if ``check`` and a target is not
        reached to 1 um.
        """
        q = q0.clone()
        eye6 = torch.eye(6, dtype=q.dtype, device=q.device)
        active = torch.ones(q.shape[0], dtype=torch.bool, device=q.device)
        for _ in range(iterations):
            p, r, jac = self.forward(q)
            err = torch.cat([p_target - p, orientation_error(r_target, r)], dim=1)
            if check:  # each row stops at its own convergence: a row's result does not depend on the others
                active = active & (err.abs().amax(dim=1) >= tol)
                if not bool(active.any()):
                    break
            jjt = jac @ jac.transpose(1, 2) + damping * eye6
            step = (jac.transpose(1, 2) @ torch.linalg.solve_ex(jjt, err[:, :, None])[0])[..., 0]
            q = torch.where(active[:, None], q + step, q) if check else q + step
        if not check:
            return q
        p, r, _ = self.forward(q)
        resid = torch.cat([p_target - p, orientation_error(r_target, r)], dim=1).abs().amax(dim=1)
        bad = torch.nonzero(resid > 1e-6).flatten().tolist()
        if bad:
            raise ValueError(f"IK did not reach the start pose of worlds {bad} (residual {resid[bad].tolist()})")
        return q


def orientation_error(r_d: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Orientation error of ``r`` towards ``r_d`` in B, 0.5 sum_i r_i x r_d,i (n, 3) [rad]
    (Siciliano et al., Robotics, Eq. 3.85; exact axis*sin(angle) for one rotation)."""
    return 0.5 * torch.linalg.cross(r.transpose(1, 2), r_d.transpose(1, 2), dim=-1).sum(dim=1)
