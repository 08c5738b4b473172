"""Probe (not a test): how the search stage of a method fails, trial by trial (docs/results.md, "Where the
searches fail").

Runs the evaluation protocol's placements (or a subset: ``--distances-mm``, ``--regions``, ``--trials``)
with ``run_trials`` and follows the peg tip in the hole frame (``tip_pose``, docs/frames.md) through the
search stage (mode 0). Per trial: the outcome, the closest approach of the tip to the hole axis (r_min), the
tip's depth and lateral speed there, how often the tip entered the chamfer's capture disk (r below the
entrance chamfer's width: a peg whose centre is that close rests on the chamfer face and can slide in),
the mean lateral speed inside it, the farthest excursion, and the commanded lateral force: its mean
magnitude |F_ff,xy| and how fast its direction turns (the spiral's angular rate, rad/s). The summary
groups the trials by outcome: trials that never switched to insertion and still passed through the
capture disk are fly-overs; a second table groups them by the side of the hole the tip was on at r_min (a
pass on an x_B side runs along y_B, and the other way round), a third bins them by the force's turn rate.
With ``--out``, each trial's row in probe_search.json also holds a teacher's Algorithm 1 draws
(``teacher_params``).

    python recipes/probe_search.py --method teacher-r --distances-mm 5
    python recipes/probe_search.py --method teacher-d --shape cylinder --distances-mm 4 5 --out outputs/probe_search

``--crossing R_MM ...`` runs a controlled pass instead of the trials (MuJoCo C): the peg dragged across the hole
at ``--crossing-speed`` [mm/s] along lines R_MM off its axis on each side (+-x_B, +-y_B, both tangents), the
line's axis stiff and the radial axis free, with the joints' friction felt along the chamfer's descent from
rest and while the arm slides along the line (:func:`descent_friction`, :func:`crossing`):

    python recipes/probe_search.py --crossing 0.5 1.0 1.5 --crossing-speed 15

``--scene`` / ``--set SECTION.KEY=VALUE`` probe another scene, as in ``evaluate.py`` (docs/evaluation.md).
"""

from __future__ import annotations

import argparse
import math
import statistics
from pathlib import Path

import torch

from sidiff.cli import (
    add_common_args,
    add_config_args,
    add_scene_args,
    config_from_args,
    positive_int,
    run_recipe,
    scene_from_args,
)
from sidiff.config import ProtocolConfig, SceneConfig, TaskConfig, load_protocol_config, load_task_config
from sidiff.data import write_json_atomic
from sidiff.evaluation import run_trials
from sidiff.machine import machine_name
from sidiff.placement import AXIS_DIRECTIONS, evaluation_grid


def pass_side(x: float, y: float) -> str:
    """The side of the hole a tip at (x, y) [m] in B (relative to the hole axis) lies on: the nearest of
    +x_B, -x_B, +y_B, -y_B. At the closest approach the tip moves perpendicular to this offset, so a pass on
    an x_B side runs along y_B and one on a y_B side along x_B."""
    if abs(x) >= abs(y):
        return "+x_B" if x >= 0.0 else "-x_B"
    return "+y_B" if y >= 0.0 else "-y_B"


