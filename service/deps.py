"""Dependencies the routers ask for; tests swap the objects on ``app.state`` (or the client
factory given to :func:`service.app.create_app`)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from .bench import BenchGateway
from .runner import QueueRunner
from .scene import Scene
from .store import Store
from .telemetry import TelemetryHub
from .validation import SceneLimits


def bench(request: Request) -> BenchGateway:
    return request.app.state.bench


def store(request: Request) -> Store:
    return request.app.state.store


def runner(request: Request) -> QueueRunner:
    return request.app.state.runner


def scene(request: Request) -> Scene:
    return request.app.state.scene


def hub(request: Request) -> TelemetryHub:
    return request.app.state.hub


def limits(request: Request) -> SceneLimits:
    return request.app.state.limits


BenchDep = Annotated[BenchGateway, Depends(bench)]
StoreDep = Annotated[Store, Depends(store)]
RunnerDep = Annotated[QueueRunner, Depends(runner)]
SceneDep = Annotated[Scene, Depends(scene)]
HubDep = Annotated[TelemetryHub, Depends(hub)]
LimitsDep = Annotated[SceneLimits, Depends(limits)]
