"""The bench process's emulator child: one ``python -m emulator`` per scene.

The emulated hand script is part of the plant, so an experiment that brings its own ``hand``
gets a fresh emulator started with that document as its script (written under
``data_dir/emulator/``). Uses only :func:`emulator.server.spawn_emulator_process`.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

_counter = itertools.count()


class EmulatorProcess:
    def __init__(self, handle):
        self._h = handle
        self.port: int = handle.port
        self.pid: int = handle.pid

    @classmethod
    def start(cls, design: str | dict, scene_doc: dict | None, mode: str, rate_hz: float,
              data_dir: Path, options: dict | None = None) -> EmulatorProcess:
        from emulator.server import spawn_emulator_process

        d = Path(data_dir) / "emulator"
        d.mkdir(parents=True, exist_ok=True)
        n = next(_counter)
        if isinstance(design, dict):
            p = d / f"design-{n}.json"
            p.write_text(json.dumps(design))
            design = str(p)
        script = None
        if scene_doc is not None:
            p = d / f"scene-{n}.json"
            p.write_text(json.dumps(scene_doc))
            script = str(p)
        h = spawn_emulator_process(design=design, mode=mode, script=script,
                                   lockstep_period_us=max(10, round(1e6 / rate_hz)),
                                   **(options or {}))
        return cls(h)

    def inject(self, **faults) -> None:
        self._h.inject(**faults)

    def stop(self) -> None:
        self._h.stop()
