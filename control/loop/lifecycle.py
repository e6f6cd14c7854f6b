"""The run lifecycle: an experiment's start, its stop, its end, and the hand-off to the log.

A start (:meth:`RunLifecycle._begin_experiment`, in the loop thread, once the state table has
taken ``start``) takes the experiment's scene, controller and settings, chooses the velocity
filter and says which code computes the cycles, opens the run's log (:class:`LogSink`
``begin``) and tells ``on_experiment_start``. A stop writes zero currents for
``release_cycles`` cycles before the run ends (the log shows the brakes let go); the end
(:meth:`RunLifecycle._end_experiment`) makes the summary, closes the log (``end``) and tells
``on_experiment_end``. A fault ends a run the same way, with status ``faulted``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import TYPE_CHECKING

from brakebench.device.protocol import RELEASE, BrakeCommand

from ..controller_settings import apply_settings
from ..estimator import parse_velocity_filter
from ..fme import LABELS
from ..loopstate import LOG_COLUMNS, ExperimentRun, clock_note

if TYPE_CHECKING:
    from collections.abc import Callable

    from brakebench.device.protocol import SensorFrame

    from ..cycle import CycleConfig
    from ..experiment import Experiment
    from .config import LogSink, LoopConfig


class RunLifecycle:
    """The experiment part of :class:`brakebench.control.loop.ControlLoop`."""

    cfg: LoopConfig
    cycle_cfg: CycleConfig
    sink: LogSink | None
    run: ExperimentRun | None
    on_experiment_start: Callable[[str, Experiment, float], None] | None
    on_experiment_end: Callable[[dict], None] | None
    _last_frame: SensorFrame | None

    def _run_cycle_engine(self) -> str:
        """Which code computes the cycles of the experiment being started (its scene and
        controller at the start): the loop's engine, except that the compiled cycle hands a
        controller with a memory or a scene with a guide to the Python one
        (:class:`brakebench.control.cycle.CompiledCycle`)."""
        covers = getattr(self._compute, "covers", None)
        if self.cycle_engine == "compiled" and covers is not None \
                and not covers(self.cycle_cfg, self.walls, self.shapes):
            return "python"
        return self.cycle_engine

    def _begin_experiment(self, exp_id: str, exp: Experiment, numerics: dict | None = None,
                          exp_doc: dict | None = None) -> None:
        """``numerics``: what the bench resolved for this run (plant step, integrator, fidelity
        and their sources), recorded in the metadata and the summary. ``exp_doc``:
        ``exp.to_dict()`` made by the caller (a recording of 10**6 samples takes a while: not
        in the loop thread)."""
        self.walls = tuple(exp.walls)
        self.shapes = tuple(exp.shapes)
        self.cycle_cfg = replace(self.cycle_cfg, controller=exp.controller,
                                 params=apply_settings(self.cycle_cfg.params, exp))
        self._ctl_memory = None
        vf = self.cfg.velocity_filter
        if exp.velocity_filter is not None:
            vf = parse_velocity_filter(exp.velocity_filter)
        if vf != self._est.cfg:  # the start resets the estimator anyway: a new one is the same
            self._est = self._estimator(vf)
        # the loop says which code computes the cycles, whatever the caller claims
        numerics = {"velocity_filter_source": ("experiment" if exp.velocity_filter is not None
                                               else "bench"),
                    **(numerics or {}), "velocity_filter": vf.spec,
                    "control_rate_hz": self.cfg.rate_hz,
                    "cycle_engine": self._run_cycle_engine()}
        run = ExperimentRun(exp_id, exp, overruns0=self.overruns, cycles0=self.cycles)
        run.numerics = numerics
        if self.sink is not None:
            run.log_path = self.sink.begin(exp_id, {"experiment": (
                                                        exp_doc if exp_doc is not None
                                                        else exp.to_dict()),
                                                    "columns": list(LOG_COLUMNS),
                                                    "rate_hz": self.cfg.rate_hz,
                                                    "mode": self.cfg.mode,
                                                    "clock": clock_note(self.cfg.mode),
                                                    "numerics": numerics})
        self.run = run
        if self.on_experiment_start is not None:
            f = self._last_frame
            self.on_experiment_start(exp_id, exp, f.t_s if f else 0.0)

    def _stop_experiment(self, status: str, reason: str) -> None:
        if self.run is not None:
            self.run.stop_status, self.run.stop_reason = status, reason
        self._release_left = self.cfg.release_cycles
        self._cmd = BrakeCommand(RELEASE, self._cmd.heartbeat, enable=True)

    def _end_experiment(self, status: str, reason: str) -> None:
        run = self.run
        if run is None:
            return
        self.run = None
        cycles = run.cycles
        dur = run.t_s
        wall_s = time.time() - run.started_at
        summary = {
            "id": run.experiment_id,
            "status": status,
            "reason": reason,
            "started_at": run.started_at,
            "ended_at": time.time(),
            "duration_s": dur,
            "controller": run.experiment.controller,
            "max_gamma_deg": math.degrees(run.max_gamma_rad),
            "stuck_s": run.stuck_s,
            "stuck_moving_s": run.stuck_moving_s,
            "stop_hits": run.stop_hits,
            "jammed_s": run.jammed_s,
            "jammed_moving_s": run.jammed_moving_s,
            "max_penetration_m": run.max_penetration_m,
            "distance_along_wall_m": run.distance_along_wall_m,
            "achieved_rate_hz": cycles / dur if dur > 0 else 0.0,  # control cycles / plant s
            "wall_time_s": wall_s,
            "overruns": self.overruns - run.overruns0,
            "cycles": cycles,
            "reference_forces_used": [LABELS[j] for j in range(8) if run.seen_bits >> j & 1],
            "log_path": run.log_path,
            "mode": self.cfg.mode,
            "numerics": run.numerics,
        }
        self.last_summary = summary
        self.summaries[run.experiment_id] = summary
        if self.sink is not None:
            try:
                self.sink.end(summary)
            except Exception as exc:  # the log must not take the loop down
                summary["log_error"] = f"{type(exc).__name__}: {exc}"
        if self.on_experiment_end is not None:
            self.on_experiment_end(summary)

