"""Named sets of the experiment document's numerics knobs (``accuracy``)."""

from __future__ import annotations

from typing import Any

#: ``accuracy`` presets: two points on the measured speed-accuracy front (docs/control.md, "§8
#: against the plant step and the integrator", bench/bench_convergence.py). A knob the document
#: (or the command line) sets explicitly wins over the preset. ``default`` leaves every knob at
#: the emulator's and the loop's defaults (lockstep plant step min(period, 1 ms), realtime
#: 0.25 ms). ``reference`` is 0.1 ms, the coarsest step from which every §8 figure that
#: converges at all has converged; finer steps cost more CPU and move the event-driven maxima
#: (max γ, max penetration) only within their spread. There is no ``fast``: the lockstep
#: emulator runs at most one plant step per period, so a coarser preset would be ``default``.
ACCURACY_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "reference": {"plant_step_s": 1e-4, "integrator": "implicit",
                  "velocity_filter": "lowpass:150"},
}
