"""Mechanism designs: link lengths l1..l5 [m], tendon reduction ratios k1..k4, limits, plant data.

A design is a small JSON file::

    {"name": "after",
     "l_m": [0.300, 0.200, 0.124, 0.291, 0.300],
     "k": [1.0, 1.0, 0.781, 0.100],
     "assembly": {"elbow1": 1},
     "limits": {"brake_torque_max_nm": [2.0, 2.0, 2.0, 2.0], "encoder_counts_per_rev": 40000},
     "plant": {...}}

Only ``l_m`` and ``k`` are required. ``assembly.elbow1`` picks the working mode (see
:mod:`brakebench.control.kinematics`); chain 2 always bends to the opposite side. ``limits`` and
``plant`` are used by the emulator and the control loop; their defaults are documented in
``docs/mechanism.md``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from .errors import DesignError
from .model.limits import (
    BRAKE_CURRENT_MAX_DEFAULT_A,
    BRAKE_TORQUE_MAX_DEFAULT_NM,
    WALL_STIFFNESS_MAX_N_PER_M,
)

BUILTIN_DESIGNS = ("before", "after")


@dataclass(frozen=True, slots=True)
class Limits:
    """Hardware limits a rig (or the emulator) imposes. SI units."""

    brake_torque_max_nm: tuple[float, float, float, float] = (BRAKE_TORQUE_MAX_DEFAULT_NM,) * 4
    brake_torque_constant_nm_per_a: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    brake_current_max_a: tuple[float, float, float, float] = (BRAKE_CURRENT_MAX_DEFAULT_A,) * 4
    encoder_counts_per_rev: int = 40000
    #: the stiffest wall or shape [N/m] this rig takes: at most (and by default)
    #: control.model.limits.WALL_STIFFNESS_MAX_N_PER_M; the bench's loop refuses anything stiffer
    wall_stiffness_max_n_per_m: float = WALL_STIFFNESS_MAX_N_PER_M


@dataclass(frozen=True, slots=True)
class PlantParams:
    """Inertial data of the rig for the emulator (plausible defaults for a desk-top 5-bar).

    Links are modelled as uniform rods of mass ``link_mass_kg[i]`` over their length; link 3
    runs from A to max(l3, l5). Brake rotor inertias sit on the brake shafts and are reflected
    to the joints through the tendon map M (so 1/k^2 matters for k = 0.1).
    """

    link_mass_kg: tuple[float, float, float, float] = (0.25, 0.20, 0.20, 0.22)
    handle_mass_kg: float = 0.15
    brake_rotor_inertia_kgm2: tuple[float, float, float, float] = (2e-5, 2e-5, 2e-6, 2e-6)
    joint_viscous_nms_per_rad: tuple[float, float, float, float] = (1e-3, 1e-3, 1e-4, 1e-4)


@dataclass(frozen=True, slots=True)
class Design:
    """A 5-bar with four base-mounted brakes. Lengths in metres."""

    l_m: tuple[float, float, float, float, float]
    k: tuple[float, float, float, float] = (1.0, 1.0, 0.1, 0.1)
    elbow1: int = 1
    name: str = "custom"
    limits: Limits = field(default_factory=Limits)
    plant: PlantParams = field(default_factory=PlantParams)

    def __post_init__(self) -> None:
        if len(self.l_m) != 5:
            raise DesignError(f"l_m: need 5 link lengths l1..l5, got {len(self.l_m)}")
        if len(self.k) != 4:
            raise DesignError(f"k: need 4 reduction ratios k1..k4, got {len(self.k)}")
        for i, v in enumerate(self.l_m, 1):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise DesignError(f"l{i}: must be a finite length > 0 m, got {v!r}")
        for i, v in enumerate(self.k, 1):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise DesignError(f"k{i}: must be a finite reduction ratio > 0, got {v!r}")
        if self.elbow1 not in (1, -1):
            raise DesignError(f"assembly.elbow1: must be +1 or -1, got {self.elbow1!r}")

    @property
    def l1(self) -> float:
        return self.l_m[0]

    def with_params(self, l_m=None, k=None, name=None) -> Design:
        return replace(
            self,
            l_m=tuple(float(v) for v in (l_m if l_m is not None else self.l_m)),
            k=tuple(float(v) for v in (k if k is not None else self.k)),
            name=name if name is not None else self.name,
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {
            "name": d["name"],
            "l_m": list(d["l_m"]),
            "k": list(d["k"]),
            "assembly": {"elbow1": d["elbow1"]},
            "limits": {k: list(v) if isinstance(v, tuple) else v for k, v in d["limits"].items()},
            "plant": {k: list(v) if isinstance(v, tuple) else v for k, v in d["plant"].items()},
        }


def _tuple_of(name: str, value: Any, n: int) -> tuple[float, ...]:
    if isinstance(value, int | float) and not isinstance(value, bool):
        value = [value] * n
    if not isinstance(value, list | tuple) or len(value) != n:
        raise DesignError(f"{name}: need a list of {n} numbers")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise DesignError(f"{name}: every entry must be a finite number, got {v!r}")
        out.append(float(v))
    return tuple(out)


def _sub(cls, name: str, data: Any):
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise DesignError(f"{name}: must be an object")
    defaults = cls()
    kwargs = {}
    for key, val in data.items():
        if not hasattr(defaults, key):
            raise DesignError(f"{name}.{key}: unknown field")
        ref = getattr(defaults, key)
        if isinstance(ref, tuple):
            vals = _tuple_of(f"{name}.{key}", val, len(ref))
            if any(v < 0 for v in vals):
                raise DesignError(f"{name}.{key}: entries must be >= 0")
            kwargs[key] = vals
        elif isinstance(ref, int) and not isinstance(ref, bool):
            if isinstance(val, bool) or not isinstance(val, int) or val <= 0:
                raise DesignError(f"{name}.{key}: must be a positive integer, got {val!r}")
            kwargs[key] = val
        else:
            if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
                raise DesignError(f"{name}.{key}: must be a finite number, got {val!r}")
            if val < 0:
                raise DesignError(f"{name}.{key}: must be >= 0, got {val!r}")
            if key == "wall_stiffness_max_n_per_m" and not 0 < val <= WALL_STIFFNESS_MAX_N_PER_M:
                raise DesignError(f"{name}.{key}: must be in (0, {WALL_STIFFNESS_MAX_N_PER_M:g}] "
                                  f"N/m, got {val!r}")
            kwargs[key] = float(val)
    return cls(**kwargs)


def design_from_dict(data: Any, default_name: str = "custom") -> Design:
    """Validate a design document (see module docstring) and build a :class:`Design`."""
    if not isinstance(data, dict):
        raise DesignError("design: must be a JSON object")
    known = {"name", "l_m", "k", "assembly", "limits", "plant", "description"}
    extra = set(data) - known
    if extra:
        raise DesignError(f"design: unknown field(s) {sorted(extra)}; allowed {sorted(known)}")
    if "l_m" not in data:
        raise DesignError("l_m: missing (five link lengths l1..l5 in metres)")
    l_m = _tuple_of("l_m", data["l_m"], 5)
    k = _tuple_of("k", data.get("k", [1.0, 1.0, 0.1, 0.1]), 4)
    assembly = data.get("assembly", {}) or {}
    if not isinstance(assembly, dict):
        raise DesignError("assembly: must be an object")
    elbow1 = assembly.get("elbow1", 1)
    return Design(
        l_m=l_m,
        k=k,
        elbow1=elbow1,
        name=str(data.get("name", default_name)),
        limits=_sub(Limits, "limits", data.get("limits")),
        plant=_sub(PlantParams, "plant", data.get("plant")),
    )


def load_design(spec: str | Path) -> Design:
    """A built-in design name (``before``, ``after``) or a path to a JSON design file."""
    s = str(spec)
    if s in BUILTIN_DESIGNS:
        text = resources.files("brakebench.control.designs").joinpath(f"{s}.json").read_text()
        return design_from_dict(json.loads(text), default_name=s)
    p = Path(s)
    if not p.is_file():
        raise DesignError(
            f"design {s!r}: not a built-in ({', '.join(BUILTIN_DESIGNS)}) and no such file"
        )
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DesignError(f"design {s!r}: cannot read JSON ({exc})") from None
    return design_from_dict(data, default_name=p.stem)


def save_design(design: Design, path: str | Path) -> None:
    Path(path).write_text(json.dumps(design.to_dict(), indent=2) + "\n")
