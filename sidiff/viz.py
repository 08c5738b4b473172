"""Rerun recordings of peg-in-hole episodes, logged directly with rerun-sdk to ``.rrd`` files.

Entities (per recorded world i): ``world/env_i/robot/<link>`` (URDF visual meshes, transforms every
tick), ``world/env_i/peg`` (the peg body: with a compliant grasp E turned by the grasp's tilt),
``world/env_i/hole`` (transform every tick: the trial's hole tilt and yaw about ``hole_pos``) with its
``world/env_i/hole/<piece>`` meshes (static, in the hole's frame), and time series under
``plots/env_i/{f_ff,f_ext,f_in}/{x,y,z,rx,ry,rz}``, ``plots/env_i/velocity/{x,y,z,wx,wy,wz}``,
``plots/env_i/mode``, ``plots/env_i/z_disp``; outcomes are ``events/env_i`` text logs. Timelines:
``sim_time`` [s] (time within the trial) and ``tick`` (policy ticks since the recording started, monotonic
across the episodes of a collector run). Frames: world = robot base B; wrenches/velocities in E (docs/frames.md).

Two ways to record: :class:`RerunRecorder`, a TorchRL ``Transform`` on a ``TransformedEnv`` (as
``torchrl.record.VideoRecorder`` is), which logs every step of the env it wraps, also under a collector;
or :class:`EpisodeRecorder` driven by hand on a sim. Both work on either physics backend: they read the
body poses through :meth:`sidiff.sim.PhysicsBackend.body_poses`.

View with ``rerun FILE.rrd`` (or ``rerun FILE.rrd --web-viewer``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from sidiff import layout as L
from sidiff.kinematics import panda_urdf_path
from sidiff.shapes import convex_hull_triangles, hole_wall_pieces, peg_polygon
from sidiff.sim.backend import quat_to_matrix

__all__ = ["EpisodeRecorder", "RerunRecorder"]

_AXES6 = L.ACTION_AXES
_VEL6 = ("x", "y", "z", "wx", "wy", "wz")


def _quat_matrix(q) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion ``q`` (w, x, y, z): its columns are the turned axes."""
    return quat_to_matrix(torch.as_tensor(np.asarray(q, dtype=np.float64))).numpy()


def _urdf_visuals() -> dict[str, tuple[Path, np.ndarray]]:
    """link name -> (visual mesh path, 4x4 visual origin) from the URDF."""
    urdf = panda_urdf_path()
    root = urdf.parent.parent  # panda_description
    out = {}
    for link in ET.parse(urdf).getroot().iter("link"):
        vis = link.find("visual")
        if vis is None:
            continue
        mesh = vis.find("geometry/mesh")
        if mesh is None:
            continue
        rel = mesh.get("filename").split("panda_description/", 1)[-1]
        origin = np.eye(4)
        org = vis.find("origin")
        if org is not None:
            from scipy.spatial.transform import Rotation  # noqa: PLC0415

            origin[:3, 3] = [float(v) for v in org.get("xyz", "0 0 0").split()]
            origin[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in org.get("rpy", "0 0 0").split()]).as_matrix()
        out[link.get("name")] = (root / rel, origin)
    return out


