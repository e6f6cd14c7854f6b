"""The loop's states, transition table, log columns and experiment book-keeping (pure).

Split out of :mod:`brakebench.control.loop` (which keeps the thread, the clock and the OS calls);
every state change of the loop is :func:`apply_transition` of an event.
"""

from __future__ import annotations

import enum
import math
import struct
import time
from dataclasses import dataclass, field

from brakebench.device.registers import FaultBits

from brakebench import jit

from .experiment import Experiment, Wall
from .fme import LABELS

#: the run's book-keeping, written once: the fused lockstep cycle runs the same kernel compiled
_acc = jit.interpreted("brakebench.control.kernels.account")
_account = _acc.account


class State(str, enum.Enum):  # noqa: UP042 -- StrEnum would change str()/format() output
    IDLE = "idle"
    ARMED = "armed"
    RUNNING = "running"
    STOPPING = "stopping"
    FAULTED = "faulted"


S = State
#: (state, event) → next state. ``fault`` and ``estop`` are accepted in every state (→ FAULTED).
TRANSITIONS: dict[tuple[State, str], State] = {
    (S.IDLE, "arm"): S.ARMED,
    (S.ARMED, "disarm"): S.IDLE,
    (S.IDLE, "start"): S.RUNNING,  # start arms first: the same checks as "arm"
    (S.ARMED, "start"): S.RUNNING,
    (S.RUNNING, "stop"): S.STOPPING,
    (S.RUNNING, "finish"): S.STOPPING,
    (S.RUNNING, "disarm"): S.STOPPING,
    (S.STOPPING, "released"): S.IDLE,
    (S.FAULTED, "reset"): S.IDLE,
}
ANY_STATE_EVENTS = ("fault", "estop")
#: states in which the brakes may carry current: the loop runs at the full rate
FAST_STATES = frozenset((S.ARMED, S.RUNNING, S.STOPPING))


def next_state(state: State, event: str) -> State | None:
    """The state ``event`` leads to from ``state`` (:data:`TRANSITIONS`), None if none."""
    if event in ANY_STATE_EVENTS:
        return S.FAULTED
    return TRANSITIONS.get((state, event))


class LoopRefused(RuntimeError):
    """A request the current state does not allow."""


class IllegalTransition(LoopRefused):
    """An event :data:`TRANSITIONS` has no move for in the current state."""


def apply_transition(state: State, event: str, fault: str | None = None) -> State:
    """The one check of a state change: the state ``event`` leads to from ``state``, or
    :class:`IllegalTransition` naming both (and ``fault``, the latched reason, if any). The loop
    changes its state only through this (``ControlLoop._go``); a refused request leaves the
    state as it was, an illegal internal event faults the loop (an internal error)."""
    nxt = next_state(state, event)
    if nxt is None:
        raise IllegalTransition(f"{event}: not allowed in state {state.value}"
                                + (f" (fault: {fault})" if fault else ""))
    return nxt


#: The full-rate log's columns, in row order: (name, unit, meaning). SI units; the name carries
#: the unit where there is one. docs/guide/logs.md lists the same
#: (tests/unit/test_log_dictionary.py).
LOG_DICTIONARY: tuple[tuple[str, str, str], ...] = (
    ("cycle", "", "loop cycle number"),
    ("t_s", "s", "plant time of the sample: the rig's clock (the emulator's plant time), "
     "unwrapped; in lockstep exactly one control period per row, in realtime the rig's clock "
     "when it answered, so its steps follow the host's timing (period_us) rounded to the "
     "plant step; not the host clock"),
    ("state", "code", "bench state (codes: state)"),
    *((f"theta_b{i}_rad", "rad", f"brake-shaft angle θB{i} (multi-turn)") for i in range(1, 5)),
    ("theta1_rad", "rad", "joint angle θ1 (absolute)"),
    ("theta2_rad", "rad", "joint angle θ2 (absolute)"),
    ("theta3_rad", "rad", "joint angle θ3 (relative to link 1)"),
    ("theta4_rad", "rad", "joint angle θ4 (relative to link 2)"),
    *((f"omega_b{i}_rad_per_s", "rad/s", f"estimated velocity of brake shaft {i}")
      for i in range(1, 5)),
    ("x_m", "m", "handle position x"),
    ("y_m", "m", "handle position y"),
    ("vx_m_per_s", "m/s", "handle velocity x"),
    ("vy_m_per_s", "m/s", "handle velocity y"),
    ("fhx_n", "N", "hand force F_h x (force sensor)"),
    ("fhy_n", "N", "hand force F_h y"),
    ("fdx_n", "N", "desired force F_d x (the scene: walls and shapes)"),
    ("fdy_n", "N", "desired force F_d y"),
    ("fdispx_n", "N", "displayed force F_disp x (what the brake torques produce at the handle)"),
    ("fdispy_n", "N", "displayed force F_disp y"),
    *((f"tau{i}_nm", "N·m", f"torque of brake {i} chosen by the controller (signed)")
      for i in range(1, 5)),
    *((f"i{i}_a", "A", f"current command of brake {i} (magnitude)") for i in range(1, 5)),
    ("gamma_rad", "rad", "approximation angle γ between F_d and F_disp (undefined: NULL in "
     "Parquet, NaN in Arrow and CSV)"),
    ("active", "bits", "active reference forces (codes: active)"),
    ("pfc", "0/1", "the hand force lies in the pseudo friction cone (codes: pfc)"),
    ("slip_bits", "bits", "slipping brakes (codes: slip_bits)"),
    ("mode", "code", "controller mode of the cycle (codes: mode)"),
    ("penetration_m", "m", "deepest penetration into any wall or shape (> 0 inside; a guide: "
     "beyond its band; 0 without any)"),
    ("lateness_us", "µs", "this cycle's wake-up lateness"),
    ("compute_us", "µs", "this cycle's compute time"),
    ("io_us", "µs", "this cycle's Modbus round trip"),
    ("period_us", "µs", "this cycle's host period: the bench host's monotonic clock from the "
     "previous cycle's wake-up to this one's"),
)
#: Columns of a full-rate log row, in order.
LOG_COLUMNS = tuple(name for name, _, _ in LOG_DICTIONARY)