class SearchTracker:
    """``on_step`` for :func:`sidiff.evaluation.run_trials`: per trial, the search stage's tip kinematics in
    the hole frame (mm, mm/s). ``capture`` [m]: radius of the capture disk (the entrance chamfer's width)."""

    def __init__(self, total: int, capture: float) -> None:
        self.capture = capture
        inf = float("inf")
        self.rows = [{"r_min": inf, "t_r_min": None, "z_at_r_min": None, "v_at_r_min": None, "xy_at_r_min": None,
                      "r_max": 0.0,
                      "entries": 0, "ticks_in": 0, "v_in_sum": 0.0, "switch_time": None,
                      "f_sum": 0.0, "turn_sum": 0.0, "f_ticks": 0, "turn_time": 0.0} for _ in range(total)]
        self._phi: dict[int, tuple[float, float]] = {}  # trial -> (t, direction of F_ff,xy)
        self._prev: dict[int, tuple[float, float, float, bool]] = {}  # trial -> (t, x, y, inside)
        self._over: set[int] = set()

    def __call__(self, td, first: int) -> None:
        nx = td["next"]
        act = td["action"].detach().to("cpu", torch.float64)
        tip = nx["tip_pose"].detach().to("cpu", torch.float64)
        mode = nx["mode"].reshape(-1).cpu()
        t_now = nx["time"].reshape(-1).to("cpu", torch.float64)
        done = nx["done"].reshape(-1).cpu()
        for i in range(tip.shape[0]):
            k = first + i
            if k >= len(self.rows) or k in self._over:
                continue
            row = self.rows[k]
            t, x, y, z = float(t_now[i]), float(tip[i, 0]), float(tip[i, 1]), float(tip[i, 2])
            if int(mode[i]) != 0:
                if row["switch_time"] is None:
                    row["switch_time"] = t
                self._over.add(k)
                continue
            fx, fy = float(act[i, 0]), float(act[i, 1])
            row["f_sum"] += (fx * fx + fy * fy) ** 0.5
            row["f_ticks"] += 1
            if fx * fx + fy * fy > 1e-6:
                phi = math.atan2(fy, fx)
                last = self._phi.get(k)
                if last is not None and t > last[0]:
                    row["turn_sum"] += abs(math.remainder(phi - last[1], 2.0 * math.pi))
                    row["turn_time"] += t - last[0]
                self._phi[k] = (t, phi)
            r = (x * x + y * y) ** 0.5
            prev = self._prev.get(k)
            v = None
            if prev is not None and t > prev[0]:
                v = ((x - prev[1]) ** 2 + (y - prev[2]) ** 2) ** 0.5 / (t - prev[0])
            inside = r < self.capture
            if inside:
                if prev is None or not prev[3]:
                    row["entries"] += 1
                if v is not None:
                    row["ticks_in"] += 1
                    row["v_in_sum"] += v
            if r < row["r_min"]:
                row.update(r_min=r, t_r_min=t, z_at_r_min=z, v_at_r_min=v, xy_at_r_min=(x, y))
            row["r_max"] = max(row["r_max"], r)
            self._prev[k] = (t, x, y, inside)
            if bool(done[i]):
                self._over.add(k)

    def table(self) -> list[dict]:
        """One dict per trial, lengths in mm and speeds in mm/s."""
        out = []
        for row in self.rows:
            v_in = row["v_in_sum"] / row["ticks_in"] if row["ticks_in"] else None
            xy = row["xy_at_r_min"]
            out.append({"r_min_mm": _mm(row["r_min"]), "t_r_min_s": row["t_r_min"],
                        "side_at_r_min": None if xy is None else pass_side(*xy),
                        "z_at_r_min_mm": _mm(row["z_at_r_min"]),
                        "v_at_r_min_mm_s": _mm(row["v_at_r_min"]), "r_max_mm": _mm(row["r_max"]),
                        "capture_entries": row["entries"], "v_in_capture_mm_s": _mm(v_in),
                        "switch_time_s": row["switch_time"],
                        "force_xy_n": round(row["f_sum"] / row["f_ticks"], 3) if row["f_ticks"] else None,
                        "force_turn_rate_rad_s": round(row["turn_sum"] / row["turn_time"], 3) if row["turn_time"]
                        else None})
        return out


_BINS = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, 20.0), (20.0, float("inf")))


