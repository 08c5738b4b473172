"""Impedance control with feed-forward wrench (paper Eq. 2), the wrench estimates of Eq. 3-4 and
the second-order low-pass filter from policy rate to 1 kHz. Pure tensor functions, batched over
worlds; every wrench and twist is expressed in the EE frame E (docs/frames.md) about the TCP.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from sidiff.kinematics import orientation_error

__all__ = [
    "pose_error",
    "impedance_wrench",
    "impedance_torques",
    "jjt_factor",
    "wrench_from_joint_torques",
    "ee_twist",
    "check_wrench",
    "LowPassFilter",
]


def pose_error(p_d: torch.Tensor, r_d: torch.Tensor, p: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Error e of Eq. 2 between the desired and current pose, in E (n, 6) [m, rad].

    Args: p_d, p: TCP positions in B (n, 3) [m]; r_d, r: orientations of E in B (n, 3, 3).
    """
    rt = r.transpose(1, 2)
    e_p = (rt @ (p_d - p)[:, :, None])[..., 0]
    e_o = (rt @ orientation_error(r_d, r)[:, :, None])[..., 0]
    return torch.cat([e_p, e_o], dim=1)


def impedance_wrench(f_ff: torch.Tensor, e: torch.Tensor, twist: torch.Tensor, stiffness: torch.Tensor,
                     damping: torch.Tensor) -> torch.Tensor:
    """F = F_ff + K e + D e_dot with a fixed desired pose (e_dot = -v), all in E (n, 6).

    Args: f_ff (n, 6) [N, N m]; e (n, 6) [m, rad]; twist v (n, 6) [m/s, rad/s];
    stiffness K, damping D: diagonals (6,).
    """
    return f_ff + stiffness * e - damping * twist


