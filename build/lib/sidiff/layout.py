"""The data layout every layer shares: observation order, dimensions, mode ids, TensorDict key names and
the policy tick. The bottom of the house: this module imports nothing of sidiff, everything else imports
it instead of restating a number.

Observation (docs/frames.md): one *frame* is 18 values in the EE frame E about the TCP, SI units,

    [f_ext (3), m_ext (3), f_in (3), m_in (3), v (3), w (3)]

and the model input is two frames, ``[now (18), then (18)]``, "then" being ``history_steps`` (7) ms
earlier: 36 values. ``obs_index("v_z")`` is 14, ``obs_index("v_z", "then")`` is 32.
"""

from __future__ import annotations

__all__ = [
    "OBS_KEYS", "FRAME_DIM", "OBS_DIM", "ACT_DIM", "WRENCH_DIM", "ACTION_AXES",
    "SEARCH", "INSERTION", "MODES", "NUM_MODES", "mode_name",
    "obs_index", "obs_slice", "tick_seconds",
    "OBSERVATION", "ACTION", "MODE", "Z_DISP", "TIME", "SUCCESS", "OFFSET", "OUTCOME", "TRIAL",
    "WRENCH_EXT", "WRENCH_EXT_MEAN", "WRENCH_IN", "WRENCH_RES",
]

#: Names of the 18 values of one observation frame, in order.
OBS_KEYS: tuple[str, ...] = (
    "f_x_ext", "f_y_ext", "f_z_ext", "tau_x_ext", "tau_y_ext", "tau_z_ext",
    "f_x_in", "f_y_in", "f_z_in", "tau_x_in", "tau_y_in", "tau_z_in",
    "v_x", "v_y", "v_z", "w_x", "w_y", "w_z",
)
FRAME_DIM = len(OBS_KEYS)          # 18
OBS_DIM = 2 * FRAME_DIM            # 36: now, then
ACT_DIM = 6                        # F_ff: (f_x, f_y, f_z, m_x, m_y, m_z) [N, N m] in E
WRENCH_DIM = 6
#: Axis names of a wrench or an action, in order.
ACTION_AXES: tuple[str, ...] = ("x", "y", "z", "rx", "ry", "rz")

#: Mode tokens of the staged policy.
SEARCH, INSERTION = 0, 1
MODES: dict[str, int] = {"search": SEARCH, "insertion": INSERTION}
NUM_MODES = len(MODES)

# TensorDict keys of PegInHoleEnv, the teachers, the buffer and the policy (docs/env.md).
OBSERVATION = "observation"
ACTION = "action"
MODE = "mode"
Z_DISP = "z_disp"
TIME = "time"
SUCCESS = "success"
OFFSET = "offset"
OUTCOME = "outcome"
TRIAL = "trial"
WRENCH_EXT = "wrench_ext"
WRENCH_EXT_MEAN = "wrench_ext_mean"
WRENCH_IN = "wrench_in"
WRENCH_RES = "wrench_res"

_FRAMES = ("now", "then")


def mode_name(mode: int) -> str:
    """``"search"`` or ``"insertion"`` for a mode id."""
    for name, value in MODES.items():
        if value == mode:
            return name
    raise ValueError(f"unknown mode id {mode!r}; modes are {MODES}")


def obs_index(key: str, frame: str = "now") -> int:
    """Column of ``key`` (one of :data:`OBS_KEYS`) in the 36-D observation, in frame ``"now"`` or
    ``"then"``."""
    if key not in OBS_KEYS:
        raise KeyError(f"unknown observation key {key!r}; keys are {OBS_KEYS}")
    if frame not in _FRAMES:
        raise ValueError(f"frame must be one of {_FRAMES}, got {frame!r}")
    return OBS_KEYS.index(key) + (FRAME_DIM if frame == "then" else 0)


def obs_slice(group: str, frame: str = "now") -> slice:
    """Columns of a 3-vector group (``"f_ext"``, ``"m_ext"``, ``"f_in"``, ``"m_in"``, ``"v"``, ``"w"``) or a
    6-vector (``"wrench_ext"``, ``"wrench_in"``, ``"twist"``) in the 36-D observation."""
    starts = {"f_ext": 0, "m_ext": 3, "f_in": 6, "m_in": 9, "v": 12, "w": 15}
    sixes = {"wrench_ext": 0, "wrench_in": 6, "twist": 12}
    if frame not in _FRAMES:
        raise ValueError(f"frame must be one of {_FRAMES}, got {frame!r}")
    base = FRAME_DIM if frame == "then" else 0
    if group in starts:
        return slice(base + starts[group], base + starts[group] + 3)
    if group in sixes:
        return slice(base + sixes[group], base + sixes[group] + 6)
    raise KeyError(f"unknown observation group {group!r}; groups are {sorted(starts) + sorted(sixes)}")


def tick_seconds(dt: float, decimation: int) -> float:
    """Length of one policy tick [s]: ``decimation`` physics steps of ``dt`` seconds."""
    if not (dt > 0 and isinstance(decimation, int) and decimation >= 1):
        raise ValueError(f"a tick needs dt > 0 and an integer decimation >= 1, got dt={dt!r}, "
                         f"decimation={decimation!r}")
    return float(dt) * decimation