def _arm_at_start(shape: str, clearance: float | None, scene_cfg: SceneConfig | None):
    """The MuJoCo C sim at the aligned search start and, there, the 6-D Jacobian J (6, 7) in B, the arm's
    inverse joint-space inertia M^-1 (7, 7) (armature included) and J's dynamically consistent inverse
    J# = M^-1 J^T (J M^-1 J^T)^-1 (7, 6): the joint velocities a TCP twist takes when a force drives it."""
    import mujoco  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    from sidiff import make_sim  # noqa: PLC0415

    sim = make_sim(shape, clearance=clearance, num_envs=1, scene_cfg=scene_cfg)
    sim.reset(torch.zeros(1, 2, dtype=torch.float64))
    m, d = sim.backend.mj_model, sim.backend.datas[0]
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    _, _, jac = sim.kin.forward(sim.backend.q_arm)
    j6 = jac[0].cpu().numpy()  # (6, 7), base frame
    m_inv = np.linalg.inv(full[:7, :7])
    j_sharp = m_inv @ j6.T @ np.linalg.inv(j6 @ m_inv @ j6.T)  # (7, 6)
    return sim, j6, m_inv, j_sharp


def cartesian_dynamics(shape: str, clearance: float | None = None,
                       scene_cfg: SceneConfig | None = None) -> list[dict]:
    """The arm's translational dynamics at the search start (aligned, on the MuJoCo C backend): per base-frame
    axis the effective mass m = 1 / (J M^-1 J^T)^-1_ii over the 7 arm joints (armature included) [kg], and
    with Eq. 2's K and D the natural frequency sqrt(K / m) [rad/s] and damping ratio D / (2 sqrt(K m)).
    A force turning near the natural frequency drives the peg around at resonance. ``joint_friction_n``: the
    joints' Coulomb friction (``[robot].joint_friction``) felt at the TCP when it slides along that axis
    without turning, sum_i tau_f,i |qd_i| per unit TCP speed [N], with qd from the 6-D Jacobian's
    dynamically consistent inverse M^-1 J^T (J M^-1 J^T)^-1 (how a force drives the arm). ``scene_cfg``:
    another scene (default the shipped one)."""
    import numpy as np  # noqa: PLC0415

    sim, j6, m_inv, j_sharp = _arm_at_start(shape, clearance, scene_cfg)
    lam = np.linalg.inv(j6[:3] @ m_inv @ j6[:3].T)
    tau_f = np.asarray(sim.cfg.robot.joint_friction, dtype=float)
    k, dmp = sim.cfg.controller.stiffness, sim.cfg.controller.damping
    rows = []
    for i, axis in enumerate("xyz"):
        mass = float(lam[i, i])
        rows.append({"axis": axis, "mass_kg": round(mass, 3), "natural_rad_s": round(math.sqrt(k[i] / mass), 2),
                     "damping_ratio": round(dmp[i] / (2.0 * math.sqrt(k[i] * mass)), 3),
                     "joint_friction_n": round(float(tau_f @ np.abs(j_sharp[:, i])), 3)})
    return rows


def _crossings() -> list[tuple[str, tuple[float, float], int, tuple[float, float]]]:
    """(side, offset direction, tangent sign, tangent direction) of the 8 crossings, in B's x-y: each side of
    the hole (the peg's offset from its axis, :data:`AXIS_DIRECTIONS`) with the two tangents perpendicular to it."""
    return [(name, (sx, sy), sg, (-sy * sg, sx * sg)) for name, (sx, sy) in AXIS_DIRECTIONS.items() for sg in (1, -1)]


def descent_friction(shape: str, clearance: float | None = None, scene_cfg: SceneConfig | None = None,
                     slope: float = 2.0) -> list[dict]:
    """The joints' Coulomb friction felt at the TCP [N] when the peg slides down the entrance chamfer's face
    (toward the hole axis and down, ``slope`` [m of depth per m of width]: the shipped 1:2 lead-in) from a
    rest (``static_n``: sum_i tau_f,i |qd_i| along the unit descent direction) and while the arm already
    slides along the crossing's tangent (``crossing_n``: a joint that the tangent's motion turns already
    slides, so it adds tau_f,i sign(qt_i) qd_i, which can help; a joint at rest adds tau_f,i |qd_i|).
    One row per side and tangent of :func:`_crossings`, at the aligned search start (MuJoCo C)."""
    import numpy as np  # noqa: PLC0415

    sim, _, _, j_sharp = _arm_at_start(shape, clearance, scene_cfg)
    tau_f = np.asarray(sim.cfg.robot.joint_friction, dtype=float)
    rows = []
    for side, (sx, sy), sign, (tx, ty) in _crossings():
        down = np.array([-sx, -sy, -slope]) / math.sqrt(1.0 + slope * slope)
        qd = j_sharp[:, :3] @ down
        qt = j_sharp[:, :3] @ np.array([tx, ty, 0.0])
        sliding = np.abs(qt) > 1e-3 * np.abs(qt).max()
        crossing_n = float(np.sum(np.where(sliding, tau_f * np.sign(qt) * qd, tau_f * np.abs(qd))))
        rows.append({"side": side, "tangent": "+" if sign > 0 else "-", "static_n": round(float(tau_f @ np.abs(qd)), 2),
                     "crossing_n": round(crossing_n, 2),
                     "sliding_joints": [int(j) + 1 for j in np.nonzero(sliding)[0]]})
    return rows