def jjt_factor(jac_e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """LU factors ``(LU, pivots)`` of J J^T (n, 6, 6) for J in E (n, 6, 7): one factorisation that
    :func:`impedance_torques` and :func:`wrench_from_joint_torques` can share within a step (the same bits
    as each solving on its own)."""
    lu, piv, _ = torch.linalg.lu_factor_ex(jac_e @ jac_e.transpose(1, 2))
    return lu, piv


def _solve_jjt(jac_e: torch.Tensor, rhs: torch.Tensor,
               lu: tuple[torch.Tensor, torch.Tensor] | None) -> torch.Tensor:
    """(J J^T)^-1 rhs for rhs (n, 6, 1), with the factors of :func:`jjt_factor` when given."""
    if lu is None:
        return torch.linalg.solve_ex(jac_e @ jac_e.transpose(1, 2), rhs)[0]
    return torch.linalg.lu_solve(lu[0], lu[1], rhs)


def impedance_torques(wrench: torch.Tensor, jac_e: torch.Tensor, bias: torch.Tensor, *, qd: torch.Tensor,
                      q: torch.Tensor, q_home: torch.Tensor, ns_stiffness: float, ns_damping: float,
                      effort_limit: torch.Tensor,
                      lu: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Joint torques tau_m = J^T F + C q_dot + g (Eq. 2), plus a posture spring projected into the
    null space of J^T so that it adds no wrench at the EE, clipped to the joint effort limits.

    Args: wrench F (n, 6) in E; jac_e J in E (n, 6, 7); bias C q_dot + g (n, 7) [N m];
    qd, q, q_home (n, 7)/(7,); effort_limit (7,) [N m]; lu: :func:`jjt_factor` of ``jac_e``, if at hand.
    Returns tau_m (n, 7) [N m].
    """
    jt = jac_e.transpose(1, 2)
    tau_task = (jt @ wrench[:, :, None])[..., 0]
    posture = ns_stiffness * (q_home - q) - ns_damping * qd
    # Dynamically inconsistent projector I - J^T J^T+ (J^T+ = (J J^T)^-1 J): exact zero EE wrench.
    proj = posture - (jt @ _solve_jjt(jac_e, jac_e @ posture[:, :, None], lu))[..., 0]
    tau = tau_task + proj + bias
    return torch.clamp(tau, -effort_limit, effort_limit)


def wrench_from_joint_torques(tau: torch.Tensor, jac_e: torch.Tensor,
                              lu: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """The EE wrench that joint torques ``tau`` (n, 7) balance: (J^T)^+ tau = (J J^T)^-1 J tau,
    in E (n, 6) [N, N m]. With tau = tau_m - C q_dot - g this is tau_in of Eq. 4; with the
    constraint (contact) torques it is tau_ext, the wrench a Franka estimates from its joint
    torque sensors. ``lu``: :func:`jjt_factor` of ``jac_e``, if at hand."""
    return _solve_jjt(jac_e, jac_e @ tau[:, :, None], lu)[..., 0]


def ee_twist(jac_e: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """EE twist v = J qd in E (n, 6) [m/s, rad/s]."""
    return (jac_e @ qd[:, :, None])[..., 0]


def check_wrench(f_ff: torch.Tensor, num_envs: int, name: str = "F_ff") -> torch.Tensor:
    """Validate a feed-forward wrench: shape (num_envs, 6), finite. Raises ``ValueError`` naming
    the bad value."""
    if not isinstance(f_ff, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape ({num_envs}, 6), got {type(f_ff).__name__}")
    if tuple(f_ff.shape) != (num_envs, 6):
        raise ValueError(f"{name} must have shape ({num_envs}, 6), got {tuple(f_ff.shape)}")
    bad = ~torch.isfinite(f_ff)
    if bool(bad.any()):
        idx = torch.nonzero(bad)[0].tolist()
        raise ValueError(f"{name} holds a non-finite value {f_ff[idx[0], idx[1]].item()} at world {idx[0]}, "
                         f"axis {idx[1]}")
    return f_ff


class LowPassFilter:
    """Second-order Butterworth low-pass (bilinear transform), one state per world and axis.

    Turns the policy's piecewise-constant F_ff (policy rate, ~100 Hz) into a smooth 1 kHz command,
    as TacDiffusion does on the real robot. Unit DC gain: a held input is reached exactly.

    Args:
        cutoff: -3 dB frequency [Hz]. dt: sample period [s]. shape: (num_envs, 6).
    """

    def __init__(self, cutoff: float, dt: float, shape: tuple[int, ...], *, dtype=torch.float64,
                 device: torch.device | str = "cpu") -> None:
        if not 0.0 < cutoff < 0.5 / dt:
            raise ValueError(f"cutoff {cutoff} Hz must lie in (0, {0.5 / dt}) Hz for dt={dt} s")
        k = math.tan(math.pi * cutoff * dt)
        norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
        self.b = (k * k * norm, 2.0 * k * k * norm, k * k * norm)
        self.a = (2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm)
        self._x = torch.zeros((2, *shape), dtype=dtype, device=device)
        self._y = torch.zeros((2, *shape), dtype=dtype, device=device)
        # fixed views of the two taps (no indexing per step; fixed addresses, so a CUDA graph replays them)
        self._x0, self._x1 = self._x[0], self._x[1]
        self._y0, self._y1 = self._y[0], self._y[1]
        # float64 on the CPU: the same IEEE operations in NumPy on views of the state (bit-identical results,
        # a third of torch's dispatch cost per 1 kHz step at a few worlds)
        self._np_state = ((self._x0.numpy(), self._x1.numpy(), self._y0.numpy(), self._y1.numpy())
                      if self._x.device.type == "cpu" and dtype == torch.float64 else None)

    def reset(self, value: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> None:
        """Set the filter at rest on ``value`` (default 0) for the worlds in ``mask`` (default all)."""
        v = torch.zeros_like(self._x[0]) if value is None else value.to(self._x)
        if mask is None:
            self._x[:] = v
            self._y[:] = v
        else:
            m = mask.reshape(-1, *([1] * (v.dim() - 1)))
            self._x.copy_(torch.where(m, v, self._x))
            self._y.copy_(torch.where(m, v, self._y))

    def __call__(self, u: torch.Tensor) -> torch.Tensor:
        """One filter step on input ``u`` (num_envs, 6); returns the filtered output."""
        b0, b1, b2 = self.b
        a1, a2 = self.a
        if (self._np_state is not None and u.device.type == "cpu" and u.dtype == torch.float64
                and not u.requires_grad):
            x0, x1, y0, y1 = self._np_state
            un = u.numpy()
            yn = b0 * un + b1 * x0 + b2 * x1 - a1 * y0 - a2 * y1
            np.copyto(x1, x0)
            np.copyto(x0, un)
            np.copyto(y1, y0)
            np.copyto(y0, yn)
            return torch.from_numpy(yn)
        x0, x1, y0, y1 = self._x0, self._x1, self._y0, self._y1
        y = b0 * u + b1 * x0 + b2 * x1 - a1 * y0 - a2 * y1
        x1.copy_(x0)
        x0.copy_(u)
        y1.copy_(y0)
        y0.copy_(y)
        return y
