"""Experiments: queue (validated), list, reorder, remove, cancel, run now; the history.

A document is validated when queued (422 naming the field) and again just before it runs.
The read endpoints answer from :mod:`brakebench.service.readcache` (encoded once per store change).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Query, Response

from .. import deps
from ..apiroute import CONFLICT, ApiRoute
from ..auth import require_control
from ..bench import BenchGateway
from ..readcache import Encoded, queue_body, with_progress
from ..schemas import EXPERIMENT_EXAMPLE, Experiment, MoveIn, QueueState
from ..validation import check_experiment

router = APIRouter(route_class=ApiRoute, prefix="/api", tags=["experiments"])

DocBody = Body(description="an experiment document (see control.experiment)",
               examples=[EXPERIMENT_EXAMPLE])


def _json(body: bytes) -> Response:
    return Response(body, media_type="application/json")


def _encoded(enc: Encoded, bench: BenchGateway) -> bytes:
    """The record's JSON; a running one with its progress, from the status the telemetry hub
    refreshes (no call into the bench here)."""
    if enc.rec["status"] != "running":
        return enc.body
    cur = (bench.cached_status(max_age_s=1.0) or {}).get("experiment") or {}
    return with_progress(enc, cur.get("progress") if cur.get("id") == enc.rec["id"] else None)


@router.post("/experiments/validate", summary="Check a document without queuing it")
def validate(doc: Annotated[dict[str, Any], DocBody],
             limits: deps.LimitsDep) -> dict[str, Any]:
    check_experiment(doc, limits)
    return {"ok": True}


@router.post("/experiments", response_model=Experiment, status_code=201,
             dependencies=[Depends(require_control)], summary="Queue an experiment")
def queue_experiment(doc: Annotated[dict[str, Any], DocBody], store: deps.StoreDep,
                     limits: deps.LimitsDep) -> dict[str, Any]:
    doc = check_experiment(doc, limits)
    return store.add(doc, str(doc.get("name", "experiment")))


@router.get("/experiments", response_model=list[Experiment],
            summary="History: finished and running experiments, newest first")
async def history(cache: deps.CacheDep, bench: deps.BenchDep,
                  limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> Response:
    recs = await cache.history(limit)
    return _json(b"[" + b",".join(_encoded(e, bench) for e in recs) + b"]")


@router.get("/experiments/{eid}", response_model=Experiment,
            summary="One experiment: status, reason, start/end, summary, progress")
async def get_experiment(eid: deps.ExperimentId, cache: deps.CacheDep,
                         bench: deps.BenchDep) -> Response:
    return _json(_encoded(await cache.record(eid), bench))


@router.delete("/experiments/{eid}", status_code=204, dependencies=[Depends(require_control)],
               responses=CONFLICT,
               summary="Remove a queued or finished experiment record")
def remove(eid: deps.ExperimentId, store: deps.StoreDep) -> None:
    store.remove(eid)


@router.post("/experiments/{eid}/move", response_model=list[Experiment],
             dependencies=[Depends(require_control)], responses=CONFLICT,
             summary="Reorder: move to a queue index")
def move(eid: deps.ExperimentId, body: MoveIn, store: deps.StoreDep) -> list[dict[str, Any]]:
    return store.move(eid, body.to)


@router.post("/experiments/{eid}/cancel", dependencies=[Depends(require_control)],
             responses=CONFLICT,
             summary="Cancel a queued experiment, or stop a running one (recorded as stopped)")
def cancel(eid: deps.ExperimentId, runner: deps.RunnerDep) -> dict[str, str]:
    return {"id": eid, "status": runner.cancel(eid)}


@router.post("/experiments/{eid}/run", dependencies=[Depends(require_control)],
             responses=CONFLICT,
             summary="Run this queued experiment now (arms an idle bench)")
def run_now(eid: deps.ExperimentId, runner: deps.RunnerDep) -> dict[str, str]:
    runner.run_now(eid)
    return {"id": eid, "status": "starting"}


@router.get("/queue", response_model=QueueState, summary="The queue, in running order")
async def get_queue(cache: deps.CacheDep, runner: deps.RunnerDep,
                    bench: deps.BenchDep) -> Response:
    cur, items = await cache.queue()
    return _json(queue_body(runner.queue_running, runner.note,
                            _encoded(cur, bench) if cur else None, items))


@router.post("/queue/start", dependencies=[Depends(require_control)], responses=CONFLICT,
             summary="Run the queued experiments one after another")
def start_queue(runner: deps.RunnerDep) -> dict[str, bool]:
    runner.start_queue()
    return {"running": True}


@router.post("/queue/stop", dependencies=[Depends(require_control)],
             summary="Start nothing new (the running experiment finishes)")
def stop_queue(runner: deps.RunnerDep) -> dict[str, bool]:
    runner.stop_queue()
    return {"running": False}


@router.post("/experiments/current/stop", dependencies=[Depends(require_control)],
             responses=CONFLICT,
             summary="Stop the running experiment now (recorded as stopped)")
def stop_current(runner: deps.RunnerDep) -> dict[str, Any]:
    return {"id": runner.stop_current()}