def crossing(shape: str, radius: float, speed: float = 0.015, clearance: float | None = None,
             scene_cfg: SceneConfig | None = None, press: float = 7.0, run_up: float = 0.006,
             tangent_stiffness: float = 1.0e4, tangent_damping: float = 400.0,
             switch_depth: float | None = None) -> list[dict]:
    """The peg dragged across the hole at a fixed speed: a controlled version of a search's pass over the
    hole. Eight worlds (MuJoCo C), one per side and tangent of :func:`_crossings`: the peg tip starts
    ``radius`` [m] off the hole axis on that side and ``run_up`` [m] back along the tangent, pressed with
    ``press`` [N] along -z_E; Eq. 2's desired position then moves along the tangent at ``speed`` [m/s] for
    2 x ``run_up``, with the tangent axis stiff (``tangent_stiffness`` [N/m], ``tangent_damping`` [N s/m]) and
    the radial axis free (K = 0), so that only the arm and the contact decide whether the chamfer centres
    the peg and lets it drop. Per crossing: the tip's speed, depth and distance from the axis where it passes
    the closest point of the line, the deepest depth reached and whether it passed ``switch_depth`` [m]
    (default the task's, 3 mm: the search's stop), i.e. whether a search would have caught the hole."""
    from sidiff import make_sim  # noqa: PLC0415

    if not (0.0 <= radius and speed > 0.0 and run_up > 0.0):
        raise ValueError(f"crossing needs radius >= 0, speed > 0 and run_up > 0 [m, m/s], got {radius}, {speed}, "
                         f"{run_up}")
    switch = load_task_config().switch_depth if switch_depth is None else switch_depth
    cases = _crossings()
    n = len(cases)
    f64 = torch.float64
    tang = torch.tensor([t for *_, t in cases], dtype=f64)  # (8, 2)
    side = torch.tensor([o for _, o, _, _ in cases], dtype=f64)  # (8, 2)
    sim = make_sim(shape, clearance=clearance, num_envs=n, scene_cfg=scene_cfg)
    sim.reset(side * radius - tang * run_up)
    stiff, damp = sim.stiffness.clone(), sim.damping.clone()
    along = (tang[:, 0] == 0).long()  # the tangent's axis: 0 (x_B) or 1 (y_B)
    rows_idx = torch.arange(n)
    stiff[rows_idx, along] = tangent_stiffness
    damp[rows_idx, along] = tangent_damping
    stiff[rows_idx, 1 - along] = 0.0
    sim.set_gains(stiffness=stiff, damping=damp)
    p0 = sim.tcp_pose()[0].to(f64)
    r0 = sim.r_des.clone()
    f_ff = torch.zeros(n, 6, dtype=sim.dtype, device=sim.device)
    f_ff[:, 2] = -press
    deepest = torch.full((n,), -math.inf, dtype=f64)
    passed: list[tuple[float, float, float] | None] = [None] * n
    tilt_at: list[tuple[float, float] | None] = [None] * n  # the peg's tilt in the grasp there [rad]
    compliant = sim.cfg.robot.grasp_stiffness > 0.0  # then qpos ends with the tilt about x_TCP, y_TCP
    u_prev = None
    steps = round(2.0 * run_up / speed / sim.dt)
    for k in range(steps):
        p_des = p0.clone()
        p_des[:, :2] += tang * (k * sim.dt * speed)
        sim.set_desired_pose(p_des.to(sim.p_des), r0)
        sim.control_step(f_ff)
        tip = sim.tip_pose().to("cpu", f64)
        depth = -tip[:, 2]
        u = (tip[:, :2] * tang).sum(dim=1)
        if u_prev is not None:
            crossed = [i for i in torch.nonzero((u_prev < 0) & (u >= 0)).flatten().tolist() if passed[i] is None]
            q = sim.qpos() if crossed and compliant else None
            for i in crossed:
                passed[i] = (float(u[i] - u_prev[i]) / sim.dt, float(depth[i]), float(tip[i, :2].norm()))
                if q is not None:
                    tilt_at[i] = (float(q[i, -2]), float(q[i, -1]))
        u_prev = u
        deepest = torch.maximum(deepest, depth)
    rows = []
    for i, (name, _, sign, _) in enumerate(cases):
        v, z, r = passed[i] if passed[i] is not None else (None, None, None)
        tx, ty = tilt_at[i] if tilt_at[i] is not None else (None, None)
        rows.append({"side": name, "tangent": "+" if sign > 0 else "-", "radius_mm": round(1e3 * radius, 3),
                     "speed_mm_s": None if v is None else round(1e3 * v, 1),
                     "depth_mm": None if z is None else round(1e3 * z, 2),
                     "r_mm": None if r is None else round(1e3 * r, 2),
                     "grasp_tilt_deg": None if tx is None else [round(math.degrees(tx), 3), round(math.degrees(ty), 3)],
                     "deepest_mm": round(1e3 * float(deepest[i]), 2), "caught": bool(deepest[i] >= switch)})
    return rows


