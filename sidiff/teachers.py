"""Rule-based teachers as batched TensorDict policies over ``PegInHoleEnv``'s output.

- :class:`SearchTeacher`: the randomized spiral search of paper Algorithm 1 (Teacher-R) or its fixed
  footnote parameters (Teacher-D).
- :class:`InsertionTeacher`: the 1kHz-BT wiggle insertion (paper Sec. III-D, Eq. 10-11).
- :class:`StagedPolicy`: the search policy in mode 0 and an insertion policy in mode 1.

A teacher keeps per-world state and re-initialises a world when it sees the start of a trial
(``time`` below half a tick) or, for the insertion teacher, the start of the insertion stage. Signs
follow docs/frames.md: F_ff,z < 0 presses, the measured f_ext,z > 0 when pressing.

The tick: a teacher's ``tick_dt`` must be the env's (``env.tick_dt``; the policy registry,
:mod:`sidiff.policies`, passes it). Left ``None`` it is the scene config's ``decimation x dt``; the first
two ticks a teacher sees are checked against it, and a mismatch (an env stepping at another decimation)
raises instead of running Algorithm 1 at a fraction of its calibrated loop rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from sidiff import layout as L
from sidiff.config import TaskConfig, load_scene_config, load_task_config

__all__ = ["SearchParams", "SearchTeacher", "InsertionTeacher", "StagedPolicy", "PushDown", "TEACHER_D",
           "SEARCH_LOOP_RATE", "trial_params_of"]

#: Rate of Algorithm 1's control loop [Hz]: how often theta advances by d_theta. The paper does not
#: give it; 500 Hz is the calibrated value (docs/results.md).
SEARCH_LOOP_RATE = 500.0


@dataclass(frozen=True)
class SearchParams:
    """Parameters of Algorithm 1 for one world (Teacher-D's footnote values by default; the footnote's
    c = 7.0 is read as -7.0: in sidiff's signs F_ff,z < 0 presses, docs/frames.md)."""

    p_s: int = 1
    d_x: int = 1
    d_y: int = 1
    a: float = -0.15
    b: float = -0.15
    c: float = -7.0
    theta: float = -50.0
    d_theta: float = -5.5e-3


TEACHER_D = SearchParams()

_V_Z = L.obs_index("v_z")  # the insertion speed's column in the observation

_F64 = torch.float64


def _default_tick(tick_dt: float | None) -> float:
    """``tick_dt`` [s], or the shipped scene's ``decimation x dt`` when ``None``."""
    if tick_dt is None:
        return load_scene_config().controller.tick
    if (isinstance(tick_dt, bool) or not isinstance(tick_dt, (int, float))
            or not (math.isfinite(tick_dt) and tick_dt > 0)):
        raise ValueError(f"tick_dt must be a positive number of seconds, got {tick_dt!r}")
    return float(tick_dt)


class _TickCheck:
    """Checks, once, that the ``time`` a teacher sees advances by its ``tick_dt`` per call (one host sync)."""

    def __init__(self, owner: str, tick_dt: float) -> None:
        self.owner, self.tick_dt = owner, tick_dt
        self.prev: torch.Tensor | None = None
        self.done = False

    def __call__(self, time: torch.Tensor) -> None:
        if self.done:
            return
        if self.prev is not None and self.prev.shape == time.shape:
            dt = time - self.prev
            moved = dt > 0
            if bool(moved.any()):
                self.done = True
                seen = float(dt[moved].median())
                if abs(seen - self.tick_dt) > 1e-3 * self.tick_dt + 1e-6:
                    raise ValueError(f"{self.owner} was built for a tick of {self.tick_dt * 1e3:g} ms but its "
                                     f"observations advance by {seen * 1e3:.4g} ms per call: build it with "
                                     "tick_dt=env.tick_dt (or through sidiff.policies.make_policy)")
        self.prev = time.clone()


def _follow(module: TensorDictModuleBase, names: tuple[str, ...], device: torch.device) -> None:
    """Move the per-world state tensors ``names`` of ``module`` to ``device`` (the env's), once: a
    teacher built on the CPU then runs beside a CUDA env without a host round trip per tick."""
    if getattr(module, names[0]).device != device:
        for name in names:
            setattr(module, name, getattr(module, name).to(device))


class SearchTeacher(TensorDictModuleBase):
    """Algorithm 1, batched: in_keys ``wrench_ext_mean`` (the f_ext,z reading, averaged over the tick),
    ``z_disp``, ``time``; out_key ``action``.

    Args:
        num_envs: worlds.
        randomized: Teacher-R (every world draws its parameters at reset, exactly as Algorithm 1)
            or Teacher-D (``params`` for every world).
        loop_rate: rate of Algorithm 1's control loop [Hz]; theta advances by d_theta and f_z by at
            most d_f_z per iteration, ``loop_rate * tick_dt`` iterations per policy tick (an integer).
            The paper does not give it; the default is the calibrated :data:`SEARCH_LOOP_RATE`.
        tick_dt: policy tick [s] (the env's ``tick_dt``; ``None``: the scene config's), for the hold and
            the loop rate.
        task: the task config (default ``envs/task.toml``): ``z_max`` defaults to its ``switch_depth``,
            ``hold`` to its ``search_hold``.
        z_max: stop depth [m]. hold: time the last F_ff is held after z >= z_max [s].
        d_f_z: f_z increment per iteration [N] (2e-3). dead_band: [N] (0.05).
        seed: RNG seed of Teacher-R's draws.
    """

    in_keys = ["wrench_ext_mean", "z_disp", "time"]
    out_keys = ["action"]

    def __init__(self, num_envs: int, *, randomized: bool = True, params: SearchParams = TEACHER_D,
                 loop_rate: float = SEARCH_LOOP_RATE, tick_dt: float | None = None,
                 task: TaskConfig | None = None, z_max: float | None = None, hold: float | None = None,
                 d_f_z: float = 2.0e-3, dead_band: float = 0.05, seed: int = 0) -> None:
        super().__init__()
        task = task or load_task_config()
        tick_dt = _default_tick(tick_dt)
        z_max = task.switch_depth if z_max is None else z_max
        hold = task.search_hold if hold is None else hold
        per_tick = float(loop_rate) * float(tick_dt)
        if not (math.isfinite(per_tick) and per_tick >= 1.0 - 1e-9 and abs(per_tick - round(per_tick)) < 1e-6):
            raise ValueError(f"loop_rate {loop_rate!r} Hz x tick_dt {tick_dt!r} s must be a whole number >= 1 "
                             f"of iterations per tick, got {per_tick!r}")
        self.num_envs = num_envs
        self.randomized = randomized
        self.params = params
        self.loop_rate = float(loop_rate)
        self.iterations_per_tick = int(round(per_tick))
        self.tick_dt = float(tick_dt)
        self.z_max = float(z_max)
        self.hold = float(hold)
        self.d_f_z = float(d_f_z)
        self.dead_band = float(dead_band)
        self._tick_check = _TickCheck("SearchTeacher", self.tick_dt)
        self.seed = int(seed)
        self._gen = torch.Generator().manual_seed(seed)
        n = num_envs
        z = lambda: torch.zeros(n, dtype=_F64)  # noqa: E731
        self.p_s, self.d_x, self.d_y = z(), z(), z()
        self.a, self.b, self.c, self.theta, self.d_theta, self.f_z = z(), z(), z(), z(), z(), z()
        self.theta0 = z()  # theta at the trial's start (the draw; theta itself runs)
        self.stopped = torch.zeros(n, dtype=torch.bool)
        self.stop_time = z()
        self.last = torch.zeros(n, 6, dtype=_F64)
        self.reset()

    _STATE = ("p_s", "d_x", "d_y", "a", "b", "c", "theta", "theta0", "d_theta", "f_z", "stopped", "stop_time",
              "last")

    #: Names of :meth:`trial_params`' entries: Algorithm 1's draws (``theta`` is the start value).
    PARAM_NAMES = ("p_s", "d_x", "d_y", "a", "b", "c", "theta", "d_theta")

    def draw(self, n: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Parameters for ``n`` worlds: Algorithm 1's distributions (Teacher-R, from ``generator``, default the
        teacher's own) or ``params``."""
        if not self.randomized:
            p = self.params
            return {k: torch.full((n,), float(getattr(p, k)), dtype=_F64)
                    for k in ("p_s", "d_x", "d_y", "a", "b", "c", "theta", "d_theta")}
        g = self._gen if generator is None else generator

        def sign():
            return torch.randint(0, 2, (n,), generator=g).to(_F64) * 2.0 - 1.0

        def uni(lo, hi):
            return lo + (hi - lo) * torch.rand(n, generator=g, dtype=_F64)

        return {"p_s": sign(), "d_x": sign(), "d_y": sign(), "a": uni(-0.2, -0.1), "b": uni(-0.2, -0.1),
                "c": uni(-10.0, -5.0), "theta": uni(-60.0, -40.0), "d_theta": uni(-5.0e-2, -1.0e-2)}

    def draw_trials(self, ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """Teacher-R's parameters for the trials ``ids`` (k,), each from its own generator seeded by
        ``(seed, id)``: a trial draws the same whichever world runs it and whenever (collection resumes)."""
        draws = [self.draw(1, torch.Generator().manual_seed(self.seed * 1_000_003 + int(k))) for k in ids.tolist()]
        return {key: torch.cat([d[key] for d in draws]) for key in draws[0]}

    def reset(self, mask: torch.Tensor | None = None, params: dict[str, torch.Tensor] | None = None) -> None:
        """Initialise the worlds in ``mask`` (default all) with fresh (or the given) parameters."""
        dev = self.theta.device
        mask = torch.ones(self.num_envs, dtype=torch.bool, device=dev) if mask is None else mask.reshape(-1).bool()
        k = int(mask.sum())
        if k == 0:
            return
        p = params if params is not None else self.draw(k)
        for name, val in p.items():
            getattr(self, name)[mask] = torch.as_tensor(val, dtype=_F64).to(dev).reshape(-1).expand(k)
        self.f_z[mask] = self.c[mask]
        self.theta0[mask] = self.theta[mask]
        self.stopped[mask] = False
        self.stop_time[mask] = 0.0
        self.last[mask] = 0.0

    def trial_params(self) -> dict[str, torch.Tensor]:
        """The parameters every world's current trial drew (Teacher-R) or was given (Teacher-D): a dict of
        :data:`PARAM_NAMES` -> (num_envs,) float64 on the CPU; ``theta`` is its value at the trial's start."""
        return {k: (self.theta0 if k == "theta" else getattr(self, k)).detach().to("cpu", copy=True)
                for k in self.PARAM_NAMES}

    def iterate(self, f_ext_z: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """One control-loop iteration of Algorithm 1 for the worlds in ``active`` (n,) bool, with the
        measured external force ``f_ext_z`` (n,) [N]. Returns F_ff (n, 6) and updates the state."""
        th = self.theta
        r = self.a + self.b * th
        s, c = torch.sin(th), torch.cos(th)
        pat1 = self.p_s > 0
        fx = torch.where(pat1, self.d_x * r * s, self.d_x * r * c)
        fy = torch.where(pat1, self.d_y * r * c, self.d_y * r * s)
        up = f_ext_z > -self.c + self.dead_band
        down = f_ext_z < -self.c - self.dead_band
        f_z = self.f_z + self.d_f_z * up.to(_F64) - self.d_f_z * down.to(_F64)
        self.f_z = torch.where(active, f_z, self.f_z)
        f = torch.zeros(self.num_envs, 6, dtype=_F64, device=th.device)
        f[:, 0], f[:, 1], f[:, 2] = fx, fy, self.f_z
        self.last = torch.where(active[:, None], f, self.last)
        self.theta = torch.where(active, th + self.d_theta, th)
        return self.last

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        time = td["time"].reshape(-1).to(_F64)
        _follow(self, self._STATE, time.device)
        self._tick_check(time)
        starting = time < 0.5 * self.tick_dt
        if bool(starting.any()):
            trial = td.get(L.TRIAL, None)
            ids = None if trial is None else trial.reshape(-1)[starting].cpu()
            if self.randomized and ids is not None and bool((ids >= 0).all()):
                self.reset(starting, self.draw_trials(ids))   # per-trial draws (the env numbers its trials)
            else:
                self.reset(starting)
        z = td["z_disp"].reshape(-1).to(_F64)
        newly = ~self.stopped & (z >= self.z_max)
        self.stop_time = torch.where(newly, time, self.stop_time)
        self.stopped = self.stopped | newly
        f_ext_z = td[L.WRENCH_EXT_MEAN][..., 2].reshape(-1).to(_F64)
        for _ in range(self.iterations_per_tick):
            self.iterate(f_ext_z, ~self.stopped)
        td.set("action", self.last.to(torch.float32))
        return td

    def holding_done(self, time: torch.Tensor) -> torch.Tensor:
        """(n,) bool: worlds whose 0.25 s hold after the stop has passed."""
        return self.stopped & (time.reshape(-1).to(_F64) - self.stop_time >= self.hold - 1e-9)


class InsertionTeacher(TensorDictModuleBase):
    """1kHz-BT wiggle insertion: in_keys ``wrench_res``, ``observation`` (for v_z), ``mode``, ``time``.

    From the start of the insertion stage the teacher pushes with ``push`` N and watches the
    residual force f_res,z (F_in - F_ext of the paper; F_in + F_ext in sidiff's signs). At the first
    local maximum of |f_res,z| it records the insertion speed |v_z| as the not-stuck reference. From
    then on, whenever |v_z| < ``stuck_ratio`` x reference, the peg is stuck and
    F_ff,j = A_j sin(2 pi f_j t + phi_j) is applied on x, y, rx, ry, rz (t since insertion start).
    The env moves the desired pose 1.7 cm down at the stage switch.

    Args (6-vectors over x, y, z, rx, ry, rz; z entries unused): amplitudes [N, N m], frequencies [Hz],
    phases [rad]; push [N]; stuck_ratio; tick_dt [s] (the env's ``tick_dt``; ``None``: the scene config's).
    """

    in_keys = ["wrench_res", "observation", "mode", "time"]
    out_keys = ["action"]

    def __init__(self, num_envs: int, *, amplitudes=(1.5, 2.4, 0.0, 2.6, 2.6, 2.6),
                 frequencies=(1.2, 1.2, 0.0, 1.2, 1.2, 1.2),
                 phases=(0.0, math.pi / 2, math.pi / 2, math.pi / 2, 0.0, 0.0),
                 push: float = 8.0, stuck_ratio: float = 1.0, tick_dt: float | None = None) -> None:
        super().__init__()
        self.num_envs = num_envs
        self.amp = torch.tensor(amplitudes, dtype=_F64)
        self.freq = torch.tensor(frequencies, dtype=_F64)
        self.phase = torch.tensor(phases, dtype=_F64)
        if self.amp.shape != (6,) or self.freq.shape != (6,) or self.phase.shape != (6,):
            raise ValueError("amplitudes, frequencies and phases need 6 values each (x, y, z, rx, ry, rz)")
        self.amp[2] = 0.0
        self.push = float(push)
        self.stuck_ratio = float(stuck_ratio)
        self.tick_dt = _default_tick(tick_dt)
        self._tick_check = _TickCheck("InsertionTeacher", self.tick_dt)
        n = num_envs
        self.active = torch.zeros(n, dtype=torch.bool)
        self.t0 = torch.zeros(n, dtype=_F64)
        self.peak = torch.zeros(n, dtype=_F64)
        self.ref_speed = torch.full((n,), float("nan"), dtype=_F64)
        self.prev_speed = torch.zeros(n, dtype=_F64)

    _STATE = ("active", "t0", "peak", "ref_speed", "prev_speed", "amp", "freq", "phase")

    def reset(self, mask: torch.Tensor | None = None) -> None:
        dev = self.active.device
        mask = torch.ones(self.num_envs, dtype=torch.bool, device=dev) if mask is None else mask.reshape(-1).bool()
        self.active[mask] = False

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        time = td["time"].reshape(-1).to(_F64)
        _follow(self, self._STATE, time.device)
        self._tick_check(time)
        self.reset(time < 0.5 * self.tick_dt)
        ins = td["mode"].reshape(-1) == L.INSERTION
        start = ins & ~self.active
        self.t0 = torch.where(start, time, self.t0)
        self.peak = torch.where(start, 0.0, self.peak)
        self.ref_speed = torch.where(start, float("nan"), self.ref_speed)
        self.active = self.active | start
        f_res = td["wrench_res"][..., 2].reshape(-1).to(_F64).abs()
        speed = td[L.OBSERVATION][..., _V_Z].reshape(-1).to(_F64).abs()
        no_ref = torch.isnan(self.ref_speed)
        past_peak = no_ref & (f_res < self.peak) & (self.peak > 0)
        self.ref_speed = torch.where(past_peak & self.active, self.prev_speed, self.ref_speed)
        self.peak = torch.where(no_ref, torch.maximum(self.peak, f_res), self.peak)
        self.prev_speed = speed
        stuck = ~torch.isnan(self.ref_speed) & (speed < self.stuck_ratio * self.ref_speed)
        t = time - self.t0
        wiggle = self.amp * torch.sin(2 * math.pi * self.freq * t[:, None] + self.phase)
        f = torch.where(stuck[:, None], wiggle, torch.zeros_like(wiggle))
        f[:, 2] = -self.push
        td.set("action", f.to(td["wrench_res"].dtype))
        return td


class StagedPolicy(TensorDictModuleBase):
    """``search`` in mode 0, ``insertion`` in mode 1, following the env's ``mode`` key. Both see every
    tick so that their per-world state follows the trial."""

    def __init__(self, search: TensorDictModuleBase, insertion: TensorDictModuleBase) -> None:
        super().__init__()
        self.search = search
        self.insertion = insertion
        self.in_keys = sorted(set(search.in_keys) | set(insertion.in_keys) | {"mode"})
        self.out_keys = ["action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        a_search = self.search(td.copy())["action"]
        a_ins = self.insertion(td.copy())["action"]
        mode = td["mode"].reshape(-1, 1)
        td.set("action", torch.where(mode == L.SEARCH, a_search, a_ins))
        return td

    def trial_params(self) -> dict[str, torch.Tensor] | None:
        """The search half's per-world draws (:meth:`SearchTeacher.trial_params`), if it has any."""
        return trial_params_of(self.search)


def trial_params_of(policy) -> dict[str, torch.Tensor] | None:
    """``policy.trial_params()`` (its per-world draws for the current trials) if it has one, else ``None``."""
    fn = getattr(policy, "trial_params", None)
    return fn() if callable(fn) else None


class PushDown(TensorDictModuleBase):
    """The no-search, no-wiggle baseline of the calibration (docs/results.md): a constant F_ff of
    ``force`` [N] along -z_E (into the hole), whatever the observation. With ``yaw_amplitude`` A [N m] > 0
    it adds a yaw wiggle about z_E, m_z = A sin(2 pi f t) with f = ``yaw_frequency`` [Hz] and t the trial's
    time (the probe of how much torque a turned hole needs: ``recipes/probe_insertion.py yaw``). in_keys
    ``time``; out_key ``action`` (num_envs, 6)."""

    in_keys = ["time"]
    out_keys = ["action"]

    def __init__(self, num_envs: int, force: float = 7.0, yaw_amplitude: float = 0.0,
                 yaw_frequency: float = 1.2) -> None:
        super().__init__()
        if not (math.isfinite(force) and force > 0):
            raise ValueError(f"force must be a positive number [N], got {force!r}")
        if not (math.isfinite(yaw_amplitude) and yaw_amplitude >= 0):
            raise ValueError(f"yaw_amplitude must be a finite number >= 0 [N m], got {yaw_amplitude!r}")
        if not (math.isfinite(yaw_frequency) and yaw_frequency > 0):
            raise ValueError(f"yaw_frequency must be a positive number [Hz], got {yaw_frequency!r}")
        self.num_envs = num_envs
        self.force = float(force)
        self.yaw_amplitude, self.yaw_frequency = float(yaw_amplitude), float(yaw_frequency)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        t = td["time"]
        act = torch.zeros(n, 6, dtype=torch.float32, device=t.device)
        act[:, 2] = -self.force
        if self.yaw_amplitude > 0:
            phase = (2.0 * math.pi * self.yaw_frequency) * t.reshape(n).to(torch.float32)
            act[:, 5] = self.yaw_amplitude * torch.sin(phase)
        td.set("action", act)
        return td
