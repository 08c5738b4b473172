"""The core's 1 kHz step as two Warp kernels per step around the physics, for MuJoCo Warp (``fused=True``).

The torch step (:meth:`sidiff.sim.core.PegInHoleSim._step`) launches about 170 small kernels a physics step
besides the solver's: the filter, the blow-up check, the forward kinematics and Jacobian, Eq. 2, its null-space
projector and the sensed wrenches. At a few thousand worlds each of them does little work, so the tick is
bound by the number of launches (docs/benchmarks.md). This module does the same arithmetic with one thread
per world in two kernels:

- ``pre`` (before the physics): the blow-up check and restore, the second-order low-pass of the held F_ff,
  the forward kinematics and geometric Jacobian of the arm, the pose error, Eq. 2's wrench, its joint
  torques with the posture spring projected into the null space of J^T (a Cholesky factor of J J^T, kept
  for ``post``), f_in of Eq. 4, the joints' own (sigmoid) friction and the finger hold;
- ``post`` (after it): the contact torques less the joints' friction-loss rows, the raw contact wrench,
  the sensor model (low-pass and white noise; the noise sample is torch's, one launch), the reflex check,
  the observation history, the clock and the tick's mean sensed wrench.

Same equations, frames and units as the torch step (sidiff.controller, sidiff.kinematics; every wrench and
twist in E about the TCP, docs/frames.md), in float32 as the backend. The results agree with the torch
step to float32 round-off (the 6x6 solves are Cholesky here, pivoted LU there), which tests/test_fused.py
checks on Warp's CPU device. The state stays in the same tensors (filters, history, gains, desired pose,
reflex and blow-up flags), so resets, gains and graphs work unchanged; :attr:`PegInHoleSim.signals` holds
fixed buffers that every step writes in place.
"""

# ruff: noqa: UP018 - Warp kernels declare a variable that a loop changes as float(0.0), int(0), bool(True)
import dataclasses
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # pragma: no cover
    from sidiff.sim.core import PegInHoleSim

__all__ = ["FusedStep"]

_KERNELS: dict = {}
# (no ``from __future__ import annotations`` here: Warp reads the kernels' argument types at definition)


