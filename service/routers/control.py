"""The one-controller lock: take it explicitly, release it, see who holds it."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request

from ..apiroute import LOCKED, ApiRoute
from ..auth import require_token
from ..schemas import ControlIn, ControlState, Lease

router = APIRouter(route_class=ApiRoute, prefix="/api", tags=["control"])


@router.get("/control", response_model=ControlState, summary="Who controls the rig")
async def get_control(request: Request) -> ControlState:
    lock = request.app.state.control
    h = lock.holder
    return ControlState(held=h is not None, client=h and h.client, since=h and h.since,
                        expires_in_s=h and h.expires_in_s(), ttl_s=lock.ttl_s)


@router.post("/control", response_model=Lease, dependencies=[Depends(require_token)],
             responses=LOCKED,
             summary="Take the control lock (or renew it); send the lease back as "
                     "X-Bench-Lease")
def take_control(body: ControlIn, request: Request) -> Lease:
    """The holder asking again (same client, or its lease in X-Bench-Lease) renews its lease:
    a lease lapses ``ttl_s`` after its last use (this call or a command sent with it)."""
    lock = request.app.state.control
    h = lock.take(body.client, body.force, request.headers.get("x-bench-lease"))
    return Lease(lease=h.lease, client=h.client, since=h.since, ttl_s=lock.ttl_s,
                 expires_in_s=h.expires_in_s())


@router.get("/token", status_code=204, dependencies=[Depends(require_token)],
            summary="Check the access token: 204 if right, 401 if missing or wrong")
async def check_token() -> None:
    """For a page that cannot see why its WebSocket was refused (browsers hide the status)."""


@router.delete("/control", status_code=204, dependencies=[Depends(require_token)],
               responses=LOCKED, summary="Release the lock (with the lease that holds it)")
def release_control(request: Request) -> None:
    request.app.state.control.release(request.headers.get("x-bench-lease"))
