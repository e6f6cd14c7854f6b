"""Live telemetry: a WebSocket of decimated frames (with the bench's ``seq``) and status."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse

from .. import deps
from ..apiroute import ApiRoute
from ..auth import require_token, token_ok
from ..telemetry import TelemetryHub

router = APIRouter(route_class=ApiRoute, prefix="/api", tags=["telemetry"])


@router.get("/telemetry/recent", dependencies=[Depends(require_token)],
            summary="The most recent decimated frames (ring buffer; token, as the WebSocket)")
async def recent(hub: deps.HubDep,
                 n: Annotated[int, Query(ge=1, le=5000)] = 500) -> dict[str, Any]:
    # async: a copy of the ring in memory, no worker thread to queue behind
    frames = list(hub.ring)[-n:]
    return {"frames": frames, "last_seq": hub.last_seq}


@router.websocket("/telemetry")
async def telemetry_ws(ws: WebSocket, token: str | None = Query(None),
                       hz: float | None = Query(None, gt=0, le=1000)):
    """Messages: ``{"type": "frames", "msg_seq", "frames": [...]}`` and
    ``{"type": "status", "msg_seq", "status": {...}}``. Needs ``?token=``; ``?hz=`` decimates
    further (the bench sends about 100 Hz)."""
    if not token_ok(ws.app.state.token, token):
        deny = JSONResponse({"detail": "missing or wrong access token (?token=)"}, status_code=401)
        try:
            await ws.send_denial_response(deny)  # HTTP 401 instead of the upgrade
        except RuntimeError:  # server without the denial extension: plain refusal (403)
            await ws.close(code=4401, reason="missing or wrong access token")
        return
    await ws.accept()
    hub: TelemetryHub = ws.app.state.hub
    viewer = hub.subscribe(hz)
    if hub.status is not None:
        viewer.offer({"type": "status", "status": hub.status})

    async def drain_incoming() -> None:
        while True:  # notice a close from the client; ignore what it says
            await ws.receive_text()

    reader = asyncio.create_task(drain_incoming())
    try:
        while not reader.done():
            try:
                msg = await asyncio.wait_for(viewer.queue.get(), timeout=1.0)
            except TimeoutError:
                continue
            await ws.send_json(msg)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        reader.cancel()
        hub.unsubscribe(viewer)
