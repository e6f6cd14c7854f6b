"""Building an emulated rig from the emulator's options: design, scene, fidelity, engine.

:func:`build_rig` is what every way of starting the emulator calls (in-thread, its own process,
a profile, the bench's in-process rig).
"""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path
from typing import Any

from brakebench.control.design import Design, load_design
from brakebench.control.experiment import Fidelity, HandScript, check_fidelity, parse_fidelity
from brakebench.control.model.enums import ENGINES
from brakebench.device import registers as R

from .plant import INTEGRATORS, PlantConfig
from .rig import EmulatedRig, RigOptions
from .scene import Scene, load_scene, scene_from_dict

PLANT_ENGINES = ENGINES


def _scene(script: Any) -> Scene:
    if script is None:
        return Scene()
    if isinstance(script, Scene):
        return script
    if isinstance(script, HandScript):
        return Scene(hand=script, fidelity=Fidelity(level="kinematic"))
    if isinstance(script, dict):
        return scene_from_dict(script)
    return load_scene(script)


def build_rig(
    design: str | Path | Design | None = None,
    mode: str = "lockstep",
    fidelity: Any = None,
    script: Any = None,
    seed: int | None = None,
    plant_step_s: float | None = None,
    lockstep_period_us: int = 1000,
    watchdog_timeout_ms: int = 50,
    lockstep_watchdog: bool = False,
    integrator: str = "implicit",
    regmap: R.RegisterMap = R.DEFAULT_MAP,
    now_s: float | None = None,
    plant_engine: str = "auto",
    test_unit: bool = False,
) -> EmulatedRig:
    scene = _scene(script)
    if design is None:
        design = scene.design if scene.design is not None else "after"
    if isinstance(design, dict):
        from brakebench.control.design import design_from_dict

        design = design_from_dict(design)
    if not isinstance(design, Design):
        design = load_design(str(design))
    fid = (
        scene.fidelity
        if fidelity is None
        else (fidelity if isinstance(fidelity, Fidelity) else parse_fidelity(fidelity))
    )
    # an override may not drop below what the scene needs
    check_fidelity(fid, scene.walls + scene.shapes)
    if seed is not None:
        scene = Scene(scene.hand, fid, scene.walls, seed, scene.design, scene.control_rate_hz,
                      scene.shapes)
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator: must be one of {list(INTEGRATORS)}, got {integrator!r}")
    engine = resolve_engine(plant_engine, mode, scene.hand is not None and fid.level == "rigid")
    opts = RigOptions(
        mode=mode,
        plant_step_s=plant_step_s,
        lockstep_period_us=lockstep_period_us,
        watchdog_timeout_ms=watchdog_timeout_ms,
        lockstep_watchdog=lockstep_watchdog,
        regmap=regmap,
        test_unit=test_unit,
    )
    return EmulatedRig(
        design,
        scene,
        opts,
        PlantConfig(fidelity=fid, integrator=integrator, engine=engine),
        now_s=time.monotonic() if now_s is None else now_s,
    )


def _has_numba() -> bool:
    return importlib.util.find_spec("numba") is not None


def resolve_engine(plant_engine: str, mode: str, moves: bool = True) -> str:
    """``auto``: the compiled step for a realtime plant that moves (rigid, with a hand) where
    numba is installed, else the Python step.

    Lockstep keeps the Python step: its logs are bit-identical on every machine without numba
    (the compiled step computes the same floats, :mod:`brakebench.emulator.kernels.plant`). A
    plant with no hand never leaves rest, where the Python step costs ~1 us (``rest_step``),
    so it does not pay for loading numba (about a second at start-up)."""
    if plant_engine not in PLANT_ENGINES:
        raise ValueError(f"plant_engine: must be one of {list(PLANT_ENGINES)}, "
                         f"got {plant_engine!r}")
    if plant_engine == "auto":
        plant_engine = ("compiled" if mode == "realtime" and moves and _has_numba()
                        else "python")
    elif plant_engine == "compiled" and not _has_numba():
        raise ValueError("plant_engine: 'compiled' needs numba, which is not installed")
    if plant_engine == "compiled":
        from brakebench.jit import compile_notice, compiled, stderr_say

        kp = compiled("brakebench.emulator.kernels.plant")  # imports numba: only here
        with compile_notice("the plant step", (kp.advance, kp.catch_up), 6,
                            stderr_say("emulator")):
            kp.warm_up()  # compiled (or loaded from numba's cache) before the first request
    return plant_engine