def _kernels(wp):
    """The two step kernels (built once per process)."""
    if _KERNELS:
        return _KERNELS["pre"], _KERNELS["post"]
    f32 = wp.float32
    vec7 = wp.types.vector(length=7, dtype=f32)
    mat67 = wp.types.matrix(shape=(6, 7), dtype=f32)
    mat73 = wp.types.matrix(shape=(7, 3), dtype=f32)
    a2 = wp.array2d(dtype=f32)
    a3 = wp.array3d(dtype=f32)

    @wp.func
    def chol_solve(lmat: wp.spatial_matrix, b: wp.spatial_vector) -> wp.spatial_vector:
        y = wp.spatial_vector()
        for r in range(6):
            s = b[r]
            for k in range(r):
                s -= lmat[r, k] * y[k]
            y[r] = s / lmat[r, r]
        x = wp.spatial_vector()
        for rr in range(6):
            r = 5 - rr
            s = y[r]
            for k in range(r + 1, 6):
                s -= lmat[k, r] * x[k]
            x[r] = s / lmat[r, r]
        return x

    @wp.func
    def lowpass(x_in: f32, xs: a3, ys: a3, i: int, k: int, b0: f32, b1: f32, b2: f32, a1: f32, a2c: f32) -> f32:
        """One step of controller.LowPassFilter for world i, axis k; its taps (2, n, 6) updated in place."""
        y = b0 * x_in + b1 * xs[0, i, k] + b2 * xs[1, i, k] - a1 * ys[0, i, k] - a2c * ys[1, i, k]
        xs[1, i, k] = xs[0, i, k]
        xs[0, i, k] = x_in
        ys[1, i, k] = ys[0, i, k]
        ys[0, i, k] = y
        return y

    @wp.func
    def jac_times(jac: mat67, v: vec7) -> wp.spatial_vector:
        out = wp.spatial_vector()
        for k in range(6):
            acc = float(0.0)
            for j in range(7):
                acc += jac[k, j] * v[j]
            out[k] = acc
        return out

    @wp.kernel(enable_backward=False)
    def pre(q: a2, qd: a2, bias: a2, start_q: a2, vmax: f32, blown: wp.array(dtype=wp.bool),
            bad_code: wp.array(dtype=wp.int32),
            f_hold: a2, fx: a3, fy: a3, b0: f32, b1: f32, b2: f32, a1: f32, a2c: f32, u_out: a2,
            offsets: wp.array(dtype=wp.mat44), axes: wp.array(dtype=wp.vec3), tail: wp.mat44, r_te: wp.mat33,
            p_des: a2, r_des: a3, stiffness: a2, damping: a2, q_home: wp.array(dtype=f32),
            effort: wp.array(dtype=f32), ns_k: f32, ns_d: f32,
            fric_on: int, fric_a: wp.array(dtype=f32), fric_k: wp.array(dtype=f32), fric_c: wp.array(dtype=f32),
            fric_z: wp.array(dtype=f32), finger_kp: f32, finger_kd: f32, finger_open: f32, fbias_col: int,
            tau: a2, cmd_out: a2, err_out: a2, p_out: a2, r_out: a3, jac_out: a3, chol_out: a3, twist_out: a2,
            fin_out: a2):
        i = wp.tid()
        nq = q.shape[1]
        nv = qd.shape[1]
        # -- blow-up check and restore (core.begin_step, backend.restore)
        finite = bool(True)
        for j in range(nq):
            if not wp.isfinite(q[i, j]):
                finite = False
        for j in range(nv):
            if not wp.isfinite(qd[i, j]):
                finite = False
        fast = bool(False)
        for j in range(9):  # the arm's and fingers' speeds
            if wp.abs(qd[i, j]) > vmax:
                fast = True
        code = int(0)
        if not finite:
            code = 1
        elif fast:
            code = 2
        bad_code[i] = code
        if code != 0:
            for j in range(nq):
                q[i, j] = start_q[i, j]
            for j in range(nv):
                qd[i, j] = 0.0
            blown[i] = True
        for j in range(bias.shape[1]):
            if not wp.isfinite(bias[i, j]):
                bias[i, j] = 0.0
        # -- the low-pass from the policy's F_ff to 1 kHz (controller.LowPassFilter)
        u = wp.spatial_vector()
        for k in range(6):
            y = lowpass(f_hold[i, k], fx, fy, i, k, b0, b1, b2, a1, a2c)
            u[k] = y
            u_out[i, k] = y
        # -- forward kinematics and the geometric Jacobian (kinematics.ArmKinematics.forward)
        qa = vec7()
        qda = vec7()
        for j in range(7):
            qa[j] = q[i, j]
            qda[j] = qd[i, j]
        t = wp.identity(n=4, dtype=f32)
        zs = mat73()
        os = mat73()
        for j in range(7):
            a = axes[j]
            c = wp.cos(qa[j])
            s = wp.sin(qa[j])
            omc = 1.0 - c
            rot = wp.mat44(c + omc * a[0] * a[0], omc * a[0] * a[1] - s * a[2], omc * a[0] * a[2] + s * a[1], 0.0,
                           omc * a[1] * a[0] + s * a[2], c + omc * a[1] * a[1], omc * a[1] * a[2] - s * a[0], 0.0,
                           omc * a[2] * a[0] - s * a[1], omc * a[2] * a[1] + s * a[0], c + omc * a[2] * a[2], 0.0,
                           0.0, 0.0, 0.0, 1.0)
            t = wp.mul(t, wp.mul(offsets[j], rot))
            rj = wp.mat33(t[0, 0], t[0, 1], t[0, 2], t[1, 0], t[1, 1], t[1, 2], t[2, 0], t[2, 1], t[2, 2])
            z = wp.mul(rj, a)
            for k in range(3):
                zs[j, k] = z[k]
            os[j, 0] = t[0, 3]
            os[j, 1] = t[1, 3]
            os[j, 2] = t[2, 3]
        tcp = wp.mul(t, tail)
        p = wp.vec3(tcp[0, 3], tcp[1, 3], tcp[2, 3])
        r_tcp = wp.mat33(tcp[0, 0], tcp[0, 1], tcp[0, 2], tcp[1, 0], tcp[1, 1], tcp[1, 2],
                         tcp[2, 0], tcp[2, 1], tcp[2, 2])
        r = wp.mul(r_tcp, r_te)
        rt = wp.transpose(r)
        jac = mat67()
        for j in range(7):
            z = wp.vec3(zs[j, 0], zs[j, 1], zs[j, 2])
            o = wp.vec3(os[j, 0], os[j, 1], os[j, 2])
            jv = wp.mul(rt, wp.cross(z, p - o))
            jw = wp.mul(rt, z)
            for k in range(3):
                jac[k, j] = jv[k]
                jac[3 + k, j] = jw[k]
        # -- twist, pose error and Eq. 2's wrench (controller.ee_twist, pose_error, impedance_wrench)
        twist = jac_times(jac, qda)
        pd = wp.vec3(p_des[i, 0], p_des[i, 1], p_des[i, 2])
        e_p = wp.mul(rt, pd - p)
        e_ob = wp.vec3(0.0, 0.0, 0.0)
        for k in range(3):
            rd = wp.vec3(r_des[i, 0, k], r_des[i, 1, k], r_des[i, 2, k])
            e_ob += wp.cross(wp.vec3(r[0, k], r[1, k], r[2, k]), rd)
        e_o = wp.mul(rt, 0.5 * e_ob)
        err = wp.spatial_vector(e_p[0], e_p[1], e_p[2], e_o[0], e_o[1], e_o[2])
        cmd = wp.spatial_vector()
        for k in range(6):
            cmd[k] = u[k] + stiffness[i, k] * err[k] - damping[i, k] * twist[k]
        # -- Cholesky factor of J J^T (kept for the sensed wrenches after the physics)
        lmat = wp.spatial_matrix()
        for rr in range(6):
            for cc in range(rr + 1):
                s = float(0.0)
                for j in range(7):
                    s += jac[rr, j] * jac[cc, j]
                for k in range(cc):
                    s -= lmat[rr, k] * lmat[cc, k]
                if rr == cc:
                    lmat[rr, rr] = wp.sqrt(wp.max(s, 1.0e-12))
                else:
                    lmat[rr, cc] = s / lmat[cc, cc]
        # -- joint torques: J^T F + bias + the null-space posture spring, clipped (controller.impedance_torques)
        posture = vec7()
        for j in range(7):
            posture[j] = ns_k * (q_home[j] - qa[j]) - ns_d * qda[j]
        xs = chol_solve(lmat, jac_times(jac, posture))
        tq = vec7()
        for j in range(7):
            task = float(0.0)
            back = float(0.0)
            for k in range(6):
                task += jac[k, j] * cmd[k]
                back += jac[k, j] * xs[k]
            v = task + (posture[j] - back) + bias[i, j]
            tq[j] = wp.clamp(v, -effort[j], effort[j])
        # -- f_in of Eq. 4: (J J^T)^-1 J (tau - bias) (controller.wrench_from_joint_torques)
        tau_net = vec7()
        for j in range(7):
            tau_net[j] = tq[j] - bias[i, j]
        f_in = chol_solve(lmat, jac_times(jac, tau_net))
        for j in range(7):
            v = tq[j]
            if fric_on != 0:  # the joints' own friction: in the torque, not in f_in or f_ext
                v -= fric_a[j] / (1.0 + wp.exp(-fric_k[j] * (qda[j] + fric_c[j]))) - fric_z[j]
            tau[i, j] = v
        for k in range(2):
            tau[i, 7 + k] = (finger_kp * (finger_open - q[i, 7 + k]) - finger_kd * qd[i, 7 + k]
                             + bias[i, fbias_col + k])
        # -- the step's signals
        for k in range(6):
            cmd_out[i, k] = cmd[k]
            err_out[i, k] = err[k]
            twist_out[i, k] = twist[k]
            fin_out[i, k] = f_in[k]
            for j in range(7):
                jac_out[i, k, j] = jac[k, j]
            for j in range(6):
                chol_out[i, k, j] = lmat[k, j]
        for k in range(3):
            p_out[i, k] = p[k]
            for j in range(3):
                r_out[i, k, j] = r[k, j]

    @wp.kernel(enable_backward=False)
    def post(cons_all: a2, cons: a2, fric_rows: int, efc_type: wp.array2d(dtype=wp.int32),
             efc_id: wp.array2d(dtype=wp.int32), efc_force: a2, nefc: wp.array2d(dtype=wp.int32), friction_type: int,
             jac_in: a3, chol_in: a3, sensor_on: int, sx: a3, sy: a3, b0: f32, b1: f32, b2: f32, a1: f32, a2c: f32,
             noise_on: int, noise: a2, noise_std: wp.array(dtype=f32), f_raw_out: a2, f_ext_out: a2,
             reflex_on: int, reflex_wrench: a2, reflex_jv: a2, qd: a2, reflexed: wp.array(dtype=wp.bool),
             reflex_new: wp.array(dtype=wp.int32), hist: a3, fin: a2, twist: a2, clock: wp.array(dtype=f32),
             dt: f32, f_mean: a2):
        i = wp.tid()
        nv = cons.shape[1]
        # -- contact torques less the joints' friction-loss rows (MujocoWarpBackend.sense)
        if fric_rows != 0:
            for j in range(nv):
                cons[i, j] = cons_all[i, j]
            rows = wp.min(nefc[i, 0], efc_type.shape[1])
            for rw in range(rows):
                if efc_type[i, rw] == friction_type:
                    d = efc_id[i, rw]
                    if d >= 0 and d < nv:
                        cons[i, d] = cons[i, d] - efc_force[i, rw]
        # -- the raw contact wrench (J J^T)^-1 J tau_contact
        b = wp.spatial_vector()
        for k in range(6):
            acc = float(0.0)
            for j in range(7):
                acc += jac_in[i, k, j] * cons[i, j]
            b[k] = acc
        lmat = wp.spatial_matrix()
        for k in range(6):
            for j in range(6):
                lmat[k, j] = chol_in[i, k, j]
        f_raw = chol_solve(lmat, b)
        # -- the sensor model: second-order low-pass, then white noise (core._sense)
        f = wp.spatial_vector()
        for k in range(6):
            v = f_raw[k]
            if sensor_on != 0:
                v = lowpass(v, sx, sy, i, k, b0, b1, b2, a1, a2c)
            if noise_on != 0:
                v += noise[i, k] * noise_std[k]
            f[k] = v
            f_raw_out[i, k] = f_raw[k]
            f_ext_out[i, k] = v
            f_mean[i, k] = f_mean[i, k] + v
        # -- the reflex (core._reflex)
        reflex_new[i] = 0
        if reflex_on != 0:
            code = int(0)
            for k in range(6):
                if wp.abs(f[k]) > reflex_wrench[i, k]:
                    code = 1
            if code == 0:
                for j in range(7):
                    if wp.abs(qd[i, j]) > reflex_jv[i, j]:
                        code = 2
            if code != 0 and not reflexed[i]:
                reflex_new[i] = code
                reflexed[i] = True
        # -- the observation history (oldest first) and the clock
        h = hist.shape[0] - 1
        for s in range(h):
            for c in range(18):
                hist[s, i, c] = hist[s + 1, i, c]
        for k in range(6):
            hist[h, i, k] = f[k]
            hist[h, i, 6 + k] = fin[i, k]
            hist[h, i, 12 + k] = twist[i, k]
        clock[i] = clock[i] + dt

    _KERNELS["pre"], _KERNELS["post"] = pre, post
    return pre, post


