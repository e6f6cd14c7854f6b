"""Every system-wide limit and default, in SI units, each with its unit in its name.

Below every layer (the device's profile checks take theirs from here too); the typed model
reads it as :mod:`brakebench.control.model.limits`.

A range is ``(lo, hi)``, both ends allowed unless its check says otherwise. A bench's own limits
may only be lower: a design's ``limits.wall_stiffness_max_n_per_m`` and a device profile's
``wall_stiffness_max_n_per_m`` lower :data:`WALL_STIFFNESS_MAX_N_PER_M`, and the bench's control
loop refuses anything stiffer (``ControlLoop.check_limits``). The service serves these at
``GET /api/limits`` (:func:`limits_doc`); the page takes its ranges from there.
"""

from __future__ import annotations

from typing import Any

# -- the scene: walls and shapes

#: the stiffest wall or shape [N/m] anything accepts: the default of a design's
#: ``limits.wall_stiffness_max_n_per_m`` and the top of every stiffness range (an experiment
#: document's, the API's, the page's)
WALL_STIFFNESS_MAX_N_PER_M = 1e8
STIFFNESS_RANGE_N_PER_M = (0.0, WALL_STIFFNESS_MAX_N_PER_M)  #: a bench's limit may be lower
DAMPING_RANGE_NS_PER_M = (0.0, 1e5)  #: a wall's or shape's damper
POSITION_RANGE_M = (-2.0, 2.0)  #: every point of a document, per coordinate
DIRECTION_RANGE = (-1e6, 1e6)  #: a normal's or direction's entries (any non-zero length)
RADIUS_RANGE_M = (1e-4, 1.0)  #: a circle's, an arc's, a hand circle's
BAND_RANGE_M = (0.0, 0.5)  #: a guide's half-width
ANGLE_RANGE_RAD = (-100.0, 100.0)  #: an arc's start and end
MAX_WALLS = 16
MAX_PRIMITIVES = 16  #: walls and shapes together, per scene
MAX_POLYGON_VERTICES = 16
MAX_PATH_POINTS = 16

# -- the operator's hand

SPEED_RANGE_M_PER_S = (0.0, 5.0)
FORCE_RANGE_N = (-500.0, 500.0)  #: a hand's press, a recorded hand force, per component
HAND_STIFFNESS_RANGE_N_PER_M = (0.0, 1e5)
HAND_DAMPING_RANGE_NS_PER_M = (0.0, 1e4)
HAND_STIFFNESS_DEFAULT_N_PER_M = 400.0
HAND_DAMPING_DEFAULT_NS_PER_M = 10.0
TURNS_RANGE = (-100.0, 100.0)  #: a hand circle's turns (< 0: clockwise)
MAX_SEGMENTS = 1000
MAX_RECORDED_SAMPLES = 1_000_000

# -- the rig's electrical and force limits

#: a device profile's ``force_max_n`` (the handle force above which the loop releases the
#: brakes and faults): in (0, hi]
FORCE_MAX_RANGE_N = (0.0, 1e5)
#: a reference force direction asked of the FME analysis (``POST /api/fme``), per component
FME_FORCE_RANGE_N = (-1e9, 1e9)
BRAKE_TORQUE_MAX_DEFAULT_NM = 2.0  #: a design's ``limits.brake_torque_max_nm``, per brake
BRAKE_CURRENT_MAX_DEFAULT_A = 2.0  #: a design's ``limits.brake_current_max_a``, per brake

# -- times and rates

DURATION_MAX_S = 24 * 3600.0  #: an experiment, a hand script, a recording: at most a day
DURATION_RANGE_S = (0.0, DURATION_MAX_S)
CONTROL_RATE_RANGE_HZ = (50.0, 5000.0)  #: an experiment's and a bench's control rate
CONTROL_RATE_DEFAULT_HZ = 1000.0
#: what the control loop itself runs at (a test or benchmark may go beyond a bench's range)
LOOP_RATE_RANGE_HZ = (10.0, 10000.0)
IDLE_RATE_MIN_HZ = 50.0  #: the loop's rate while idle or faulted: at least this, at most rate_hz
#: the emulator's internal plant step; None in a document or option: :func:`default_plant_step_s`
PLANT_STEP_RANGE_S = (1e-7, 1e-2)
PLANT_STEP_REALTIME_DEFAULT_S = 2.5e-4
PLANT_STEP_LOCKSTEP_DEFAULT_S = 1e-3
#: the rig's comms watchdog: longer would let the brakes stay on for that long after their
#: master stopped (a foreign client could hold them for a minute)
WATCHDOG_RANGE_MS = (5, 1000)
WATCHDOG_DEFAULT_MS = 50
LOCKSTEP_PERIOD_RANGE_US = (10, 1_000_000)  #: plant time one lockstep command advances

# -- names

NAME_MAX_CHARS = 200  #: an experiment's name
CLIENT_NAME_MAX_CHARS = 80  #: the control lock holder's name
SEED_RANGE = (0, 2**32)  #: an experiment's seed: lo <= seed < hi


def default_plant_step_s(mode: str) -> float:
    """The plant step [s] when none is given: 0.25 ms in realtime, 1 ms in lockstep (where
    the emulator splits each period into equal steps of at most this)."""
    return PLANT_STEP_REALTIME_DEFAULT_S if mode == "realtime" else PLANT_STEP_LOCKSTEP_DEFAULT_S


def plant_step_s(value: float | None, mode: str) -> float:
    """``value`` checked against :data:`PLANT_STEP_RANGE_S` (``ValueError`` naming
    ``plant_step_s``), or the mode's default for None: the one resolution of the plant step
    for the experiment parser's result, the bench's numerics and the emulator's options."""
    if value is None:
        return default_plant_step_s(mode)
    lo, hi = PLANT_STEP_RANGE_S
    if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
        raise ValueError(f"plant_step_s: must be in [{lo:g}, {hi:g}] s, got {value!r}")
    return float(value)


def limits_doc() -> dict[str, Any]:
    """The limits a client (the page) checks input against before sending it: ``GET
    /api/limits``. Ranges are ``[lo, hi]`` lists."""
    return {
        "wall_stiffness_max_n_per_m": WALL_STIFFNESS_MAX_N_PER_M,
        "stiffness_range_n_per_m": list(STIFFNESS_RANGE_N_PER_M),
        "damping_range_ns_per_m": list(DAMPING_RANGE_NS_PER_M),
        "position_range_m": list(POSITION_RANGE_M),
        "radius_range_m": list(RADIUS_RANGE_M),
        "band_range_m": list(BAND_RANGE_M),
        "max_primitives": MAX_PRIMITIVES,
        "max_polygon_vertices": MAX_POLYGON_VERTICES,
        "max_path_points": MAX_PATH_POINTS,
        "speed_range_m_per_s": list(SPEED_RANGE_M_PER_S),
        "force_range_n": list(FORCE_RANGE_N),
        "duration_max_s": DURATION_MAX_S,
        "control_rate_range_hz": list(CONTROL_RATE_RANGE_HZ),
        "plant_step_range_s": list(PLANT_STEP_RANGE_S),
        "watchdog_range_ms": list(WATCHDOG_RANGE_MS),
        "name_max_chars": NAME_MAX_CHARS,
        "client_name_max_chars": CLIENT_NAME_MAX_CHARS,
    }
