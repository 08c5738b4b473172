import math

import pytest
import torch
from tensordict import TensorDict

from sidiff.teachers import InsertionTeacher, PushDown, SearchParams, SearchTeacher, StagedPolicy


def _algorithm1(p: SearchParams, f_ext_z: list[float]) -> list[tuple[float, float, float]]:
    """Algorithm 1 as printed, one loop iteration per reading (scalar reference)."""
    theta, f_z, out = p.theta, p.c, []
    for f in f_ext_z:
        r = p.a + p.b * theta
        if p.p_s == 1:
            fx, fy = p.d_x * r * math.sin(theta), p.d_y * r * math.cos(theta)
        else:
            fx, fy = p.d_x * r * math.cos(theta), p.d_y * r * math.sin(theta)
        if f > -p.c + 0.05:
            f_z += 2e-3
        elif f < -p.c - 0.05:
            f_z -= 2e-3
        out.append((fx, fy, f_z))
        theta += p.d_theta
    return out


def _td(n, f_ext_z, z, time):
    wrench = torch.zeros(n, 6)
    wrench[:, 2] = f_ext_z
    return TensorDict({"wrench_ext_mean": wrench, "z_disp": torch.full((n, 1), z), "time": torch.full((n, 1), time)},
                      [n])


def test_search_teacher_reproduces_algorithm1():
    params = SearchParams(p_s=-1, d_x=1, d_y=-1, a=-0.12, b=-0.18, c=-6.5, theta=-45.0, d_theta=-0.03)
    readings = [0.0, 3.0, 6.5, 6.56, 8.0, 6.44, 7.0] * 5
    ref = _algorithm1(params, readings)
    teacher = SearchTeacher(1, randomized=False, params=params, loop_rate=1000.0, tick_dt=0.001)
    for k, f in enumerate(readings):
        td = teacher(_td(1, f, 0.0, 0.001 * (k + 1)))
        fx, fy, fz = (float(v) for v in td["action"][0, :3])
        assert abs(fx - ref[k][0]) < 1e-5 and abs(fy - ref[k][1]) < 1e-5 and abs(fz - ref[k][2]) < 1e-5
        assert td["action"][0, 3:].abs().max() == 0


def test_eight_trajectory_families():
    families = set()
    for p_s in (-1, 1):
        for d_x in (-1, 1):
            for d_y in (-1, 1):
                p = SearchParams(p_s=p_s, d_x=d_x, d_y=d_y)
                t = SearchTeacher(1, randomized=False, params=p, loop_rate=100.0)
                f = [t.iterate(torch.tensor([7.0], dtype=torch.float64), torch.tensor([True]))[0, :2].clone()
                     for _ in range(200)]
                start = (math.copysign(1, float(f[0][0])), math.copysign(1, float(f[0][1])))
                turn = math.copysign(1, float(f[0][0] * f[100][1] - f[0][1] * f[100][0]))
                families.add((start, turn))
    assert len(families) == 8


def test_teacher_r_draws_within_algorithm1_ranges_and_teacher_d_is_fixed():
    t = SearchTeacher(4096, randomized=True, seed=1)
    assert set(t.p_s.unique().tolist()) == {-1.0, 1.0} and set(t.d_x.unique().tolist()) == {-1.0, 1.0}
    for name, lo, hi in (("a", -0.2, -0.1), ("b", -0.2, -0.1), ("c", -10.0, -5.0), ("theta", -60.0, -40.0),
                         ("d_theta", -0.05, -0.01)):
        v = getattr(t, name)
        assert float(v.min()) >= lo and float(v.max()) <= hi and float(v.std()) > 0
    d = SearchTeacher(8, randomized=False)
    assert torch.all(d.c == -7.0) and torch.all(d.theta == -50.0) and torch.all(d.d_theta == -5.5e-3)


def test_trial_params_report_the_draws_with_the_start_angle():
    t = SearchTeacher(3, randomized=True, seed=2)
    t(_td(3, 7.0, 0.0, 0.0))  # the trials' first tick draws their parameters; theta runs on from there
    start = t.trial_params()
    assert set(start) == set(SearchTeacher.PARAM_NAMES)
    assert all(v.shape == (3,) and v.dtype == torch.float64 for v in start.values())
    assert torch.allclose(t.theta - start["theta"], t.iterations_per_tick * start["d_theta"])
    assert float(start["theta"].min()) >= -60.0 and float(start["theta"].max()) <= -40.0
    t(_td(3, 7.0, 0.0, 0.01))
    assert torch.equal(t.trial_params()["theta"], start["theta"])  # the reported start stays
    assert torch.allclose(t.theta - start["theta"], 2 * t.iterations_per_tick * start["d_theta"])
    d = SearchTeacher(2, randomized=False).trial_params()
    assert d["a"].tolist() == [-0.15, -0.15] and d["theta"].tolist() == [-50.0, -50.0]
    staged = StagedPolicy(SearchTeacher(2, randomized=False), InsertionTeacher(2))
    assert staged.trial_params()["c"].tolist() == [-7.0, -7.0]


