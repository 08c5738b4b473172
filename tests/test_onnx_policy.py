"""A user's ONNX policy with the TacDiffusion interface: mapping, noise input, registry, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

onnx = pytest.importorskip("onnx")  # the dev extra installs it; the onnx extra alone does not
from onnx import TensorProto, helper  # noqa: E402

from sidiff.onnx_policy import OnnxMapping, OnnxPolicy  # noqa: E402
from sidiff.policies import make_policy, policy_schedule  # noqa: E402


def _linear_model(path, w: np.ndarray, noise: bool = False) -> None:
    """out = obs @ w (+ noise): a stand-in for an exported chain, (N, 36) -> (N, 6)."""
    inputs = [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 36])]
    nodes = [helper.make_node("MatMul", ["obs", "W"], ["y" if noise else "out"])]
    if noise:
        inputs.append(helper.make_tensor_value_info("noise", TensorProto.FLOAT, ["N", 6]))
        nodes.append(helper.make_node("Add", ["y", "noise"], ["out"]))
    graph = helper.make_graph(nodes, "lin", inputs, [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", 6])],
                              initializer=[helper.make_tensor("W", TensorProto.FLOAT, w.shape, w.flatten().tolist())])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def test_mapping_orders_and_signs(tmp_path):
    rng = np.random.default_rng(0)
    w = rng.standard_normal((36, 6)).astype(np.float32)
    _linear_model(tmp_path / "p.onnx", w)
    order = list(range(18, 36)) + list(range(18))          # the graph wants the previous frame first
    sign = [-1.0] * 3 + [1.0] * 33                           # and f_ext with the opposite sign
    m = OnnxMapping(obs_order=tuple(order), obs_sign=tuple(sign), action_order=(1, 0, 2, 3, 4, 5),
                    action_sign=(1.0, 1.0, -1.0, 1.0, 1.0, 1.0))
    pol = OnnxPolicy(tmp_path / "p.onnx", m)
    obs = torch.randn(4, 36)
    act = pol(TensorDict({"observation": obs}, [4]))["action"]
    x = obs[:, order].numpy() * np.array(sign, dtype=np.float32)
    ref = (x @ w)[:, [1, 0, 2, 3, 4, 5]] * np.array([1, 1, -1, 1, 1, 1], dtype=np.float32)
    np.testing.assert_allclose(act.numpy(), ref, rtol=1e-5, atol=1e-5)


def test_noise_input_is_seeded_and_sidecar_is_read(tmp_path):
    _linear_model(tmp_path / "n.onnx", np.zeros((36, 6), np.float32), noise=True)
    (tmp_path / "n.onnx.toml").write_text('schedule = "two_stage"\n[action]\nsign = [1, 1, 1, 1, 1, -1]\n')
    a = OnnxPolicy(tmp_path / "n.onnx", seed=3)(TensorDict({"observation": torch.zeros(2, 36)}, [2]))["action"]
    b = OnnxPolicy(tmp_path / "n.onnx", seed=3)(TensorDict({"observation": torch.zeros(2, 36)}, [2]))["action"]
    assert torch.equal(a, b) and a.abs().sum() > 0
    assert policy_schedule(tmp_path / "n.onnx") == "two_stage"


def test_registry_runs_an_onnx_file_in_the_env(tmp_path):
    from sidiff.evaluation import run_trials

    w = np.zeros((36, 6), np.float32)
    _linear_model(tmp_path / "z.onnx", w)
    res = run_trials(str(tmp_path / "z.onnx"), torch.zeros(2, 2, dtype=torch.float64), num_envs=2, max_time=0.05,
                     progress=False)
    assert res.success.shape == (2,) and policy_schedule(str(tmp_path / "z.onnx")) == "single_stage"


def test_make_policy_builds_an_onnx_policy(tmp_path):
    from sidiff.env import PegInHoleEnv

    _linear_model(tmp_path / "m.onnx", np.zeros((36, 6), np.float32))
    env = PegInHoleEnv("cuboid", num_envs=1)
    try:
        assert isinstance(make_policy(str(tmp_path / "m.onnx"), env), OnnxPolicy)
    finally:
        env.close()


def test_bad_mapping_and_file_are_named(tmp_path):
    with pytest.raises(ValueError, match="obs_order needs 36 values"):
        OnnxMapping(obs_order=(0, 1))
    with pytest.raises(ValueError, match="action_sign: factors must be numbers"):
        OnnxMapping(action_sign=(1.0, 1.0, 1.0, 1.0, 1.0, float("nan")))
    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        OnnxPolicy(tmp_path / "missing.onnx")
    _linear_model(tmp_path / "b.onnx", np.zeros((36, 6), np.float32))
    (tmp_path / "b.onnx.toml").write_text('schedule = "three_stage"\n')
    with pytest.raises(ValueError, match=r"b.onnx.toml: OnnxMapping.schedule must be one of"):
        OnnxPolicy(tmp_path / "b.onnx")
