"""The bench: state, rig, loop statistics; arm, disarm, reset fault, e-stop."""

from __future__ import annotations

from typing import Any

from brakebench.control.model.limits import limits_doc
from fastapi import APIRouter, Depends, Request

from brakebench import __version__

from .. import deps
from ..apiroute import CONFLICT, ApiRoute
from ..auth import require_control, require_token
from ..bench import BenchGateway, BenchRefused

router = APIRouter(route_class=ApiRoute, prefix="/api", tags=["bench"])


async def _status(bench: BenchGateway) -> dict[str, Any]:
    # Reads are served from a status at most 100 ms old (the telemetry hub refreshes it five
    # times a second), so many viewers cost the bench process nothing; a command clears it.
    st = bench.cached_status(max_age_s=0.1)
    if st is None:
        try:
            st = await bench.fresh_status()
        except BenchRefused as exc:  # the bench process is gone: say so, and what is done
            return {"state": "unavailable", "fault": str(exc), "rig": {}, "loop": {},
                    "experiment": None, "walls": [], "shapes": [], "reset_blocker": None,
                    **{k: fn() for k, fn in bench.extra_status.items()}}
    return st


@router.get("/bench", summary="Bench state, fault, rig, loop statistics, current experiment")
async def get_bench(bench: deps.BenchDep) -> dict[str, Any]:
    return await _status(bench)


@router.get("/bench/rig", summary="Rig connection")
async def get_rig(bench: deps.BenchDep) -> dict[str, Any]:
    return (await _status(bench)).get("rig") or {}


@router.get("/bench/loop", summary="Loop statistics: achieved rate, lateness, overruns")
async def get_loop(bench: deps.BenchDep) -> dict[str, Any]:
    return (await _status(bench)).get("loop") or {}


def _after(bench: BenchGateway, method: str) -> dict[str, Any]:
    bench.command(method)
    return bench.status()


@router.post("/bench/arm", dependencies=[Depends(require_control)], responses=CONFLICT,
             summary="Arm the bench")
def arm(bench: deps.BenchDep) -> dict[str, Any]:
    return _after(bench, "arm")


@router.post("/bench/disarm", dependencies=[Depends(require_control)], responses=CONFLICT,
             summary="Disarm")
def disarm(bench: deps.BenchDep) -> dict[str, Any]:
    return _after(bench, "disarm")


@router.post("/bench/reset-fault", dependencies=[Depends(require_control)], responses=CONFLICT,
             summary="Clear a latched fault (the bench returns to idle)")
def reset_fault(bench: deps.BenchDep) -> dict[str, Any]:
    return _after(bench, "reset_fault")


@router.post("/bench/estop", dependencies=[Depends(require_token)], responses=CONFLICT,
             summary="E-stop: release the brakes at once, from any state (token only, no lock)")
def estop(request: Request, bench: deps.BenchDep) -> dict[str, Any]:
    bench.estop()
    request.app.state.runner.stop_queue()
    request.app.state.runner.note = "queue stopped: e-stop"
    return bench.status()


@router.get("/info", summary="Software version, design, profile, limits")
async def info(request: Request) -> dict[str, Any]:
    cfg = request.app.state.config
    lim = request.app.state.limits
    return {
        "version": __version__,
        "rig": cfg.rig,
        "profile": cfg.profile,
        "design": lim.design.to_dict(),
        "wall_stiffness_max_n_per_m": lim.wall_stiffness_max_n_per_m,
        # every range the page checks input against (control/model/limits.py), with this
        # bench's stiffness limit and whose it is
        "limits": {**limits_doc(), "wall_stiffness_max_n_per_m": lim.wall_stiffness_max_n_per_m,
                   "wall_stiffness_source": lim.wall_stiffness_source},
    }
