"""Reports and replays of finished experiments.

* ``GET /api/experiments/{eid}/report`` — the report's figures (drawn on first request, then
  cached beside the log until the log changes; :mod:`brakebench.report.cache`), and
  ``GET /api/experiments/{eid}/report/{name}.png`` each figure. Token as for log downloads
  (header or ``?token=``). Drawing runs in the analysis worker process
  (:mod:`brakebench.service.heavywork`, its admission limit included), never on the event loop
  or in the bench.
* ``POST /api/experiments/{eid}/replay`` — the run again in lockstep under another design,
  controller or scene (:mod:`brakebench.runtime.replay`); token and control lease, as every
  change. Answers at once (202) with the new record's id; the record is ``running`` until the
  replay ends.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Any, Literal

from brakebench.control.experiment import CONTROLLERS
from fastapi import APIRouter, Body, Depends, HTTPException, Request
from fastapi.responses import FileResponse
from pydantic import Field

from .. import deps
from ..apiroute import CONFLICT, ApiRoute
from ..auth import require_control, require_download_token
from ..schemas import Strict

router = APIRouter(route_class=ApiRoute, prefix="/api/experiments", tags=["reports"])
TOKEN_401 = {401: {"description": "missing or wrong access token"}}
FIGURE_NAMES = ("path", "forces", "gamma", "reference", "intervals")


async def _report(eid: str, request: Request, store) -> tuple[dict[str, Any], Any]:
    from brakebench.report.cache import cached_index, report_dir, report_index

    rec = await asyncio.to_thread(store.get, eid)
    if rec["status"] in ("queued", "running"):
        raise HTTPException(409, f"experiment {eid} is {rec['status']}; its report needs a "
                                 "finished run")
    log_dir = request.app.state.config.data_dir / "logs" / eid
    try:
        idx = await asyncio.to_thread(cached_index, log_dir)
    except FileNotFoundError:
        raise HTTPException(404, f"experiment {eid} has no log ({rec['status']}: "
                                 f"{rec['reason']})") from None
    if idx is not None:
        return {**idx, "cached": True}, report_dir(log_dir)
    heavy = request.app.state.heavy
    if heavy.inflight >= heavy.limit:
        heavy.refused += 1
        raise HTTPException(429, f"analysis busy: {heavy.inflight} requests in progress (at "
                                 f"most {heavy.limit}); retry shortly",
                            headers={"Retry-After": "1"})
    heavy.inflight += 1
    try:
        body = await heavy.run(report_index, str(log_dir))
    except FileNotFoundError:
        raise HTTPException(404, f"experiment {eid} has no log") from None
    finally:
        heavy.inflight -= 1
    return json.loads(body), report_dir(log_dir)


@router.get("/{eid}/report", dependencies=[Depends(require_download_token)],
            responses={**TOKEN_401, **CONFLICT},
            summary="The report of a finished experiment: its figures (token)",
            description="Drawn on the first request (a few seconds), then served from the "
                        "cache beside the log. Each figure: `url` (GET it with the token). "
                        "Queued or running: 409; no log: 404; analysis busy: 429.")
async def report(eid: deps.ExperimentId, request: Request,
                 store: deps.StoreDep) -> dict[str, Any]:
    idx, _ = await _report(eid, request, store)
    return {"id": eid, "cached": idx["cached"], "label": idx.get("label"),
            "figures": [{"name": f["name"], "title": f["title"],
                         "url": f"/api/experiments/{eid}/report/{f['name']}.png"}
                        for f in idx["figures"]]}


@router.get("/{eid}/report/{name}.png", dependencies=[Depends(require_download_token)],
            responses={**TOKEN_401, **CONFLICT, 200: {"content": {"image/png": {}}}},
            summary="One figure of the report, PNG (token)")
async def report_png(eid: deps.ExperimentId, name: str, request: Request,
                     store: deps.StoreDep):
    if name not in FIGURE_NAMES:
        raise ValueError(f"name: must be one of {', '.join(FIGURE_NAMES)}, got {name[:40]!r}")
    idx, d = await _report(eid, request, store)
    f = next(f for f in idx["figures"] if f["name"] == name)
    return FileResponse(d / f["file"], media_type="image/png", filename=f"{eid}-{name}.png",
                        content_disposition_type="inline")


class ReplayIn(Strict):
    mode: Literal["force", "intent"] = Field(
        description="force: the recorded hand force, open loop; intent: the operator's target "
                    "through the impedance hand (the source's script, or inferred)")
    design: Literal["before", "after"] | None = Field(
        None, description="built-in design to replay on (default: the source's)")
    controller: Literal[CONTROLLERS] | None = Field(  # type: ignore[valid-type]
        None, description="default: the source's")
    intent_from: Literal["auto", "script", "log"] = "auto"
    walls: list[dict[str, Any]] | None = Field(
        None, max_length=16, description="walls instead of the source's (experiment document "
                                         "form); default: the source's scene")


@router.post("/{eid}/replay", status_code=202, dependencies=[Depends(require_control)],
             responses=CONFLICT,
             summary="Replay a finished run under another design, controller or scene")
def replay(eid: deps.ExperimentId, body: Annotated[ReplayIn, Body()],
           request: Request, store: deps.StoreDep, bench: deps.BenchDep) -> dict[str, Any]:
    st = bench.cached_status(max_age_s=2.0) or {}
    if st.get("state") in ("running", "stopping"):
        raise HTTPException(409, "the bench is running an experiment; replay when it is done")
    return request.app.state.replays.start(eid, body.mode, body.design, body.controller,
                                           body.intent_from, body.walls)
