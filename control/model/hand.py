"""The operator in an experiment: a scripted hand and its segments, or a hand recorded from a log.

The ``hand`` object of the experiment document (:mod:`brakebench.control.experiment`)::

    {"start_m": [0.28, 0.12], "stiffness_n_per_m": 400.0, "damping_ns_per_m": 10.0,
     "segments": [{"kind": "hold", "duration_s": 0.5},
                  {"kind": "line", "to_m": [0.31, 0.12], "speed_m_per_s": 0.05},
                  {"kind": "follow_wall", "direction": [0.0, -1.0], "speed_m_per_s": 0.05,
                   "duration_s": 3.0, "press_n": [8.0, 0.0]},
                  {"kind": "circle", "center_m": [0.4, 0.0], "radius_m": 0.03,
                   "speed_m_per_s": 0.05, "turns": 1.0}]}

or ``{"kind": "recorded_force" | "recorded_target", "t_s": [...], ...}``
(:class:`RecordedHand`). Every segment may carry ``press_n`` (a constant pressing force added to
the impedance pull, newtons, [Fx, Fy]). ``follow_wall`` moves the hand target along
``direction`` while pressing. A script lasts at most a day (:func:`check_script_duration`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..errors import ExperimentError
from ..guide import length_m, point_at
from .enums import HAND_KINDS, SEGMENT_KINDS
from .limits import (
    DIRECTION_RANGE,
    DURATION_RANGE_S,
    FORCE_RANGE_N,
    HAND_DAMPING_DEFAULT_NS_PER_M,
    HAND_DAMPING_RANGE_NS_PER_M,
    HAND_STIFFNESS_DEFAULT_N_PER_M,
    HAND_STIFFNESS_RANGE_N_PER_M,
    MAX_RECORDED_SAMPLES,
    MAX_SEGMENTS,
    POSITION_RANGE_M,
    RADIUS_RANGE_M,
    SPEED_RANGE_M_PER_S,
    TURNS_RANGE,
)
from .path import parse_path
from .validators import num, only, pairs, vec


@dataclass(frozen=True, slots=True)
class Segment:
    kind: str
    duration_s: float | None = None
    to_m: tuple[float, float] | None = None
    center_m: tuple[float, float] | None = None
    radius_m: float | None = None
    turns: float | None = None
    direction: tuple[float, float] | None = None
    speed_m_per_s: float | None = None
    press_n: tuple[float, float] = (0.0, 0.0)
    path: Any = None  #: follow_path: a control.guide Polyline or Arc
    press_in_n: float = 0.0  #: circle: press toward the centre (< 0: outward) [N]
    press_left_n: float = 0.0  #: follow_path: press to the left of the direction of travel [N]

    def length_m(self) -> float:
        """Distance the target runs in a circle or follow_path segment."""
        if self.kind == "circle":
            return abs(self.turns) * 2 * math.pi * self.radius_m
        return length_m(self.path)


def parse_segment(d: Any, path: str) -> Segment:
    d = only(d, {"kind", "duration_s", "to_m", "center_m", "radius_m", "turns", "direction",
                  "speed_m_per_s", "press_n", "press_in_n", "press_left_n", "path"}, path)
    kind = d.get("kind")
    if kind not in SEGMENT_KINDS:
        raise ExperimentError(f"{path}kind", f"must be one of {list(SEGMENT_KINDS)}, got {kind!r}")
    press = vec(d, "press_n", path, *FORCE_RANGE_N, "N", default=(0.0, 0.0))
    if kind == "hold":
        return Segment(kind, duration_s=num(d, "duration_s", path, *DURATION_RANGE_S, "s"),
                       press_n=press)
    if kind == "line":
        speed = num(d, "speed_m_per_s", path, *SPEED_RANGE_M_PER_S, "m/s")
        if speed <= 0:
            raise ExperimentError(f"{path}speed_m_per_s", "must be > 0 m/s for a line")
        return Segment(kind, to_m=vec(d, "to_m", path, *POSITION_RANGE_M, "m"),
                       speed_m_per_s=speed, press_n=press)
    if kind == "circle":
        speed = num(d, "speed_m_per_s", path, *SPEED_RANGE_M_PER_S, "m/s")
        if speed <= 0:
            raise ExperimentError(f"{path}speed_m_per_s", "must be > 0 m/s for a circle")
        r = num(d, "radius_m", path, *RADIUS_RANGE_M, "m")
        return Segment(kind, center_m=vec(d, "center_m", path, *POSITION_RANGE_M, "m"), radius_m=r,
                       turns=num(d, "turns", path, *TURNS_RANGE, "", default=1.0),
                       speed_m_per_s=speed, press_n=press,
                       press_in_n=num(d, "press_in_n", path, *FORCE_RANGE_N, "N", default=0.0))
    if kind == "follow_path":
        speed = num(d, "speed_m_per_s", path, *SPEED_RANGE_M_PER_S, "m/s")
        if speed <= 0:
            raise ExperimentError(f"{path}speed_m_per_s", "must be > 0 m/s for follow_path")
        if "path" not in d:
            raise ExperimentError(f"{path}path", 'missing; need {"kind": "polyline" | "arc", ...}')
        return Segment(kind, path=parse_path(d["path"], f"{path}path."), speed_m_per_s=speed,
                       press_n=press,
                       press_left_n=num(d, "press_left_n", path, *FORCE_RANGE_N, "N",
                                         default=0.0))
    # follow_wall: move along `direction` at `speed` for `duration_s`, pressing with press_n
    direction = vec(d, "direction", path, *DIRECTION_RANGE, "", nonzero=True)
    norm = math.hypot(*direction)
    return Segment(kind, direction=(direction[0] / norm, direction[1] / norm),
                   speed_m_per_s=num(d, "speed_m_per_s", path, *SPEED_RANGE_M_PER_S, "m/s"),
                   duration_s=num(d, "duration_s", path, *DURATION_RANGE_S, "s"), press_n=press)



@dataclass(frozen=True, slots=True)
class HandScript:
    """The scripted operator: an impedance pulling the handle toward a moving target."""

    start_m: tuple[float, float]
    stiffness_n_per_m: float = HAND_STIFFNESS_DEFAULT_N_PER_M
    damping_ns_per_m: float = HAND_DAMPING_DEFAULT_NS_PER_M
    segments: tuple[Segment, ...] = ()

    @property
    def duration_s(self) -> float:
        """Total scripted time (lines and circles take length/speed)."""
        t = 0.0
        pos = self.start_m
        for s in self.segments:
            if s.kind == "line":
                t += math.dist(pos, s.to_m) / s.speed_m_per_s
                pos = s.to_m
            elif s.kind == "circle":
                t += s.length_m() / s.speed_m_per_s
            elif s.kind == "follow_path":
                t += s.length_m() / s.speed_m_per_s
                pos = _path_end(s.path)
            elif s.kind == "follow_wall":
                t += s.duration_s
                pos = (pos[0] + s.direction[0] * s.speed_m_per_s * s.duration_s,
                       pos[1] + s.direction[1] * s.speed_m_per_s * s.duration_s)
            else:
                t += s.duration_s
        return t


    def motion_intervals(self) -> tuple[tuple[float, float], ...]:
        """Script-time intervals [s] in which the target moves (every segment but ``hold``).

        A handle at rest during a hold is where the hand wants it, not stuck: the stuck time
        that counts only these intervals does not depend on how the handle comes to rest.
        """
        out = []
        t = 0.0
        pos = self.start_m
        for s in self.segments:
            if s.kind == "line":
                d = math.dist(pos, s.to_m) / s.speed_m_per_s
                pos = s.to_m
            elif s.kind == "circle":
                d = s.length_m() / s.speed_m_per_s
            elif s.kind == "follow_path":
                d = s.length_m() / s.speed_m_per_s
                pos = _path_end(s.path)
            elif s.kind == "follow_wall":
                d = s.duration_s
                pos = (pos[0] + s.direction[0] * s.speed_m_per_s * s.duration_s,
                       pos[1] + s.direction[1] * s.speed_m_per_s * s.duration_s)
            else:
                t += s.duration_s
                continue
            if d > 0 and (s.kind != "follow_wall" or s.speed_m_per_s > 0):
                out.append((t, t + d))
            t += d
        return tuple(out)


@dataclass(frozen=True, slots=True)
class RecordedHand:
    """An operator replayed from a log: samples ``values`` at plant times ``t_s`` [s].

    * ``recorded_force``: ``values`` are the hand force [N] applied open-loop (the sample with
      the first time stamp at or after the plant time; none after the last sample).
    * ``recorded_target``: ``values`` are the impedance hand's target [m], linear between
      samples (its slope the target velocity), pulled with ``stiffness_n_per_m`` and
      ``damping_ns_per_m`` like a script's hand (no press: it is part of the target).

    ``motion_s`` are the intervals in which the operator tries to move the handle (the source
    script's, for the stuck time that excludes holds); by default the whole recording.
    """

    kind: str
    start_m: tuple[float, float]
    t_s: tuple[float, ...]
    values: tuple[tuple[float, float], ...]
    stiffness_n_per_m: float = 0.0
    damping_ns_per_m: float = 0.0
    motion_s: tuple[tuple[float, float], ...] | None = None

    @property
    def duration_s(self) -> float:
        return self.t_s[-1]

    def motion_intervals(self) -> tuple[tuple[float, float], ...]:
        return self.motion_s if self.motion_s is not None else ((0.0, self.t_s[-1]),)



def parse_recorded_hand(d: Any, path: str = "hand.") -> RecordedHand:
    import numpy as np

    kind = d.get("kind")
    key = "force_n" if kind == "recorded_force" else "target_m"
    allowed = {"kind", "start_m", "t_s", key, "motion_s"}
    if kind == "recorded_target":
        allowed |= {"stiffness_n_per_m", "damping_ns_per_m"}
    d = only(d, allowed, path)
    t = d.get("t_s")
    try:
        ta = np.asarray(t, dtype=float)
    except (TypeError, ValueError):
        ta = None
    if (ta is None or ta.ndim != 1 or not 1 <= ta.size <= MAX_RECORDED_SAMPLES
            or not np.isfinite(ta).all() or ta[0] < 0 or (np.diff(ta) <= 0).any()):
        raise ExperimentError(f"{path}t_s", f"need 1 to {MAX_RECORDED_SAMPLES} finite, "
                              "strictly increasing plant times >= 0 s")
    if not ta[-1] <= DURATION_RANGE_S[1]:
        raise ExperimentError(f"{path}t_s", f"the recording would last {ta[-1]:.6g} s, more "
                              f"than the {DURATION_RANGE_S[1]:g} s a hand may last")
    if kind == "recorded_force":
        values = pairs(d, key, path, *FORCE_RANGE_N, "N", ta.size)
    else:
        values = pairs(d, key, path, *POSITION_RANGE_M, "m", ta.size)
    motion = d.get("motion_s")
    if motion is not None:
        if not isinstance(motion, list) or len(motion) > MAX_SEGMENTS:
            raise ExperimentError(f"{path}motion_s", f"need a list of at most {MAX_SEGMENTS} "
                                  "[t0, t1] intervals")
        motion = pairs(d, "motion_s", path, 0.0, DURATION_RANGE_S[1], "s", len(motion))
        if any(a > b for a, b in motion):
            raise ExperimentError(f"{path}motion_s", "each interval needs t0 <= t1")
    return RecordedHand(
        kind=kind, start_m=vec(d, "start_m", path, *POSITION_RANGE_M, "m"),
        t_s=tuple(ta.tolist()), values=values,
        stiffness_n_per_m=(num(d, "stiffness_n_per_m", path, *HAND_STIFFNESS_RANGE_N_PER_M, "N/m")
                           if kind == "recorded_target" else 0.0),
        damping_ns_per_m=(num(d, "damping_ns_per_m", path, *HAND_DAMPING_RANGE_NS_PER_M, "N·s/m",
                               default=0.0) if kind == "recorded_target" else 0.0),
        motion_s=motion)



def _path_end(p) -> tuple[float, float]:
    return point_at(p, length_m(p))



def parse_hand(d: Any, path: str = "hand.") -> HandScript | RecordedHand:
    """A hand: a script (``kind`` absent or ``script``), or a recording (:class:`RecordedHand`)."""
    kind = d.get("kind", "script") if isinstance(d, dict) else "script"
    if kind not in HAND_KINDS:
        raise ExperimentError(f"{path}kind", f"must be one of {list(HAND_KINDS)}, got {kind!r}")
    if kind != "script":
        return parse_recorded_hand(d, path)
    d = only(d, {"kind", "start_m", "stiffness_n_per_m", "damping_ns_per_m", "segments"}, path)
    segs = d.get("segments", [])
    if not isinstance(segs, list) or len(segs) > MAX_SEGMENTS:
        raise ExperimentError(f"{path}segments", f"need a list of at most {MAX_SEGMENTS} segments")
    return check_script_duration(HandScript(
        start_m=vec(d, "start_m", path, *POSITION_RANGE_M, "m"),
        stiffness_n_per_m=num(d, "stiffness_n_per_m", path, *HAND_STIFFNESS_RANGE_N_PER_M, "N/m",
                               default=HAND_STIFFNESS_DEFAULT_N_PER_M),
        damping_ns_per_m=num(d, "damping_ns_per_m", path, *HAND_DAMPING_RANGE_NS_PER_M, "N·s/m",
                              default=HAND_DAMPING_DEFAULT_NS_PER_M),
        segments=tuple(parse_segment(s, f"{path}segments[{i}].") for i, s in enumerate(segs)),
    ), path)


def check_script_duration(script: HandScript, path: str = "hand.") -> HandScript:
    """Refuse a script whose segments or whole take longer than DURATION_RANGE_S allows: a
    line, circle or follow_path segment lasts its length over its speed, which a tiny speed
    makes unbounded (1e-12 m/s over 22 mm: 2.2e10 s). Returns ``script``."""
    hi = DURATION_RANGE_S[1]
    pos = script.start_m
    total = 0.0
    for i, s in enumerate(script.segments):
        if s.kind in ("line", "circle", "follow_path"):
            if s.kind == "line":
                length, pos = math.dist(pos, s.to_m), s.to_m
            else:
                length = s.length_m()
                if s.kind == "follow_path":
                    pos = _path_end(s.path)
            d = length / s.speed_m_per_s
            if not d <= hi:
                raise ExperimentError(f"{path}segments[{i}].speed_m_per_s",
                                      f"the {s.kind} segment of {length:.6g} m at "
                                      f"{s.speed_m_per_s:g} m/s would take {d:.3g} s, more than "
                                      f"the {hi:g} s a script may last; need a speed of at "
                                      f"least {length / hi:.3g} m/s")
        else:
            d = s.duration_s
            if s.kind == "follow_wall":
                pos = (pos[0] + s.direction[0] * s.speed_m_per_s * d,
                       pos[1] + s.direction[1] * s.speed_m_per_s * d)
        total += d
    if not total <= hi:
        raise ExperimentError(f"{path}segments", f"the script would take {total:.6g} s in all, "
                              f"more than the {hi:g} s it may last")
    return script


def recorded_hand_doc(h: RecordedHand) -> dict[str, Any]:
    """A :class:`RecordedHand` as the experiment document's ``hand`` object."""
    out: dict[str, Any] = {"kind": h.kind, "start_m": list(h.start_m), "t_s": list(h.t_s),
                           ("force_n" if h.kind == "recorded_force" else "target_m"):
                               [list(v) for v in h.values]}
    if h.kind == "recorded_target":
        out["stiffness_n_per_m"] = h.stiffness_n_per_m
        out["damping_ns_per_m"] = h.damping_ns_per_m
    if h.motion_s is not None:
        out["motion_s"] = [list(m) for m in h.motion_s]
    return out


#: what a name may not contain: control characters (NUL, tab, newline), format characters (the