def clock_note(mode: str) -> dict[str, str]:
    """What a log's ``meta.json`` says of its two clocks (``clock``), for the loop's mode."""
    host = ("the bench host's monotonic clock from the previous cycle's wake-up to this one's "
            "(the loop's period as the host measured it)")
    if mode == "lockstep":
        return {"t_s": "plant time: the lockstep emulator advances it by exactly one control "
                       "period per row, whatever the host does; deterministic",
                "period_us": host + "; lockstep runs as fast as the host allows, so it is "
                             "shorter than the control period and not deterministic"}
    return {"t_s": "the rig's clock when it answered this cycle's exchange (the emulator: its "
                   "plant time, caught up in plant steps to its own host's monotonic clock at "
                   "each request; a real rig: its sample clock), unwrapped. A row's step is the "
                   "time between two answers: about one control period, but it follows the "
                   "host's scheduling and the plant step, so single steps differ from it",
            "period_us": host}
#: the decision's mode code: the control kernel's codes (control/kernels/control.py ``MODES``),
#: then the modes only the Python cycle decides (a refused cycle, the stateful controllers)
MODE_CODES = {m: i for i, m in enumerate(
    (*jit.interpreted("brakebench.control.kernels.control").MODES, "singular", "blend",
     "pathfollow"))}
STATE_CODES = {s: i for i, s in enumerate(State)}
#: What the integer columns hold: code → meaning, or bit → meaning for bit sets. In the docs and
#: in every downloaded log's metadata (``codes``), so a log file explains itself.
LOG_CODES: dict[str, dict[str, str]] = {
    "state": {str(i): s.value for s, i in STATE_CODES.items()},
    "mode": {str(i): m for m, i in MODE_CODES.items()} | {"-1": "unknown"},
    "active": {f"bit {j}": LABELS[j] for j in range(8)},
    "slip_bits": {f"bit {i - 1}": f"brake {i} slips" for i in range(1, 5)},
    "pfc": {"0": "no", "1": "F_h in the pseudo friction cone"},
}