class FusedStep:
    """The fused 1 kHz step of one :class:`~sidiff.sim.core.PegInHoleSim` on MuJoCo Warp.

    Args:
        sim: the sim; its backend must be MuJoCo Warp (float32, CUDA or Warp's CPU device).
        f_hold: the fixed (num_envs, 6) buffer the tick's F_ff is held in (the graphs' buffer).
    """

    def __init__(self, sim: "PegInHoleSim", f_hold: torch.Tensor) -> None:
        from sidiff.scene import quiet_warp  # noqa: PLC0415

        b = sim.backend
        if b.name != "warp":
            raise ValueError(f"fused=True needs the MuJoCo Warp backend, not {b.name!r}")
        wp = quiet_warp()
        self._wp = wp
        self.sim = sim
        self._pre, self._post = _kernels(wp)
        n, dev, dt = sim.num_envs, sim.device, sim.dtype
        self.device_name = str(dev) if dev.type == "cuda" else "cpu"
        self.f_hold = f_hold

        def z(*shape):
            return torch.zeros(*shape, dtype=dt, device=dev)

        # fixed contiguous signal buffers (every step writes them in place), holding the current values
        self.buffers = {f.name: getattr(sim.signals, f.name).clone(memory_format=torch.contiguous_format)
                        for f in dataclasses.fields(sim.signals)}
        sim.signals = type(sim.signals)(**self.buffers)
        self.jac = z(n, 6, 7)
        self.chol = z(n, 6, 6)
        self.noise = z(n, 6)
        self.bad_code = torch.zeros(n, dtype=torch.int32, device=dev)
        self.reflex_new = torch.zeros(n, dtype=torch.int32, device=dev)
        v = b.fused_views()
        kin = sim.kin
        ctl, rc, sf = sim.cfg.controller, sim.cfg.robot, sim.cfg.safety
        fr = sim._sigmoid_friction
        zero7 = z(7)
        fric = fr if fr is not None else (zero7, zero7, zero7, zero7)
        flt, sflt = sim.filter, sim.sensor_filter
        a = wp.from_torch
        offsets = wp.from_torch(kin._offsets.contiguous(), dtype=wp.mat44)
        axes = wp.from_torch(kin._axes.contiguous(), dtype=wp.vec3)
        tail = wp.mat44(*[float(x) for x in kin._tail.reshape(-1).tolist()])
        r_te = wp.mat33(*[float(x) for x in kin._r_te.reshape(-1).tolist()])
        sx = sflt._x if sflt is not None else z(2, n, 6)
        sy = sflt._y if sflt is not None else z(2, n, 6)
        sb = sflt.b if sflt is not None else (0.0, 0.0, 0.0)
        sa = sflt.a if sflt is not None else (0.0, 0.0)
        noise_std = sim._noise if sim._noise is not None else z(6)
        self._keep = (offsets, axes, zero7, sx, sy, noise_std)  # the arrays the launches point into
        self._pre_inputs = [
            a(v["q"]), a(v["qd"]), a(v["bias"]), a(v["start_q"]), float(sf.max_joint_velocity), a(sim.blown_up),
            a(self.bad_code),
            a(f_hold), a(flt._x), a(flt._y), *map(float, flt.b), *map(float, flt.a), a(self.buffers["f_ff"]),
            offsets, axes, tail, r_te,
            a(sim.p_des), a(sim.r_des), a(sim.stiffness), a(sim.damping), a(sim.q_home), a(sim.effort),
            float(ctl.nullspace_stiffness), float(ctl.nullspace_damping),
            int(fr is not None), *(a(t.contiguous()) for t in fric),
            float(rc.finger_kp), float(rc.finger_kd), float(rc.finger_opening), int(v["finger_bias_col"]),
            a(v["tau"]), a(self.buffers["command"]), a(self.buffers["error"]), a(self.buffers["tcp_pos"]),
            a(self.buffers["rot"]), a(self.jac), a(self.chol), a(self.buffers["twist"]), a(self.buffers["f_in"]),
        ]
        efc = v.get("efc")
        dummy_i = torch.zeros(n, 1, dtype=torch.int32, device=dev)
        dummy_f = z(n, 1)
        efc_type, efc_id, efc_force, nefc = efc if efc is not None else (dummy_i, dummy_i, dummy_f, dummy_i)
        self._keep += (dummy_i, dummy_f)
        self._post_inputs = [
            a(v["cons_all"]), a(v["cons"]), int(efc is not None), a(efc_type), a(efc_id), a(efc_force), a(nefc),
            int(v["friction_type"]),
            a(self.jac), a(self.chol), int(sflt is not None), a(sx), a(sy), *map(float, sb), *map(float, sa),
            int(sim._noise is not None), a(self.noise), a(noise_std), a(self.buffers["f_ext_raw"]),
            a(self.buffers["f_ext"]),
            int(sim._reflex_on), a(sim.reflex_wrench), a(sim.reflex_joint_velocity), a(v["qd"]), a(sim.reflexed),
            a(self.reflex_new), a(sim._history), a(self.buffers["f_in"]), a(self.buffers["twist"]), a(sim.time),
            float(sim.dt), a(sim.f_ext_mean),
        ]
        self._host = dev.type == "cpu"

    def pre(self) -> None:
        """Blow-up check, filter and controller: the joint torques of the step (before the physics)."""
        self._wp.launch(self._pre, dim=self.sim.num_envs, inputs=self._pre_inputs, device=self.device_name)
        if self._host:
            self._host_blowups()

    def post(self) -> None:
        """Sensing after the physics: contact wrench, sensor model, reflex, history, clock, tick mean."""
        sim = self.sim
        if sim._noise is not None:
            if sim._noise_gens is not None:  # the host's per-world streams (the torch step's draws)
                self.noise.copy_(sim._noise_sample(self.noise))
            else:
                self.noise.normal_()
        self._wp.launch(self._post, dim=sim.num_envs, inputs=self._post_inputs, device=self.device_name)
        if self._host and sim._reflex_on:
            self._host_reflexes()

    def step(self) -> None:
        """One 1 kHz step holding :attr:`f_hold`: ``pre``, the backend's physics, ``post``."""
        self.pre()
        self.sim.backend.physics()
        self.post()

    # -- host bookkeeping (Warp's CPU device): the events the torch step records --------------------------
    def _host_blowups(self) -> None:
        codes = self.bad_code.numpy()
        if not codes.any():
            return
        for i in codes.nonzero()[0].tolist():
            self.sim._record_blowup(i, finite=codes[i] != 1, stacklevel=6)

    def _host_reflexes(self) -> None:
        codes = self.reflex_new.numpy()
        if not codes.any():
            return
        sim = self.sim
        for i in codes.nonzero()[0].tolist():  # checked before the kernel advanced the clock
            sim._record_reflex(i, sim.signals.f_ext[i], force=codes[i] == 1, t=float(sim.time[i]) - sim.dt)