class EpisodeRecorder:
    """Record worlds of a :class:`~sidiff.sim.PegInHoleSim` (or the sim of a ``PegInHoleEnv``).

    Args:
        path: output ``.rrd`` file (written as it goes; :meth:`close` flushes it).
        sim: the simulation to read geometry and transforms from.
        worlds: indices of the worlds to record (default: world 0).
        application_id: Rerun application id.
    """

    def __init__(self, path: str | Path, sim, worlds: list[int] | None = None, *,
                 application_id: str = "sidiff") -> None:
        import rerun as rr  # noqa: PLC0415

        self.rr = rr
        self.sim = sim
        self.worlds = list(worlds or [0])
        bad = [w for w in self.worlds if not 0 <= w < sim.num_envs]
        if bad:
            raise ValueError(f"worlds {bad} out of range for {sim.num_envs} worlds")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))
        self._tick = 0
        self._bodies = self._body_map()
        self._log_static()
        self._send_blueprint()

    # -- static content ---------------------------------------------------------------------------
    def _body_map(self) -> dict[str, int]:
        """link name -> row of the backend's :meth:`body_poses`."""
        names = self.sim.backend.body_names()
        tcp = "panda_panda_hand_tcp"
        self._peg = names.index("peg_body") if "peg_body" in names and tcp in names else None
        self._tcp = names.index(tcp) if self._peg is not None else None
        return {name.removeprefix("panda_"): k for k, name in enumerate(names) if name != "peg_body"}

    def _log_static(self) -> None:
        import trimesh  # noqa: PLC0415

        rr = self.rr
        rr_log = self.rec.log
        rr_log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        visuals = _urdf_visuals()
        spec = self.sim.spec
        for w in self.worlds:
            base = f"world/env_{w}"
            for link, (mesh_path, origin) in visuals.items():
                if link not in self._bodies or not mesh_path.is_file():
                    continue
                mesh = trimesh.load(mesh_path, force="mesh")
                verts = (np.asarray(mesh.vertices) @ origin[:3, :3].T) + origin[:3, 3]
                rr_log(f"{base}/robot/{link}/mesh", rr.Mesh3D(vertex_positions=verts, triangle_indices=mesh.faces,
                                                              albedo_factor=[0.85, 0.85, 0.88]), static=True)
            for k, piece in enumerate(hole_wall_pieces(spec)):  # in the hole's frame, placed per tick
                rr_log(f"{base}/hole/piece_{k}", rr.Mesh3D(vertex_positions=piece,
                                                           triangle_indices=convex_hull_triangles(piece),
                                                           albedo_factor=[0.55, 0.6, 0.7]), static=True)
            poly = peg_polygon(spec)
            verts = np.concatenate([np.c_[poly, np.zeros(len(poly))], np.c_[poly, np.full(len(poly), spec.length)]])
            rr_log(f"{base}/peg/mesh", rr.Mesh3D(vertex_positions=verts, triangle_indices=convex_hull_triangles(verts),
                                                 albedo_factor=[0.9, 0.55, 0.2]), static=True)

    def _send_blueprint(self) -> None:
        import rerun.blueprint as rrb  # noqa: PLC0415

        w = self.worlds[0]
        plots = [rrb.TimeSeriesView(origin=f"plots/env_{w}/{name}", name=name)
                 for name in ("f_ff", "f_ext", "f_in", "velocity", "z_disp", "mode")]
        bp = rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(origin="world", name="scene"), rrb.Grid(*plots),
                                          column_shares=[3, 2]))
        self.rec.send_blueprint(bp)

    # -- per tick ---------------------------------------------------------------------------------
    def log_tick(self, t: float, *, mode: torch.Tensor | None = None, z_disp: torch.Tensor | None = None) -> None:
        """Log link transforms and the last step's signals at simulation time ``t`` [s]."""
        rr = self.rr
        rec = self.rec
        self._tick += 1
        rec.set_time("tick", sequence=self._tick)  # monotonic across the episodes of a collector run
        rec.set_time("sim_time", duration=float(t))
        sig = self.sim.signals
        pos, quat = self.sim.backend.body_poses()
        hole = self.sim.hole_pos.numpy()  # float64 host tensor on every backend
        hole_q = self.sim.hole_rotation().numpy()
        for w in self.worlds:
            base = f"world/env_{w}"
            for link, b in self._bodies.items():
                q = quat[w, b]  # wxyz
                xyzw = [q[1], q[2], q[3], q[0]]
                rec.log(f"{base}/robot/{link}", rr.Transform3D(translation=pos[w, b], quaternion=xyzw))
            p_peg = sig.tcp_pos[w].detach().to("cpu", torch.float64).numpy()
            r_peg = sig.rot[w].detach().to("cpu", torch.float64).numpy()  # E in B
            if self._peg is not None:  # the compliant grasp: E carried by the peg body instead of the TCP's
                r_tcp, r_body = _quat_matrix(quat[w, self._tcp]), _quat_matrix(quat[w, self._peg])
                r_peg = r_body @ (r_tcp.T @ r_peg)
                p_peg = np.asarray(pos[w, self._peg], dtype=np.float64)  # at the TCP: the grasp turns about it
            tip = p_peg - self.sim.tip_offset * r_peg[:, 2]
            rec.log(f"{base}/peg", rr.Transform3D(translation=tip, mat3x3=r_peg))
            qh = hole_q[w]  # the trial's hole tilt and yaw, about hole_pos
            rec.log(f"{base}/hole", rr.Transform3D(translation=hole, quaternion=[qh[1], qh[2], qh[3], qh[0]]))
            for name, vals, labels in (("f_ff", sig.f_ff, _AXES6), ("f_ext", sig.f_ext, _AXES6),
                                       ("f_in", sig.f_in, _AXES6), ("velocity", sig.twist, _VEL6)):
                row = vals[w].detach().cpu().tolist()
                for j, lab in enumerate(labels):
                    rec.log(f"plots/env_{w}/{name}/{lab}", rr.Scalars(float(row[j])))
            if mode is not None:
                rec.log(f"plots/env_{w}/mode", rr.Scalars(float(mode.reshape(-1)[w])))
            if z_disp is not None:
                rec.log(f"plots/env_{w}/z_disp", rr.Scalars(float(z_disp.reshape(-1)[w])))

    def log_outcome(self, t: float, world: int, success: bool, detail: str = "") -> None:
        """Mark success or failure of ``world`` on the timeline."""
        self.rec.set_time("tick", sequence=self._tick)
        self.rec.set_time("sim_time", duration=float(t))
        level = "INFO" if success else "WARN"
        text = f"{'success' if success else 'failure'} at t={t:.2f} s {detail}".strip()
        self.rec.log(f"events/env_{world}", self.rr.TextLog(text, level=level))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