@dataclass(slots=True)
class ExperimentRun:
    """Book-keeping of the experiment in progress (mutable, loop thread only)."""

    experiment_id: str
    experiment: Experiment
    t0_s: float | None = None
    t_s: float = 0.0
    started_at: float = field(default_factory=time.time)
    #: the figures :func:`account` adds to (control/kernels/account.py: ``N_*``, ``A_*``); read
    #: them by name (``max_gamma_rad``, ``stuck_s``, ``cycles``, ...)
    counts: list = field(default_factory=lambda: [0] * _acc.N_N)
    figures: list = field(default_factory=lambda: [0.0] * _acc.N_A)
    overruns0: int = 0
    cycles0: int = 0
    log_path: str | None = None
    stop_status: str | None = None
    stop_reason: str = ""
    numerics: dict = field(default_factory=dict)  # knobs in force (metadata and summary)
    motion: tuple = ()  # the hand script's motion intervals (HandScript.motion_intervals)

    def __post_init__(self) -> None:
        if self.experiment.hand is not None:
            self.motion = self.experiment.hand.motion_intervals()

    cycles = property(lambda self: self.counts[_acc.N_CYCLES], doc="running cycles")
    #: jams (see account): how many, their time, and their time while the script moves
    stop_hits = property(lambda self: self.counts[_acc.N_STOP_HITS])
    #: the reference forces used, as a mask (bit j: LABELS[j])
    seen_bits = property(lambda self: self.counts[_acc.N_SEEN])
    max_gamma_rad = property(lambda self: self.figures[_acc.A_MAX_GAMMA])
    stuck_s = property(lambda self: self.figures[_acc.A_STUCK])
    #: stuck time counted only while the hand script moves its target (see account)
    stuck_moving_s = property(lambda self: self.figures[_acc.A_STUCK_MOVING])
    jammed_s = property(lambda self: self.figures[_acc.A_JAMMED])
    jammed_moving_s = property(lambda self: self.figures[_acc.A_JAMMED_MOVING])
    #: the jam condition's current stretch, and of it while moving
    jam_run_s = property(lambda self: self.figures[_acc.A_JAM_RUN])
    jam_run_moving_s = property(lambda self: self.figures[_acc.A_JAM_RUN_MOVING])
    max_penetration_m = property(lambda self: self.figures[_acc.A_MAX_PEN])
    distance_along_wall_m = property(lambda self: self.figures[_acc.A_DIST])
    last_tangent_pos = property(lambda self: self.figures[_acc.A_LAST_POS]
                                if self.figures[_acc.A_HAS_LAST] else None)


#: a jam (see control/kernels/account.py): the handle at rest while the hand pushes it at
#: least JAM_FORCE_N [N] with every brake current commanded zero, counted once it has lasted
#: JAM_MIN_S [s]
JAM_FORCE_N = _acc.JAM_FORCE_N
JAM_MIN_S = _acc.JAM_MIN_S
_NO_WALL = (0.0, 0.0)


def account(run: ExperimentRun, r, frame, dt: float, walls, p) -> None:
    """Add one running cycle to the experiment's summary figures (pure book-keeping: the
    kernel ``account`` of control/kernels/account.py, which the fused lockstep cycle runs
    compiled)."""
    d = r.decision
    if walls:  # the distance along the first wall
        w = walls[0]
        wall, pos, wp, wn = True, r.p_m, w.point_m, w.normal
    else:
        wall, pos, wp, wn = False, _NO_WALL, _NO_WALL, _NO_WALL
    _account(run.counts, run.figures, run.motion, run.t_s, dt, MODE_CODES.get(d.mode, -1),
             d.gamma_rad, d.pfc, d.active, r.max_penetration_m, r.v_m_per_s, frame.force_n,
             r.current_a, pos, wall, wp, wn, p.handle_speed_eps_m_per_s,
             p.hand_force_eps_n)


def log_row(cycle: int, frame, state_code: int, omega, r, current_a, timing) -> tuple:
    """One full-rate row in :data:`LOG_COLUMNS` order."""
    d = r.decision
    tb, om, cur, th = frame.theta_b_rad, omega, current_a, r.theta_rad
    sl = d.slip
    slip_bits = ((1 if sl[0] else 0) | (2 if sl[1] else 0) | (4 if sl[2] else 0)
                 | (8 if sl[3] else 0))
    return (
        cycle, frame.t_s, state_code, tb[0], tb[1], tb[2], tb[3], th[0], th[1], th[2], th[3],
        om[0], om[1], om[2], om[3], r.p_m[0], r.p_m[1], r.v_m_per_s[0], r.v_m_per_s[1],
        frame.force_n[0], frame.force_n[1], r.fd_n[0], r.fd_n[1], d.fx_n, d.fy_n,
        d.tau_nm[0], d.tau_nm[1], d.tau_nm[2], d.tau_nm[3],
        cur[0], cur[1], cur[2], cur[3], d.gamma_rad, d.active, int(d.pfc), slip_bits,
        MODE_CODES.get(d.mode, -1), r.max_penetration_m, timing[0], timing[1], timing[2],
        timing[3],
    )


