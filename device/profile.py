"""Device profiles: how one rig is wired and scaled — configuration, not code.

A profile is a JSON file (every field optional; defaults fit the emulator)::

    {
      "name": "emulator",
      "register_map": "default",            # "default" (one FC23 image) | "split" (3 units)
      "unit_ids": {"1": 1},                 # remap the map's unit ids: {"map unit": rig unit}
      "encoder_counts_per_rev": 40000,      # brake-shaft encoders
      "encoder_sign": [1, 1, 1, 1],         # +1/−1 per brake
      "encoder_offset_rad": [0, 0, 0, 0],   # θB = sign·counts·2π/cpr + offset
      "force_scale": [1.0, 1.0],            # handle force = scale · sensor value
      "torque_constant_nm_per_a": [1, 1, 1, 1],
      "current_max_a": [2, 2, 2, 2],        # never command more than this
      "torque_max_nm": [2, 2, 2, 2],
      "timeout_s": 0.01,                    # per transaction, no retries
      "watchdog_timeout_ms": 50,            # written to the rig at connect (if it has one)
      "io_wait": "block",                   # "block" | "poll": how a reply is waited for
      "wall_stiffness_max_n_per_m": 1e8,    # the stiffest wall or shape the bench accepts
      "force_max_n": 200                    # above it the loop releases the brakes and faults
    }

A rig that does not speak brakebench's map is described by ``devices`` and ``signals`` instead
of ``register_map``/``unit_ids`` (docs/profile.md, "Devices and signals"):
:meth:`DeviceProfile.layout` is then its :class:`~brakebench.device.layout.RigLayout`, validated
when the profile is loaded.

``io_wait``: ``"block"`` waits for each reply in ``select(2)`` (the thread sleeps); ``"poll"``
polls the non-blocking socket until the reply (the thread spins and its core stays busy for
the round trip; after ``brakebench.device.modbus.POLL_SPIN_S`` = 1 ms it waits in ``select(2)`` for
the rest of ``timeout_s``). On a VM whose idle vCPUs halt, code right after a blocking
wait runs several times slower than after a spin; see docs/emulator.md ("The client's
receive wait") for the measured effect. The timeout semantics are the same in both modes.

Missing electrical limits default to the design's :class:`brakebench.control.design.Limits`.
``wall_stiffness_max_n_per_m`` may only lower the design's ``limits.wall_stiffness_max_n_per_m``
(:func:`wall_stiffness_limit` is the bench's limit, which its control loop enforces).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from brakebench.limits import FORCE_MAX_RANGE_N, WALL_STIFFNESS_MAX_N_PER_M, WATCHDOG_RANGE_MS

from .layout import DeviceSpec, ProfileError, RigLayout, build_layout
from .profiledoc import (  # noqa: F401 - the JSON forms: re-exported
    DEVICE_FIELDS,
    SIGNAL_FIELDS,
    _parse_devices,
    _parse_signals,
    device_doc,
    known_fields,
    signal_doc,
)
from .registers import DEFAULT_MAP, SPLIT_MAP, RegisterMap
from .signals import Signal

MAPS = {"default": DEFAULT_MAP, "split": SPLIT_MAP}
IO_WAITS = ("block", "poll")
#: ``register_map`` of a profile that describes its devices and signals.
DEVICES_MAP = "devices"
__all__ = ["DeviceProfile", "ProfileError", "load_profile", "profile_from_dict",
           "wall_stiffness_limit"]


@dataclass(frozen=True, slots=True)
class DeviceProfile:
    name: str = "emulator"
    register_map: str = "default"
    unit_ids: tuple[tuple[int, int], ...] = ()
    encoder_counts_per_rev: int = 40000
    encoder_sign: tuple[int, int, int, int] = (1, 1, 1, 1)
    encoder_offset_rad: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    force_scale: tuple[float, float] = (1.0, 1.0)
    torque_constant_nm_per_a: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    current_max_a: tuple[float, float, float, float] = (2.0, 2.0, 2.0, 2.0)
    torque_max_nm: tuple[float, float, float, float] = (2.0, 2.0, 2.0, 2.0)
    timeout_s: float = 0.01
    watchdog_timeout_ms: int = 50
    io_wait: str = "block"
    #: the stiffest wall or shape [N/m] the bench accepts; None: the design's limit
    wall_stiffness_max_n_per_m: float | None = None
    #: the largest handle force [N] the brakes may hold against; above it, while the brakes
    #: may be on, the loop releases them and latches a fault. None: no such limit
    force_max_n: float | None = None
    #: the rig's devices and signals (docs/profile.md); empty for the built-in maps
    devices: tuple[DeviceSpec, ...] = ()
    signals: tuple[Signal, ...] = ()

    def layout(self) -> RigLayout | None:
        """The rig's devices, signals and cycle plan; None for the built-in maps."""
        if not self.devices:
            return None
        return _layout(self.name, self.devices, self.signals)

    def regmap(self) -> RegisterMap:
        if self.devices:
            return _layout(self.name, self.devices, self.signals).regmap
        base = MAPS[self.register_map]
        if not self.unit_ids:
            return base
        remap = dict(self.unit_ids)
        return RegisterMap(f"{base.name}+units",
                           [replace(s, unit_id=remap.get(s.unit_id, s.unit_id)) for s in base])

    @property
    def effective_torque_max_nm(self) -> tuple[float, float, float, float]:
        """The smaller of the torque limit and what the current limit allows."""
        return tuple(min(t, k * i) for t, k, i in zip(
            self.torque_max_nm, self.torque_constant_nm_per_a, self.current_max_a, strict=True))

    def current_for(self, tau_nm: float, i: int) -> float:
        """Current magnitude [A] for a torque of magnitude |τ| on brake i, clamped."""
        c = abs(tau_nm) / self.torque_constant_nm_per_a[i]
        m = self.current_max_a[i]
        return c if c < m else m

    def to_dict(self) -> dict[str, Any]:
        """The profile as JSON-able values (devices and signals in the profile's own form)."""
        d = asdict(replace(self, devices=(), signals=()))
        d["unit_ids"] = {str(a): b for a, b in self.unit_ids}
        if self.devices:  # a profile with devices names no built-in map
            del d["register_map"], d["unit_ids"]
            d["devices"] = [device_doc(x) for x in self.devices]
            d["signals"] = [signal_doc(x) for x in self.signals]
        else:
            del d["devices"], d["signals"]
        return d


