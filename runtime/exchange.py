"""What the in-process value exchange reproduces of a register map, and a lockstep run's
result: shared by the loop's in-process runner (:mod:`.inprocess`) and the fused engine
(:mod:`.fused`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import pyarrow as pa
from brakebench.device.signals import DType

if TYPE_CHECKING:
    from brakebench.emulator.rig import EmulatedRig

_CMD_LAYOUT = (("command", DType.UINT16), ("heartbeat", DType.UINT16),
               *((f"brake{i}_current_cmd_a", DType.UINT16) for i in (1, 2, 3, 4)))
_IN_TYPES = {"status": DType.UINT16, "faults": DType.UINT16, "heartbeat_echo": DType.UINT16,
             "late_steps": DType.UINT32, "sample_counter": DType.UINT32,
             "plant_time_us": DType.UINT32, "force_x_n": DType.FLOAT32,
             "force_y_n": DType.FLOAT32,
             **{f"encoder{i}_counts": DType.INT32 for i in (1, 2, 3, 4)},
             **{f"brake{i}_current_a": DType.UINT16 for i in (1, 2, 3, 4)}}


def _direct_scales(dev_map, rig: EmulatedRig) -> tuple[tuple, tuple] | None:
    """The command and current scales when the map is one the value exchange reproduces
    word for word: the rig's map, its command block one FC23 span of six single-word
    unsigned registers in :data:`_CMD_LAYOUT` order, every input of the type
    :data:`_IN_TYPES` says and only the currents scaled. Else None (the word path)."""
    if tuple(dev_map.signals) != tuple(rig.regmap.signals) or rig._cmd_fast is None \
            or not rig._packer.ok or not dev_map._in_exact:
        return None
    (unit, address, n) = rig._cmd_fast[0]
    sig = [dev_map[name] for name, _ in _CMD_LAYOUT]
    if n != len(sig) or any(s.unit_id != unit or s.address != address + j or s.dtype is not t
                            for j, (s, (_, t)) in enumerate(zip(sig, _CMD_LAYOUT,
                                                                strict=True))):
        return None
    if sig[0].scale != 1.0 or sig[1].scale != 1.0:
        return None
    for name, t in _IN_TYPES.items():
        if name not in dev_map or dev_map[name].dtype is not t or (
                dev_map[name].scale != 1.0 and not name.startswith("brake")):
            return None
    return (tuple(s.scale for s in sig[2:]),
            tuple(dev_map[f"brake{i}_current_a"].scale for i in (1, 2, 3, 4)))


@dataclass
class InProcessResult:
    summary: dict
    #: the loop's figures over the whole run: cycles, overruns, io_errors, faults, …
    loop: dict
    #: the full-rate rows (``rows=True``), else None
    table: pa.Table | None = None
    log_dir: str | None = None
    #: CPU seconds of this process over the run, and wall seconds
    cpu_s: float = 0.0
    wall_s: float = 0.0
