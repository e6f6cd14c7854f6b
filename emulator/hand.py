"""The scripted operator's hand: a moving target, an impedance pulling the handle to it, a press.

The hand force on the handle is F = K (x_target - p) + B (v_target - p_dot) + press_n
(K, B from :class:`brakebench.control.experiment.HandScript`; press_n from the active segment).
Segments run one after another from ``start_m``: ``hold`` keeps the target still, ``line`` moves it
to ``to_m`` at ``speed_m_per_s``, ``circle`` runs ``turns`` turns (counter-clockwise for > 0)
around ``center_m`` starting at the polar angle of the current target (the target is put on
the circle first, so a script should start on it), ``follow_wall`` moves it along
``direction`` for ``duration_s`` while pressing (as in the paper's Sec. 8: press along +x,
move along -y), ``follow_path`` runs along a polyline or arc (the target is put on the path's
start first) at ``speed_m_per_s``. A circle's ``press_in_n`` presses toward its centre (tracing
around an obstacle), a follow_path's ``press_left_n`` to the left of the direction of travel;
both add to ``press_n``. After the last segment the target holds still and the press is
released.

A hand replayed from a log (:class:`brakebench.control.experiment.RecordedHand`) has the same
interface (:func:`trajectory`): ``recorded_force`` is an open-loop hand, K = B = 0 and the
recorded force as the press, sample and hold (the sample stamped at or after the step's end,
as the force sensor stamps the force applied over the step before it), released after the
last sample; ``recorded_target`` moves the impedance hand's target linearly between samples.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from brakebench.control.experiment import HandScript, RecordedHand
from brakebench.control.guide import length_m, point_at, point_tangent_at

from brakebench.jit import interpreted

#: the target on a piece (:mod:`brakebench.emulator.kernels.hand`), interpreted here
_k = interpreted("brakebench.emulator.kernels.hand")
_KINDS = {"hold": _k.HOLD, "line": _k.LINE, "circle": _k.CIRCLE}


@dataclass(frozen=True, slots=True)
class _Piece:
    t0: float
    t1: float
    kind: str
    x0: float
    y0: float
    vx: float  # line / follow_wall: target velocity
    vy: float
    cx: float  # circle centre, radius, start angle, angular rate
    cy: float
    r: float
    phi0: float
    w: float
    press: tuple[float, float]
    path: object = None  # follow_path: the path and its speed
    speed: float = 0.0
    side_n: float = 0.0  # circle: press toward the centre; follow_path: to the left


@dataclass(frozen=True, slots=True)
class HandTarget:
    x_m: float
    y_m: float
    vx_m_per_s: float
    vy_m_per_s: float
    press_n: tuple[float, float]


class HandTrajectory:
    """Evaluates a :class:`HandScript` at any time (pure; precomputed piece table)."""

    def __init__(self, script: HandScript):
        self.script = script
        self.stiffness_n_per_m = script.stiffness_n_per_m
        self.damping_ns_per_m = script.damping_ns_per_m
        pieces: list[_Piece] = []
        t = 0.0
        x, y = script.start_m
        for s in script.segments:
            press = tuple(s.press_n)
            if s.kind == "hold":
                d = s.duration_s
                pieces.append(_Piece(t, t + d, "hold", x, y, 0, 0, 0, 0, 0, 0, 0, press))
            elif s.kind in ("line", "follow_wall"):
                if s.kind == "line":
                    dx, dy = s.to_m[0] - x, s.to_m[1] - y
                    dist = math.hypot(dx, dy)
                    d = dist / s.speed_m_per_s
                    vx, vy = (dx / d, dy / d) if d > 0 else (0.0, 0.0)
                else:
                    d = s.duration_s
                    vx, vy = s.direction[0] * s.speed_m_per_s, s.direction[1] * s.speed_m_per_s
                pieces.append(_Piece(t, t + d, "line", x, y, vx, vy, 0, 0, 0, 0, 0, press))
                x, y = x + vx * d, y + vy * d
                if s.kind == "line":
                    x, y = s.to_m
            elif s.kind == "circle":
                cx, cy = s.center_m
                r = s.radius_m
                phi0 = math.atan2(y - cy, x - cx) if (x, y) != (cx, cy) else 0.0
                turns = s.turns
                d = abs(turns) * 2.0 * math.pi * r / s.speed_m_per_s
                w = math.copysign(s.speed_m_per_s / r, turns)
                pieces.append(_Piece(t, t + d, "circle", x, y, 0, 0, cx, cy, r, phi0, w, press,
                                     side_n=s.press_in_n))
                phi1 = phi0 + w * d
                x, y = cx + r * math.cos(phi1), cy + r * math.sin(phi1)
            elif s.kind == "follow_path":
                d = length_m(s.path) / s.speed_m_per_s
                x, y = point_at(s.path, 0.0)
                pieces.append(_Piece(t, t + d, "path", x, y, 0, 0, 0, 0, 0, 0, 0, press,
                                     path=s.path, speed=s.speed_m_per_s, side_n=s.press_left_n))
                x, y = point_at(s.path, length_m(s.path))
            t += d
        self._pieces = tuple(pieces)
        self._starts = [p.t0 for p in pieces]
        self.duration_s = t
        self._end = (x, y)
        #: each piece as the kernel's row (None for a path), then the still target after them
        self.rows = tuple(
            None if p.kind == "path" else
            (p.t0, p.t1, _KINDS[p.kind], p.x0, p.y0, p.vx, p.vy, p.cx, p.cy, p.r, p.phi0, p.w,
             p.press[0], p.press[1], p.side_n) for p in pieces
        ) + ((t, math.inf, _k.STILL, x, y, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),)

    def at(self, t_s: float) -> HandTarget:
        i = bisect.bisect_right(self._starts, t_s) - 1
        if i < 0 or t_s >= self.duration_s:
            if i < 0:
                x, y = self.script.start_m
                press = self._pieces[0].press if self._pieces else (0.0, 0.0)
                return HandTarget(x, y, 0.0, 0.0, press)
            return HandTarget(self._end[0], self._end[1], 0.0, 0.0, (0.0, 0.0))
        row = self.rows[i]
        if row is None:  # a path
            p = self._pieces[i]
            x, y, tx, ty = point_tangent_at(p.path, p.speed * (t_s - p.t0))
            press = (p.press[0] - p.side_n * ty, p.press[1] + p.side_n * tx)
            return HandTarget(x, y, p.speed * tx, p.speed * ty, press)
        x, y, vx, vy, fx, fy = _k.piece_target(row, t_s - row[0])
        return HandTarget(x, y, vx, vy, (fx, fy))


def hand_force(
    traj: HandTrajectory, target: HandTarget, px: float, py: float, vx: float, vy: float
) -> tuple[float, float]:
    """F = K (x_target - p) + B (v_target - p_dot) + press_n on the handle [N]."""
    k, b = traj.stiffness_n_per_m, traj.damping_ns_per_m
    return (
        k * (target.x_m - px) + b * (target.vx_m_per_s - vx) + target.press_n[0],
        k * (target.y_m - py) + b * (target.vy_m_per_s - vy) + target.press_n[1],
    )


class RecordedTrajectory:
    """A :class:`RecordedHand` evaluated at any time (pure)."""

    def __init__(self, hand: RecordedHand):
        self.script = hand
        self.force = hand.kind == "recorded_force"
        self.stiffness_n_per_m = hand.stiffness_n_per_m
        self.damping_ns_per_m = hand.damping_ns_per_m
        self._t = hand.t_s
        self._v = hand.values
        self.duration_s = hand.t_s[-1]

    def at(self, t_s: float) -> HandTarget:
        t, v = self._t, self._v
        if self.force:
            # the plant asks at the end of its step, t_s; the log stamps the force applied over
            # a step with that step's end: the first sample at or after t_s (1 ns of slack
            # for the summed plant clock)
            i = bisect.bisect_left(t, t_s - 1e-9)
            f = v[i] if i < len(t) else (0.0, 0.0)
            return HandTarget(0.0, 0.0, 0.0, 0.0, f)
        # the segment ending at or after t_s: at a sample's own time the slope into it (the
        # backward difference :func:`brakebench.runtime.replay.infer_target` assumes)
        i = bisect.bisect_left(t, t_s - 1e-9)
        if i == 0:
            return HandTarget(v[0][0], v[0][1], 0.0, 0.0, (0.0, 0.0))
        if i >= len(t):
            return HandTarget(v[-1][0], v[-1][1], 0.0, 0.0, (0.0, 0.0))
        t0, t1 = t[i - 1], t[i]
        (x0, y0), (x1, y1) = v[i - 1], v[i]
        vx, vy = (x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0)
        tau = t_s - t0
        return HandTarget(x0 + vx * tau, y0 + vy * tau, vx, vy, (0.0, 0.0))


def trajectory(hand: HandScript | RecordedHand) -> HandTrajectory | RecordedTrajectory:
    """The trajectory of a script or of a recording."""
    if isinstance(hand, RecordedHand):
        return RecordedTrajectory(hand)
    return HandTrajectory(hand)
