"""The field checks of every document: one place for what "a number in range" means.

Each raises :class:`~brakebench.control.errors.ExperimentError` whose message starts with the
field path and states the allowed range, e.g. ``walls[0].stiffness_n_per_m: must be in [0, 1e8]
N/m, got -5``. ``path`` is the prefix of the field (``"walls[0]."``), ``key`` its name.
A number is a JSON number: never a bool, never a string, finite.
"""

from __future__ import annotations

import math
import unicodedata
from typing import Any

from ..errors import ExperimentError
from .limits import NAME_MAX_CHARS, POSITION_RANGE_M

__all__ = ["ExperimentError", "check_name", "check_stiffness", "is_number", "num", "only",
           "pairs", "point", "vec"]


def is_number(v: Any) -> bool:
    """A finite int or float, not a bool."""
    return not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)


def num(d: dict, key: str, path: str, lo: float, hi: float, unit: str = "",
        default: float | None = None) -> float:
    """``d[key]``, a number in [lo, hi] ``unit``; ``default`` when the key is absent (None: it
    is required)."""
    if key not in d:
        if default is None:
            raise ExperimentError(f"{path}{key}",
                                  f"missing; must be in [{lo:g}, {hi:g}] {unit}".rstrip())
        return default
    v = d[key]
    if not is_number(v) or not lo <= v <= hi:
        raise ExperimentError(
            f"{path}{key}",
            f"must be a number in [{lo:g}, {hi:g}] {unit}, got {v!r}".replace("  ", " "))
    return float(v)


def vec(d: dict, key: str, path: str, lo: float, hi: float, unit: str,
        default: tuple[float, float] | None = None, nonzero: bool = False) -> tuple[float, float]:
    """``d[key]``, a pair [x, y] of numbers in [lo, hi] ``unit`` (``nonzero``: not [0, 0])."""
    if key not in d:
        if default is None:
            raise ExperimentError(f"{path}{key}",
                                  f"missing; need [x, y] with entries in [{lo:g}, {hi:g}] {unit}")
        return default
    v = d[key]
    ok = (isinstance(v, list | tuple) and len(v) == 2 and all(
        is_number(x) and lo <= x <= hi for x in v))
    if not ok:
        raise ExperimentError(f"{path}{key}",
                              f"need [x, y] with finite entries in [{lo:g}, {hi:g}] {unit},"
                              f" got {v!r}")
    x, y = float(v[0]), float(v[1])
    if nonzero and math.hypot(x, y) < 1e-9:
        raise ExperimentError(f"{path}{key}", "must be a non-zero vector")
    return x, y


def point(p: Any, field: str, rng: tuple[float, float]) -> tuple[float, float]:
    """``p``, a point [x, y] with entries in ``rng`` metres (``field`` its whole path)."""
    ok = (isinstance(p, list | tuple) and len(p) == 2 and all(
        is_number(v) and rng[0] <= v <= rng[1] for v in p))
    if not ok:
        raise ExperimentError(field, f"need [x, y] with finite entries in "
                              f"[{rng[0]:g}, {rng[1]:g}] m, got {p!r}")
    return float(p[0]), float(p[1])


def points(d: dict, key: str, path: str, lo_n: int, hi_n: int
           ) -> tuple[tuple[float, float], ...]:
    """``d[key]``, a list of ``lo_n`` to ``hi_n`` points [x, y] in POSITION_RANGE_M metres."""
    pts = d.get(key)
    if not isinstance(pts, list) or not lo_n <= len(pts) <= hi_n:
        raise ExperimentError(f"{path}{key}", f"need a list of {lo_n} to {hi_n} points [x, y] m,"
                              f" got {pts!r}"[:300])
    return tuple(point(p, f"{path}{key}[{i}]", POSITION_RANGE_M) for i, p in enumerate(pts))


def only(d: Any, allowed: set[str], path: str) -> dict:
    """``d``, an object whose keys are all in ``allowed``."""
    if not isinstance(d, dict):
        raise ExperimentError(path.rstrip(".") or "experiment", "must be an object")
    extra = set(d) - allowed
    if extra:
        raise ExperimentError(f"{path}{sorted(extra)[0]}",
                              f"unknown field; allowed {sorted(allowed)}")
    return d


def pairs(d: dict, key: str, path: str, lo: float, hi: float, unit: str, n: int
          ) -> tuple[tuple[float, float], ...]:
    """``d[key]``, ``n`` pairs [x, y] with finite entries in [lo, hi] ``unit`` (a recording:
    checked as one numpy array)."""
    import numpy as np

    v = d.get(key)
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (n, 2) or not np.isfinite(a).all() or a.min() < lo or \
            a.max() > hi:
        raise ExperimentError(f"{path}{key}", f"need {n} [x, y] pairs (one per t_s) with "
                              f"finite entries in [{lo:g}, {hi:g}] {unit}")
    return tuple(map(tuple, a.tolist()))


#: what a name may not contain: control characters (NUL, tab, newline), format characters (the
#: bidi overrides such as U+202E, the BOM U+FEFF, zero-width ones), surrogates, private-use and
#: unassigned code points, line and paragraph separators
_NAME_REFUSED = frozenset({"Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"})


def check_name(value: Any, field: str = "name", max_len: int = NAME_MAX_CHARS) -> str:
    """A name people will read (the page, the history, a log's id): 1 to ``max_len``
    characters of printable text, any script and emoji included. The one check of the
    command line and the service."""
    if not isinstance(value, str) or not 0 < len(value) <= max_len:
        raise ExperimentError(field, f"must be a string of 1 to {max_len} characters")
    for i, ch in enumerate(value):
        if unicodedata.category(ch) in _NAME_REFUSED:
            raise ExperimentError(field, f"must be printable text; character {i} is "
                                  f"U+{ord(ch):04X} {unicodedata.name(ch, '(unnamed)')}, a "
                                  "control or format character")
    if not value.strip():
        raise ExperimentError(field, "must not be blank")
    return value


def check_stiffness(k: float, kmax: float, field: str, source: str,
                    positive: bool = False) -> None:
    """Refuse a wall's or shape's stiffness ``k`` above ``kmax`` N/m, a bench's limit
    (``source`` says whose, e.g. "limits.wall_stiffness_max_n_per_m of design 'after'"): the
    one check the control loop makes at every scene change and start, and the service at its
    edge (``positive``: zero is refused too, the range is then (0, kmax])."""
    if k > kmax or (positive and not k > 0):
        raise ExperimentError(field, f"must be in {'(' if positive else '['}0, {kmax:g}] N/m "
                              f"({source}), got {k:g}")