def test_loop_rate_must_give_whole_iterations_per_tick():
    assert SearchTeacher(1).iterations_per_tick == 5  # the calibrated 500 Hz at a 100 Hz policy tick
    with pytest.raises(ValueError, match="250"):
        SearchTeacher(1, loop_rate=250.0)
    with pytest.raises(ValueError, match="50"):
        SearchTeacher(1, loop_rate=50.0)


def test_stop_at_z_max_holds_last_action():
    t = SearchTeacher(2, randomized=False, loop_rate=1000.0)
    a0 = t(_td(2, 7.0, 0.0, 0.01))["action"].clone()
    a1 = t(_td(2, 7.0, 0.001, 0.02))["action"].clone()
    a2 = t(_td(2, 7.0, 0.0031, 0.02))["action"].clone()  # z reached 3 mm: the loop stops
    a3 = t(_td(2, 2.0, 0.004, 0.03))["action"].clone()
    assert not torch.equal(a0, a1)
    assert torch.equal(a1, a2) and torch.equal(a2, a3)
    assert not bool(t.holding_done(torch.full((2,), 0.2)).any())
    assert bool(t.holding_done(torch.full((2,), 0.02 + 0.25)).all())
    t(_td(2, 7.0, 0.0, 0.0))  # a new trial re-initialises
    assert not bool(t.stopped.any())


def test_insertion_teacher_wiggles_only_when_stuck():
    t = InsertionTeacher(1)

    def step(time, f_res, v_z):
        obs = torch.zeros(1, 36)
        obs[0, 14] = v_z
        res = torch.zeros(1, 6)
        res[0, 2] = f_res
        td = TensorDict({"wrench_res": res, "observation": obs, "mode": torch.ones(1, 1, dtype=torch.long),
                         "time": torch.full((1, 1), time)}, [1])
        return t(td)["action"][0]

    # free motion: |f_res| rises to a peak, speed grows; reference recorded at the peak
    for k, (f, v) in enumerate([(2.0, -0.01), (5.0, -0.02), (6.0, -0.03), (4.0, -0.03)]):
        a = step(0.5 + 0.01 * k, f, v)
        assert torch.allclose(a[[0, 1, 3, 4, 5]], torch.zeros(5)) and float(a[2]) == -8.0
    assert abs(float(t.ref_speed[0]) - 0.03) < 1e-6
    a = step(0.6, 1.0, -0.031)  # still as fast as the reference: no wiggle
    assert torch.allclose(a[[0, 1, 3, 4, 5]], torch.zeros(5))
    a = step(0.7, 1.0, -0.001)  # stuck: the sinusoids of Eq. 11
    t_ins = 0.7 - 0.5
    assert abs(float(a[0]) - float(t.amp[0]) * math.sin(2 * math.pi * 1.2 * t_ins)) < 1e-5
    assert abs(float(a[1]) - float(t.amp[1]) * math.sin(2 * math.pi * 1.2 * t_ins + math.pi / 2)) < 1e-5
    assert float(a[2]) == -8.0


def test_staged_policy_follows_mode():
    class Const(torch.nn.Module):
        def __init__(self, v):
            super().__init__()
            self.v = v
            self.in_keys, self.out_keys = ["mode"], ["action"]

        def forward(self, td):
            td.set("action", torch.full((td.batch_size[0], 6), self.v))
            return td

    from tensordict.nn import TensorDictModuleBase

    class C(TensorDictModuleBase, Const):
        pass

    pol = StagedPolicy(C(1.0), C(2.0))
    td = TensorDict({"mode": torch.tensor([[0], [1], [0]])}, [3])
    assert pol(td)["action"][:, 0].tolist() == [1.0, 2.0, 1.0]


def test_push_down_pushes_along_minus_z_and_adds_a_yaw_wiggle_only_when_asked():
    t = torch.tensor([[0.0], [0.1], [0.25]])
    plain = PushDown(3)(TensorDict({"time": t}, [3]))["action"]
    assert torch.equal(plain, torch.tensor([[0.0, 0.0, -7.0, 0.0, 0.0, 0.0]] * 3))
    act = PushDown(3, force=5.0, yaw_amplitude=2.6, yaw_frequency=1.2)(TensorDict({"time": t}, [3]))["action"]
    want = 2.6 * torch.sin(2 * math.pi * 1.2 * t.reshape(3))
    assert torch.allclose(act[:, 5], want, atol=1e-6) and act[1, 5] > 1.0  # m_z = A sin(2 pi f t), about z_E
    assert torch.equal(act[:, :5], torch.tensor([[0.0, 0.0, -5.0, 0.0, 0.0]] * 3))  # only m_z moves
    for kw, name in (({"force": 0.0}, "force"), ({"yaw_amplitude": -1.0}, "yaw_amplitude"),
                     ({"yaw_amplitude": math.nan}, "yaw_amplitude"), ({"yaw_frequency": 0.0}, "yaw_frequency")):
        with pytest.raises(ValueError, match=name):
            PushDown(3, **kw)
