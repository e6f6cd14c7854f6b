"""Dependencies the routers ask for; tests swap the objects on ``app.state`` (or the client
factory given to :func:`brakebench.service.app.create_app`).

They are ``async``: FastAPI runs a plain ``def`` dependency in its thread pool, and each such
hop cost ~0.15–0.2 ms of CPU per request (measured: an endpoint with three sync
dependencies 1.0–1.1 ms, with three async ones 0.52–0.55 ms) for what is an attribute lookup.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from .bench import BenchGateway
from .readcache import ReadCache
from .runner import QueueRunner
from .scene import Scene
from .store import Store
from .telemetry import TelemetryHub
from .validation import SceneLimits

#: experiment ids as :func:`brakebench.service.store.new_id` makes them (e.g.
#``20261214-043656-010a95``)
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$"
ExperimentId = Annotated[str, Path(description="an experiment id, as returned when it was "
                                             "queued (letters, digits, '-', '_'; at most 64)",
                                 max_length=64, pattern=ID_PATTERN)]


async def bench(request: Request) -> BenchGateway:
    return request.app.state.bench


async def store(request: Request) -> Store:
    return request.app.state.store


async def cache(request: Request) -> ReadCache:
    return request.app.state.cache


async def runner(request: Request) -> QueueRunner:
    return request.app.state.runner


async def scene(request: Request) -> Scene:
    return request.app.state.scene


async def hub(request: Request) -> TelemetryHub:
    return request.app.state.hub


async def limits(request: Request) -> SceneLimits:
    return request.app.state.limits


BenchDep = Annotated[BenchGateway, Depends(bench)]
StoreDep = Annotated[Store, Depends(store)]
CacheDep = Annotated[ReadCache, Depends(cache)]
RunnerDep = Annotated[QueueRunner, Depends(runner)]
SceneDep = Annotated[Scene, Depends(scene)]
HubDep = Annotated[TelemetryHub, Depends(hub)]
LimitsDep = Annotated[SceneLimits, Depends(limits)]
