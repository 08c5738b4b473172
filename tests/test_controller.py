"""Unit tests of the control law (paper Eq. 2) and the pose error, against hand-computed values."""

import math

import torch

from sidiff.controller import impedance_torques, impedance_wrench, pose_error, wrench_from_joint_torques
from sidiff.kinematics import ArmKinematics

F64 = torch.float64


def _rot_z(a: float) -> torch.Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def test_pose_error_is_the_desired_minus_the_actual_pose_in_e():
    r = _rot_z(0.3)[None]
    p = torch.tensor([[0.5, 0.0, 0.2]], dtype=F64)
    assert torch.allclose(pose_error(p, r, p, r), torch.zeros(1, 6, dtype=F64))
    # desired 2 mm above along z_B = z_E: the error points along +z_E
    e = pose_error(p + torch.tensor([[0.0, 0.0, 2e-3]], dtype=F64), r, p, r)
    assert torch.allclose(e[0, :3], torch.tensor([0.0, 0.0, 2e-3], dtype=F64), atol=1e-12)
    # desired 1 mm along x_B, E yawed by 90 degrees: x_B is -y_E
    r90 = _rot_z(math.pi / 2)[None]
    e = pose_error(p + torch.tensor([[1e-3, 0.0, 0.0]], dtype=F64), r90, p, r90)
    assert torch.allclose(e[0, :3], torch.tensor([0.0, -1e-3, 0.0], dtype=F64), atol=1e-12)
    # a small desired yaw of 0.01 rad about z_E: the rotation error is +0.01 about z_E
    e = pose_error(p, r @ _rot_z(0.01)[None], p, r)
    assert abs(float(e[0, 5]) - 0.01) < 1e-6 and float(e[0, 3:5].abs().max()) < 1e-9


def test_impedance_wrench_is_feed_forward_plus_spring_plus_damper():
    f_ff = torch.tensor([[0.0, 0.0, -7.0, 0.0, 0.0, 0.1]], dtype=F64)
    e = torch.tensor([[1e-3, 0.0, -2e-3, 0.0, 0.01, 0.0]], dtype=F64)
    twist = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.0, -0.2]], dtype=F64)
    k = torch.full((6,), 500.0, dtype=F64)
    d = torch.full((6,), 25.0, dtype=F64)
    w = impedance_wrench(f_ff, e, twist, k, d)
    expected = f_ff + k * e - d * twist
    assert torch.allclose(w, expected)
    assert abs(float(w[0, 2]) - (-7.0 - 1.0)) < 1e-12       # -7 N push + 500 N/m x -2 mm


def test_torques_realise_the_commanded_wrench_at_the_ee():
    kin = ArmKinematics()
    q = torch.tensor([[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785398]], dtype=F64)
    _, r, jac = kin.forward(q)
    jac_e = kin.to_ee(jac, r)
    cmd = torch.tensor([[1.0, -2.0, -7.0, 0.1, 0.0, -0.2]], dtype=F64)
    bias = torch.zeros(1, 7, dtype=F64)
    tau = impedance_torques(cmd, jac_e, bias, qd=torch.zeros(1, 7, dtype=F64), q=q, q_home=q[0],
                            ns_stiffness=10.0, ns_damping=2.0, effort_limit=torch.full((7,), 87.0, dtype=F64))
    # at the home posture the null-space term vanishes: tau = J^T F, and Eq. 4 gives F back
    assert torch.allclose(tau, (jac_e.transpose(1, 2) @ cmd[:, :, None])[..., 0], atol=1e-9)
    assert torch.allclose(wrench_from_joint_torques(tau, jac_e), cmd, atol=1e-9)
    clipped = impedance_torques(cmd * 1e3, jac_e, bias, qd=torch.zeros(1, 7, dtype=F64), q=q, q_home=q[0],
                                ns_stiffness=10.0, ns_damping=2.0, effort_limit=torch.full((7,), 5.0, dtype=F64))
    assert float(clipped.abs().max()) <= 5.0 + 1e-12