class RerunRecorder(Transform):
    """Record the worlds ``worlds`` of the :class:`~sidiff.env.PegInHoleEnv` under this transform to ``path``.

    Usage: ``env = TransformedEnv(PegInHoleEnv(...), RerunRecorder("out.rrd", worlds=[0]))``; every
    ``env.step`` (by hand, ``env.rollout`` or a TorchRL collector) logs one tick, and a world's outcome is
    logged once when its trial ends. The file is opened at the first reset or step; :meth:`close` (or
    closing the env) flushes it.

    Args:
        path: output ``.rrd`` file. worlds: indices of the worlds to record (default: world 0).
        application_id: Rerun application id.
    """

    def __init__(self, path: str | Path, worlds: list[int] | None = None, *, application_id: str = "sidiff") -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.path = Path(path)
        self.worlds = list(worlds or [0])
        self.application_id = application_id
        self.recorder: EpisodeRecorder | None = None
        self._logged: torch.Tensor | None = None  # worlds whose outcome of the current trial is logged

    def _sim(self):
        env = self.parent
        base = getattr(env, "base_env", env)
        sim = getattr(base, "sim", None)
        if sim is None:
            raise RuntimeError("RerunRecorder must sit on a TransformedEnv over a PegInHoleEnv")
        return sim

    def _open(self) -> EpisodeRecorder:
        if self.recorder is None:
            sim = self._sim()
            self.recorder = EpisodeRecorder(self.path, sim, self.worlds, application_id=self.application_id)
            self._logged = torch.zeros(sim.num_envs, dtype=torch.bool)
        return self.recorder

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._open()
        t = tensordict_reset[L.TIME].reshape(-1).detach().cpu()
        self._logged &= t > 0  # a world at time 0 starts a new trial
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        rec = self._open()
        time = next_tensordict[L.TIME].reshape(-1).detach().cpu()
        rec.log_tick(float(time[self.worlds[0]]), mode=next_tensordict[L.MODE].detach().cpu(),
                     z_disp=next_tensordict[L.Z_DISP].detach().cpu())
        done = next_tensordict["done"].reshape(-1).detach().cpu()
        success = next_tensordict[L.SUCCESS].reshape(-1).detach().cpu()
        for w in self.worlds:
            if bool(done[w]) and not bool(self._logged[w]):
                rec.log_outcome(float(time[w]), w, bool(success[w]))
                self._logged[w] = True
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def close(self) -> None:
        """Flush and close the file (a later step opens a new recording at the same path)."""
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