@functools.lru_cache(maxsize=16)
def _layout(name: str, devices: tuple[DeviceSpec, ...], signals: tuple[Signal, ...]
            ) -> RigLayout:
    return build_layout(name, devices, signals)


def _vec(d: dict, key: str, n: int, default, positive: bool = False) -> tuple:
    if key not in d:
        return tuple(default)
    v = d[key]
    if isinstance(v, int | float) and not isinstance(v, bool):
        v = [v] * n
    if (not isinstance(v, list) or len(v) != n
            or any(isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x)
                   for x in v)):
        raise ProfileError(f"{key}: need a list of {n} finite numbers, got {v!r}")
    if positive and any(x <= 0 for x in v):
        raise ProfileError(f"{key}: every entry must be > 0, got {v!r}")
    return tuple(float(x) for x in v)


def profile_from_dict(d: Any, limits=None) -> DeviceProfile:
    """Validate a profile document. ``limits`` (a Design's Limits) supplies electrical defaults."""
    if not isinstance(d, dict):
        raise ProfileError("profile: must be a JSON object")
    allowed = set(DeviceProfile.__dataclass_fields__) | {"description"}
    known_fields(d, allowed, listed=str(sorted(allowed)))
    if "devices" in d or "signals" in d:
        for k in ("register_map", "unit_ids"):
            if k in d:
                raise ProfileError(f"{k}: not with devices (a profile names a built-in map, or "
                                   "describes its devices and signals)")
        if "devices" not in d:
            raise ProfileError("devices: signals need the devices they are on")
        if "signals" not in d:
            raise ProfileError("signals: the devices need their signals")
    base = DeviceProfile()
    if limits is not None:
        base = replace(base, encoder_counts_per_rev=int(limits.encoder_counts_per_rev),
                       torque_constant_nm_per_a=tuple(limits.brake_torque_constant_nm_per_a),
                       current_max_a=tuple(limits.brake_current_max_a),
                       torque_max_nm=tuple(limits.brake_torque_max_nm))
    rm = d.get("register_map", base.register_map)
    if rm not in MAPS:
        raise ProfileError(f"register_map: must be one of {sorted(MAPS)}, got {rm!r}")
    units = d.get("unit_ids", {})
    if not isinstance(units, dict):
        raise ProfileError("unit_ids: must be an object {map unit: rig unit}")
    pairs = []
    for a, b in units.items():
        try:
            ai, bi = int(a), int(b)
        except (TypeError, ValueError):
            raise ProfileError(f"unit_ids.{a}: unit ids must be integers 0..255") from None
        if not (0 <= ai <= 255 and 0 <= bi <= 255) or isinstance(b, bool):
            raise ProfileError(f"unit_ids.{a}: unit ids must be integers 0..255, got {b!r}")
        pairs.append((ai, bi))
    cpr = d.get("encoder_counts_per_rev", base.encoder_counts_per_rev)
    if isinstance(cpr, bool) or not isinstance(cpr, int) or not 1 <= cpr <= 2**31:
        raise ProfileError(f"encoder_counts_per_rev: must be an integer in [1, 2**31], got {cpr!r}")
    sign = _vec(d, "encoder_sign", 4, base.encoder_sign)
    if any(s not in (1.0, -1.0) for s in sign):
        raise ProfileError(f"encoder_sign: entries must be +1 or -1, got {list(sign)}")
    timeout = d.get("timeout_s", base.timeout_s)
    if (isinstance(timeout, bool) or not isinstance(timeout, int | float)
            or not 1e-4 <= timeout <= 10):
        raise ProfileError(f"timeout_s: must be in [0.0001, 10] s, got {timeout!r}")
    wd = d.get("watchdog_timeout_ms", base.watchdog_timeout_ms)
    lo, hi = WATCHDOG_RANGE_MS
    if isinstance(wd, bool) or not isinstance(wd, int) or not lo <= wd <= hi:
        raise ProfileError(f"watchdog_timeout_ms: must be an integer in [{lo}, {hi}], got {wd!r}")
    io_wait = d.get("io_wait", base.io_wait)
    if io_wait not in IO_WAITS:
        raise ProfileError(f"io_wait: must be one of {list(IO_WAITS)}, got {io_wait!r}")
    kmax = d.get("wall_stiffness_max_n_per_m")
    # without a design's limits, the top of every stiffness range (a design's default)
    ktop = WALL_STIFFNESS_MAX_N_PER_M if limits is None else limits.wall_stiffness_max_n_per_m
    if kmax is not None and (isinstance(kmax, bool) or not isinstance(kmax, int | float)
                             or not 0 < kmax <= ktop):
        raise ProfileError(f"wall_stiffness_max_n_per_m: must be in (0, {ktop:g}] N/m (at most "
                           f"the design's limits.wall_stiffness_max_n_per_m), got {kmax!r}")
    fmax = d.get("force_max_n")
    if fmax is not None and (isinstance(fmax, bool) or not isinstance(fmax, int | float)
                             or not FORCE_MAX_RANGE_N[0] < fmax <= FORCE_MAX_RANGE_N[1]):
        raise ProfileError(f"force_max_n: must be in ({FORCE_MAX_RANGE_N[0]:g}, "
                           f"{FORCE_MAX_RANGE_N[1]:g}] N, got {fmax!r}")
    devices: tuple[DeviceSpec, ...] = ()
    signals: tuple[Signal, ...] = ()
    name = str(d.get("name", base.name))
    if "devices" in d:
        devices = _parse_devices(d["devices"], float(timeout))
        signals = _parse_signals(d["signals"], devices)
        lay = _layout(name, devices, signals)  # refuses a bad rig before anything is sent
        signals = tuple(lay.regmap[s.name] for s in signals)  # placed: access, block, unit
        rm = DEVICES_MAP
    return DeviceProfile(
        name=name,
        register_map=rm,
        unit_ids=tuple(sorted(pairs)),
        encoder_counts_per_rev=cpr,
        encoder_sign=tuple(int(s) for s in sign),
        encoder_offset_rad=_vec(d, "encoder_offset_rad", 4, base.encoder_offset_rad),
        force_scale=_vec(d, "force_scale", 2, base.force_scale),
        torque_constant_nm_per_a=_vec(d, "torque_constant_nm_per_a", 4,
                                      base.torque_constant_nm_per_a, positive=True),
        current_max_a=_vec(d, "current_max_a", 4, base.current_max_a, positive=True),
        torque_max_nm=_vec(d, "torque_max_nm", 4, base.torque_max_nm, positive=True),
        timeout_s=float(timeout),
        watchdog_timeout_ms=wd,
        io_wait=io_wait,
        wall_stiffness_max_n_per_m=None if kmax is None else float(kmax),
        force_max_n=None if fmax is None else float(fmax),
        devices=devices,
        signals=signals,
    )


def load_profile(spec: str | Path | dict | None, limits=None) -> DeviceProfile:
    """A profile file path, a dict, or None (the defaults, with the design's limits)."""
    if spec is None:
        return profile_from_dict({}, limits)
    if isinstance(spec, dict):
        return profile_from_dict(spec, limits)
    p = Path(spec)
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProfileError(f"profile {str(spec)!r}: cannot read JSON ({exc})") from None
    return profile_from_dict(data, limits)


def wall_stiffness_limit(profile: DeviceProfile, design) -> tuple[float, str]:
    """The stiffest wall or shape [N/m] a bench with ``profile`` and ``design`` accepts, and
    whose limit it is (for the refusal's message): the profile's where it sets one (never above
    the design's), else the design's ``limits.wall_stiffness_max_n_per_m``."""
    kd = design.limits.wall_stiffness_max_n_per_m
    kp = profile.wall_stiffness_max_n_per_m
    if kp is not None and kp < kd:
        return kp, f"wall_stiffness_max_n_per_m of profile {profile.name!r}"
    return kd, f"limits.wall_stiffness_max_n_per_m of design {design.name!r}"
