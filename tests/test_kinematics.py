import pytorch_kinematics as pk
import torch

from sidiff.controller import LowPassFilter, check_wrench, wrench_from_joint_torques
from sidiff.kinematics import ArmKinematics, panda_urdf_path


def test_fused_kinematics_match_pytorch_kinematics():
    chain = pk.build_serial_chain_from_urdf(panda_urdf_path().read_bytes(), "panda_hand_tcp").to(dtype=torch.float64)
    kin = ArmKinematics()
    q = torch.randn(16, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    p, r, jac = kin.forward(q)
    t = chain.forward_kinematics(q).get_matrix()
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    assert torch.allclose(jac, chain.jacobian(q), atol=1e-9)
    assert torch.allclose(p, t[:, :3, 3], atol=1e-9)
    assert torch.allclose(r, t[:, :3, :3] @ flip, atol=1e-9)


def test_ik_reaches_target():
    kin = ArmKinematics()
    q0 = torch.tensor([[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]], dtype=torch.float64)
    target = torch.tensor([[0.5, 0.01, 0.25]], dtype=torch.float64)
    q = kin.inverse(target, torch.eye(3, dtype=torch.float64)[None], q0)
    p, r, _ = kin.forward(q)
    assert torch.allclose(p, target, atol=1e-8)
    assert torch.allclose(r[0], torch.eye(3, dtype=torch.float64), atol=1e-7)


def test_wrench_round_trip():
    kin = ArmKinematics()
    q = torch.tensor([[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]], dtype=torch.float64)
    _, r, jac = kin.forward(q)
    je = kin.to_ee(jac, r)
    f = torch.tensor([[1.0, -2.0, 7.0, 0.1, 0.2, -0.3]], dtype=torch.float64)
    tau = (je.transpose(1, 2) @ f[:, :, None])[..., 0]
    assert torch.allclose(wrench_from_joint_torques(tau, je), f, atol=1e-10)


def test_low_pass_filter_unit_gain_and_smoothing():
    filt = LowPassFilter(30.0, 1e-3, (2, 6))
    u = torch.ones(2, 6, dtype=torch.float64)
    first = filt(u)
    assert float(first.max()) < 0.02  # a step is not passed through at once
    for _ in range(300):
        y = filt(u)
    assert torch.allclose(y, u, atol=1e-6)


def test_low_pass_filter_host_path_equals_the_torch_path_bit_for_bit():
    """The CPU float64 filter steps in NumPy on views of its state; the torch path (CUDA, float32, autograd) must
    give the same bits, through masked resets and non-contiguous inputs."""
    fast, ref = LowPassFilter(10.0, 1e-3, (3, 6)), LowPassFilter(10.0, 1e-3, (3, 6))
    ref._np_state = None  # force the torch operations
    assert fast._np_state is not None and LowPassFilter(10.0, 1e-3, (3, 6), dtype=torch.float32)._np_state is None
    gen = torch.Generator().manual_seed(1)
    for k in range(200):
        u = torch.randn(6, 3, dtype=torch.float64, generator=gen).T * 20.0  # a transposed, non-contiguous view
        if k == 80:
            mask = torch.tensor([True, False, True])
            start = torch.randn(3, 6, dtype=torch.float64, generator=gen)
            fast.reset(start, mask=mask)
            ref.reset(start, mask=mask)
        a, b = fast(u), ref(u)
        assert torch.equal(a, b), k
    assert torch.equal(fast._x, ref._x) and torch.equal(fast._y, ref._y)


def test_check_wrench_errors():
    import pytest

    with pytest.raises(ValueError, match=r"shape \(2, 6\), got \(2, 5\)"):
        check_wrench(torch.zeros(2, 5), 2)
    bad = torch.zeros(2, 6)
    bad[1, 3] = float("nan")
    with pytest.raises(ValueError, match="nan at world 1, axis 3"):
        check_wrench(bad, 2)
    bad[1, 3] = float("inf")
    with pytest.raises(ValueError, match="inf"):
        check_wrench(bad, 2)


def test_urdf_parse_is_quiet_about_the_franka_dynamics_attributes(capfd, caplog):
    """The example-robot-data URDF's extra <dynamics> attributes go to the log at DEBUG, not to stderr."""
    import logging

    from sidiff import kinematics

    with caplog.at_level(logging.DEBUG, logger="sidiff.kinematics"):
        chain = kinematics._quiet_parse(pk, panda_urdf_path().read_bytes())
    assert "Unknown attribute" not in capfd.readouterr().err
    assert sum("Unknown attribute" in r.getMessage() for r in caplog.records) == 28
    assert len(chain.get_joint_parameter_names()) == 7
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core
    assert core.on_error is core.on_error_stderr   # the parser's handler is restored


def test_env_build_is_quiet_about_warp_module_loads_unless_asked():
    """A fresh process that builds the Newton model prints no Warp banner or "Module ... load" lines; with
    SIDIFF_WARP_VERBOSE=1 it does, and a log level the caller set is left alone."""
    import os
    import subprocess
    import sys

    code = ("import warp as wp; from sidiff.scene import build_model, quiet_warp; from sidiff.shapes import load_shape;"
            " from sidiff.config import load_scene_config; build_model(load_shape('cuboid'), load_scene_config());"
            " print('level', wp.config.log_level)")
    env = {k: v for k, v in os.environ.items() if k != "SIDIFF_WARP_VERBOSE"}
    quiet = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert quiet.returncode == 0, quiet.stderr
    out = quiet.stdout + quiet.stderr
    assert "Module " not in out and "initialized" not in out and "level 30" in out
    loud = subprocess.run([sys.executable, "-c", code], env={**env, "SIDIFF_WARP_VERBOSE": "1"},
                          capture_output=True, text=True, timeout=300)
    assert loud.returncode == 0, loud.stderr
    assert "Module " in loud.stdout + loud.stderr and "level 20" in loud.stdout
    # Warp's native "no CUDA driver" line: gone from the quiet process on a machine without a driver, kept
    # with SIDIFF_WARP_VERBOSE=1 (on a machine with a driver it never prints)
    from sidiff.scene import _NO_DRIVER_LINE, _cuda_driver_loadable

    assert _NO_DRIVER_LINE not in out
    if not _cuda_driver_loadable():
        assert _NO_DRIVER_LINE in loud.stderr


def test_warp_init_without_the_driver_line_keeps_everything_else_on_stderr(capfd):
    """The quiet initialisation drops the one driver line and writes any other stderr output again."""
    import os

    from sidiff import scene

    class FakeWarp:
        @staticmethod
        def init():
            os.write(2, b"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU ...\n")
            os.write(2, b"another line\n")

    scene._init_warp_without_driver_warning(FakeWarp)
    err = capfd.readouterr().err
    assert err == "another line\n"