def _mm(v: float | None) -> float | None:
    return None if v is None or v == float("inf") else round(1e3 * v, 3)


def _median(values: list) -> str:
    vals = [v for v in values if v is not None]
    return f"{statistics.median(vals):.2f}" if vals else "-"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--method", default="teacher-r", help="a method of the policy registry (default teacher-r)")
    add_common_args(ap)
    ap.add_argument("--num-envs", type=positive_int, default=16, help="worlds simulated at a time (default 16)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the trials' pose errors and draws (default 0)")
    ap.add_argument("--distances-mm", type=float, nargs="+", default=None,
                    help="initial misalignments [mm] (default: the protocol's)")
    add_config_args(ap, ProtocolConfig, exclude=("distances",), group="protocol", base=load_protocol_config())
    add_config_args(ap, TaskConfig, group="task", base=load_task_config(),
                    exclude=("search_hold", "max_offset", "insertion_offset"))
    add_scene_args(ap)
    ap.add_argument("--out", default=None, help="folder for probe_search.json (per trial); default: print only")
    ap.add_argument("--crossing", type=float, nargs="+", default=None, metavar="R_MM",
                    help="instead of the trials: drag the peg across the hole on lines passing R_MM [mm] off its axis "
                         "on each side (docs/teachers.md, 'How a search fails'; MuJoCo C)")
    ap.add_argument("--crossing-speed", type=float, default=15.0, metavar="MM_S",
                    help="--crossing: the desired pose's speed along the line [mm/s] (default 15)")
    args = ap.parse_args(argv)
    if args.crossing is not None:
        return _crossing_main(args)
    extra = {} if args.distances_mm is None else {"distances": tuple(d * 1e-3 for d in args.distances_mm)}
    protocol = config_from_args(ProtocolConfig, args, base=load_protocol_config(), **extra)
    task = config_from_args(TaskConfig, args, base=load_task_config())
    offsets = evaluation_grid(protocol=protocol)
    from sidiff.shapes import resolve_spec  # noqa: PLC0415

    spec = resolve_spec(args.shape, clearance=args.clearance)
    tracker = SearchTracker(offsets.shape[0], spec.chamfer)
    scene = scene_from_args(args)
    dyn = cartesian_dynamics(args.shape, args.clearance, scene) if args.device == "cpu" else []
    if dyn:
        print("arm at the search start (Eq. 2's K, D): " + "; ".join(
            f"{r['axis']}: m {r['mass_kg']:g} kg, natural frequency {r['natural_rad_s']:g} rad/s, "
            f"damping ratio {r['damping_ratio']:g}, joint friction felt {r['joint_friction_n']:g} N" for r in dyn))
    res = run_trials(args.method, offsets, shape=args.shape, clearance=args.clearance, num_envs=args.num_envs,
                     task=task, seed=args.seed, device=args.device, progress=False, on_step=tracker,
                     scene_cfg=scene)
    rows = tracker.table()
    for k, (row, outcome) in enumerate(zip(rows, res.labels, strict=True)):
        ok, switched = outcome == "success", row["switch_time_s"] is not None
        row.update(trial=k, offset_mm=[round(1e3 * float(v), 3) for v in offsets[k]], success=ok,
                   outcome=outcome.replace("_", "-"), stage=None if ok else ("insertion" if switched else "search"))
        if res.params is not None:  # a teacher's Algorithm 1 draws for this trial
            row["teacher_params"] = {name: float(v[k]) for name, v in res.params.items()}
    print(f"machine: {machine_name(args.device)}; method {args.method}, shape {spec.name}, "
          f"capture disk {1e3 * spec.chamfer:g} mm (the entrance chamfer's width), {len(rows)} trials, "
          f"seed {args.seed}")
    print("| trial | offset [mm] | outcome | failed in | r_min [mm] | depth there [mm] | speed there [mm/s] "
          "| capture entries | speed inside [mm/s] | r_max [mm] | mean F_xy [N] | F_xy turn rate [rad/s] |")
    print("|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        cells = [r["r_min_mm"], r["z_at_r_min_mm"], r["v_at_r_min_mm_s"], r["capture_entries"],
                 r["v_in_capture_mm_s"], r["r_max_mm"], r["force_xy_n"], r["force_turn_rate_rad_s"]]
        print(f"| {r['trial']} | {r['offset_mm'][0]:.2f}, {r['offset_mm'][1]:.2f} | {r['outcome']} "
              f"| {r['stage'] or '-'} | " + " | ".join("-" if c is None else f"{c:g}" for c in cells) + " |")
    groups = {"successes": [r for r in rows if r["success"]],
              "failed in search, entered the capture disk (fly-overs)":
                  [r for r in rows if r["stage"] == "search" and r["capture_entries"] > 0],
              "failed in search, never in the capture disk": [r for r in rows if r["stage"] == "search"
                                                               and r["capture_entries"] == 0],
              "failed in insertion": [r for r in rows if r["stage"] == "insertion"]}
    print()
    print("| group | trials | median r_min [mm] | median capture entries | median speed inside [mm/s] "
          "| median r_max [mm] | median F_xy turn rate [rad/s] |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    summary = {}
    for name, g in groups.items():
        summary[name] = len(g)
        print(f"| {name} | {len(g)} | {_median([r['r_min_mm'] for r in g])} "
              f"| {_median([r['capture_entries'] for r in g])} | {_median([r['v_in_capture_mm_s'] for r in g])} "
              f"| {_median([r['r_max_mm'] for r in g])} | {_median([r['force_turn_rate_rad_s'] for r in g])} |")
    print()
    print("| side of the hole at r_min (the pass runs across it) | trials | solved | fly-overs | median r_min [mm] "
          "| median depth there [mm] | median speed there [mm/s] |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for side in AXIS_DIRECTIONS:
        g = [r for r in rows if r["side_at_r_min"] == side]
        if g:
            fly = sum(r["stage"] == "search" and r["capture_entries"] > 0 for r in g)
            print(f"| {side} | {len(g)} | {sum(r['success'] for r in g)} | {fly} "
                  f"| {_median([r['r_min_mm'] for r in g])} | {_median([r['z_at_r_min_mm'] for r in g])} "
                  f"| {_median([r['v_at_r_min_mm_s'] for r in g])} |")
    rates = [r["force_turn_rate_rad_s"] for r in rows if r["force_turn_rate_rad_s"] is not None]
    if rates:
        print()
        print("| F_xy turn rate [rad/s] | trials | successes | fly-overs | median speed inside [mm/s] |")
        print("|---|---:|---:|---:|---:|")
        for lo, hi in _BINS:
            g = [r for r in rows if r["force_turn_rate_rad_s"] is not None and lo <= r["force_turn_rate_rad_s"] < hi]
            if g:
                fly = sum(r["stage"] == "search" and r["capture_entries"] > 0 for r in g)
                print(f"| {lo:g}-{hi:g} | {len(g)} | {sum(r['success'] for r in g)} | {fly} "
                      f"| {_median([r['v_in_capture_mm_s'] for r in g])} |")
    result = {"method": args.method, "shape": spec.name, "seed": args.seed, "capture_mm": 1e3 * spec.chamfer,
              "dynamics": dyn,
              "summary": summary, "trials": rows}
    _save(args.out, result, "per-trial results")
    return result


def _save(folder: str | None, result: dict, label: str) -> None:
    """Write ``result`` to ``folder``/probe_search.json (atomically) when a folder is given, and say where."""
    if folder:
        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "probe_search.json", result, indent=1)
        print(f"{label}: {out / 'probe_search.json'}")


def _crossing_main(args: argparse.Namespace) -> dict:
    """``--crossing``: the descent friction by side and tangent, then :func:`crossing` at each radius."""
    if args.device != "cpu":
        raise ValueError(f"--crossing runs on the MuJoCo C backend (--device cpu), got --device {args.device}")
    if args.crossing_speed <= 0.0 or any(r < 0.0 for r in args.crossing):
        raise ValueError(f"--crossing needs radii >= 0 and --crossing-speed > 0, got {args.crossing} and "
                         f"{args.crossing_speed}")
    scene = scene_from_args(args)
    fric = descent_friction(args.shape, args.clearance, scene)
    print(f"machine: {machine_name('cpu')}; shape {args.shape}; the joints' friction felt at the TCP along the "
          "chamfer's descent (toward the axis, 2 mm down per mm in) [N]")
    print("| side | tangent | from rest | while sliding along the tangent | joints the tangent turns |")
    print("|---|---|---:|---:|---|")
    for r in fric:
        print(f"| {r['side']} | {r['tangent']} | {r['static_n']:g} | {r['crossing_n']:g} | "
              f"{', '.join(map(str, r['sliding_joints']))} |")
    rows = []
    for radius in args.crossing:
        rows += crossing(args.shape, radius * 1e-3, args.crossing_speed * 1e-3, args.clearance, scene)
    print(f"\ncrossings at {args.crossing_speed:g} mm/s (tangent stiff, radial free, 7 N press)")
    print("| radius [mm] | side | tangent | speed at the line's closest point [mm/s] | depth there [mm] "
          "| r there [mm] | peg's tilt in the grasp there, about x_TCP / y_TCP [deg] | deepest [mm] | caught |")
    print("|---:|---|---|---:|---:|---:|---|---:|---|")
    for r in rows:
        cells = [r["speed_mm_s"], r["depth_mm"], r["r_mm"]]
        tilt = "-" if r["grasp_tilt_deg"] is None else " / ".join(f"{t:.3f}" for t in r["grasp_tilt_deg"])
        print(f"| {r['radius_mm']:g} | {r['side']} | {r['tangent']} | "
              + " | ".join("-" if c is None else f"{c:g}" for c in cells)
              + f" | {tilt} | {r['deepest_mm']:g} | {'yes' if r['caught'] else 'no'} |")
    result = {"shape": args.shape, "speed_mm_s": args.crossing_speed, "descent_friction": fric, "crossings": rows}
    _save(args.out, result, "results")
    return result


if __name__ == "__main__":
    run_recipe(main)
