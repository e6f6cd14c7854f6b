"""The roles of a rig's signals: the names the loop understands, what each is (written every
cycle, read every cycle, or read or written at connect), its engineering unit, the bits a bit
word may name, and the substitute for each brakebench-only register a rig may lack.

A profile's signal is named by its role (``encoder1_counts``, ``brake1_current_cmd_a``, ...:
see ``docs/profile.md``); :func:`role_access` places it in a block of the register map.
"""

from __future__ import annotations

from collections.abc import Iterable

from .signals import BRAKES, Access, DType, FaultBits, StatusBits

#: What the loop writes every cycle.
WRITE_ROLES = frozenset({"command", "heartbeat",
                         *(f"brake{i}_current_cmd_a" for i in BRAKES),
                         *(f"brake{i}_control" for i in BRAKES)})
#: What the loop reads every cycle.
READ_ROLES = frozenset({"status", "faults", "heartbeat_echo", "sample_counter", "plant_time_us",
                        "late_steps", "force_x_n", "force_y_n",
                        *(f"encoder{i}_counts" for i in BRAKES),
                        *(f"brake{i}_current_a" for i in BRAKES),
                        *(f"brake{i}_status" for i in BRAKES)})
#: Read or written at connect only (a device's ``watchdog.signal`` is one too): (access, block).
CONFIG_ROLES = {"map_version": (Access.R, "config"),
                "lockstep_period_us": (Access.RW, "config"),
                "encoder_counts_per_rev": (Access.R, "config"),
                **{f"master_key{i}": (Access.W, "session") for i in (1, 2, 3, 4)}}
#: Roles a rig must have.
REQUIRED_ROLES = (*(f"encoder{i}_counts" for i in BRAKES), "force_x_n", "force_y_n",
                  *(f"brake{i}_current_cmd_a" for i in BRAKES))
#: Bit words: the bit meanings each may name, and those it must name.
_CONTROL_BITS = ("enable", "fault_reset")
BIT_ROLES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "command": (_CONTROL_BITS, ()),
    "status": (tuple(b.name.lower() for b in StatusBits), ()),
    "faults": (tuple(b.name.lower() for b in FaultBits), ()),
    **{f"brake{i}_control": (_CONTROL_BITS, ("enable",)) for i in BRAKES},
    **{f"brake{i}_status": (("fault", "enabled"), ("fault",)) for i in BRAKES},
}
#: The native bits of the native bit words (where a profile gives none).
NATIVE_BITS = {
    "command": (("enable", 0x1), ("fault_reset", 0x2)),
    "status": tuple((b.name.lower(), int(b)) for b in StatusBits),
    "faults": tuple((b.name.lower(), int(b)) for b in FaultBits),
}
_INT_TYPES = (DType.INT16, DType.UINT16, DType.INT32, DType.UINT32)
#: Roles that hold integers (counters, bit words): no float or bool types.
_INT_ROLES = frozenset({"heartbeat", "heartbeat_echo", "sample_counter", "plant_time_us",
                        "late_steps", *(f"encoder{i}_counts" for i in BRAKES), *BIT_ROLES,
                        *CONFIG_ROLES})
#: Engineering unit of each role (for the tables).
_UNITS = {"plant_time_us": "us", "lockstep_period_us": "us", "encoder_counts_per_rev": "counts",
          "force_x_n": "N", "force_y_n": "N",
          **{f"encoder{i}_counts": "counts" for i in BRAKES},
          **{f"brake{i}_current_cmd_a": "A" for i in BRAKES},
          **{f"brake{i}_current_a": "A" for i in BRAKES},
          **{r: "bits" for r in BIT_ROLES}}
#: Substitute of each brakebench-only register, where a rig lacks it.
SUBSTITUTES = (("plant_time_us", "host_time"), ("sample_counter", "read_success"),
               ("heartbeat", "device_timeouts"), ("heartbeat_echo", "no_echo_check"))


def role_unit(role: str) -> str:
    """The engineering unit of a role ("" if it has none)."""
    return _UNITS.get(role, "ms" if role.endswith("_ms") else "")


def role_access(role: str, watchdog_signals: Iterable[str] = ()) -> tuple[Access, str] | None:
    """(access, block) of a role, or None if the name is not one."""
    if role in WRITE_ROLES:
        return Access.W, "command"
    if role in READ_ROLES:
        return Access.R, "input"
    if role in CONFIG_ROLES:
        return CONFIG_ROLES[role]
    if role in set(watchdog_signals):
        return Access.RW, "config"
    return None