#: one decimated telemetry frame in bytes, as unpacked: [0] seq; 34 doubles: [1] t_s, [2]
#: exp_t_s (NaN: no experiment), [3:5] p_m, [5:7] v, [7:11] theta, [11:15] theta_b, [15:17]
#: F_h, [17:19] F_d, [19:21] F_disp, [21] gamma, [22:26] current, [26] penetration, [27:31]
#: and [31:35] the rows of W; [35] active bits, [36] pfc, [37:41] slip, [41] mode code, [42]
#: state code, [43] W present, [44:48] signs
_TELEMETRY = struct.Struct("<q34dI?4?HB?4b")
_NO_W = ((math.nan,) * 4, (math.nan,) * 4)  #: the rows of W where the pose gave none
_STATE_OF_VALUE = {s.value: i for i, s in enumerate(State)}
_STATE_VALUES = tuple(s.value for s in State)


class TelemetryCodec:
    """What the loop keeps of one decimated telemetry frame: its numbers packed into one
    ``bytes``, an object the garbage collector never tracks.

    Thousands of these sit in the loop's buffer. As tuples (even of numbers only, which the
    collector stops tracking after its first pass over them) every new frame would count
    towards the collector's young-generation threshold until the buffer is full, ~50 s at
    100 Hz, and the loop thread would run a young collection about every 0.5 s, inside a
    cycle. :meth:`unpack` expands one (on the request thread). Modes beyond
    :data:`MODE_CODES` get codes as they first appear."""

    def __init__(self) -> None:
        self._codes: dict[str, int] = dict(MODE_CODES)
        self._modes: list[str] = [""] * (max(MODE_CODES.values()) + 1)
        for m, i in MODE_CODES.items():
            self._modes[i] = m

    def _mode_code(self, mode: str) -> int:
        code = self._codes.get(mode)
        if code is None:
            if len(self._modes) >= 0xFFFF:
                raise ValueError(f"more than {0xFFFF} distinct controller modes")
            code = len(self._modes)
            self._modes.append(mode)  # before the code is published: a reader finds its name
            self._codes[mode] = code
        return code

    def pack(self, seq: int, frame, r, current_a, state: str, exp_t_s: float | None) -> bytes:
        d = r.decision
        w = r.w_rows
        w0, w1 = w if w is not None else _NO_W
        return _TELEMETRY.pack(
            seq, frame.t_s, math.nan if exp_t_s is None else exp_t_s, *r.p_m, *r.v_m_per_s,
            *r.theta_rad, *frame.theta_b_rad, *frame.force_n, *r.fd_n, d.fx_n, d.fy_n,
            d.gamma_rad, *current_a, r.max_penetration_m, *w0, *w1, d.active, d.pfc, *d.slip,
            self._mode_code(d.mode), _STATE_OF_VALUE[state], w is not None, *d.signs)

    @staticmethod
    def seq(rec: bytes) -> int:
        return _TELEMETRY.unpack_from(rec)[0]

    def unpack(self, rec: bytes) -> dict:
        """One decimated telemetry frame (the BenchClient.telemetry contract)."""
        v = _TELEMETRY.unpack(rec)
        exp_t_s, gamma, active = v[2], v[21], v[35]
        return {
            "seq": v[0],
            "t_s": v[1],
            "exp_t_s": None if math.isnan(exp_t_s) else exp_t_s,
            "p_m": list(v[3:5]),
            "v_m_per_s": list(v[5:7]),
            "theta_rad": list(v[7:11]),  # joint angles Φ (what the page draws)
            "theta_b_rad": list(v[11:15]),  # brake-shaft angles
            "F_h": list(v[15:17]),
            "F_d": list(v[17:19]),
            "F_disp": list(v[19:21]),
            "gamma_deg": None if math.isnan(gamma) else math.degrees(gamma),
            "active": [LABELS[j] for j in range(8) if active >> j & 1],
            "pfc": v[36],
            "slip": list(v[37:41]),
            "mode": self._modes[v[41]],
            "current_a": list(v[22:26]),
            "penetration_m": v[26],
            "state": _STATE_VALUES[v[42]],
            # the passive FME of this instant: +W_i's direction per brake and the sign Eq. (1)
            # allows (+1/−1; 0 = either); the available reference forces are s_i W_i
            "ref_dir_rad": ([math.atan2(v[31 + i], v[27 + i]) for i in range(4)] if v[43]
                            else None),
            "allowed_sign": list(v[44:48]),
        }


def telemetry_frame(seq: int, frame, r, current_a, state: str, exp_t_s) -> dict:
    """One frame through :class:`TelemetryCodec`, packed and expanded."""
    c = TelemetryCodec()
    return c.unpack(c.pack(seq, frame, r, current_a, state, exp_t_s))


def fault_names(bits: int) -> str:
    names = [f.name for f in FaultBits if f.value & bits]
    return "|".join(n for n in names if n) or "unknown"


def wall_to_dict(w: Wall) -> dict:
    return w.to_doc()  # the one document form of a wall (control/model/scene.py)
