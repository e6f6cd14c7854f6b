"""The FastAPI application: :func:`create_app`.

The ``lifespan`` locks the data directory (one service per directory), resolves the token,
opens the store (marking runs left ``running`` by a dead
service as ``interrupted``), spawns the bench process through the client factory (default
:meth:`brakebench.runtime.client.BenchClient.spawn`), pushes the saved scene, starts the queue
runner and the telemetry hub; on shutdown it stops them, and ``BenchClient.close`` releases the
brakes, closes the logs and ends the child processes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from contextlib import asynccontextmanager
from typing import Any

from brakebench.control.design import load_design
from brakebench.device.profile import load_profile, wall_stiffness_limit
from brakebench.web import directory as web_directory
from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from brakebench import __version__

from . import errors
from .auth import ControlLock
from .bench import BenchClientLike, BenchGateway
from .bodylimit import BodyLimit
from .config import ServiceConfig, hold_data_dir, resolve_token
from .heavywork import HeavyGate, HeavyWork
from .hostcheck import HostCheck, allowed_hosts
from .readcache import ReadCache
from .replays import ReplayRunner
from .routers import (
    analysis,
    bench,
    control,
    experiments,
    logs,
    reports,
    shapes,
    telemetry,
    walls,
)
from .runner import QueueRunner
from .scene import Scene
from .store import Store
from .supervisor import BenchSupervisor
from .telemetry import TelemetryHub
from .validation import SceneLimits

log = logging.getLogger("brakebench.service")

ClientFactory = Callable[[ServiceConfig], BenchClientLike]

WEB_DIR = web_directory()  # the page: package data of ``web`` (works from a wheel too)


def spawn_bench(cfg: ServiceConfig) -> BenchClientLike:
    """The production factory: the real bench process (and emulator) via ``BenchClient``."""
    from brakebench.runtime.client import BenchClient

    # The emulated rig stands in for hardware, which does not queue behind the host's other
    # processes, yet as a test double it must never starve them: a realtime emulator runs at
    # SCHED_FIFO 40 on the loop thread's CPU within a CPU budget
    # (brakebench/realtime/scheduling.py).
    return BenchClient.spawn(rig=cfg.rig, design=cfg.design, profile=cfg.profile,
                             emulator_mode=cfg.emulator_mode, data_dir=cfg.data_dir,
                             rate_hz=cfg.rate_hz, emulator_priority="fifo",
                             keep_awake=cfg.keep_awake, idle_rate_hz=cfg.idle_rate_hz,
                             cycle_engine=cfg.cycle_engine,
                             emulator_options=({"plant_engine": cfg.plant_engine}
                                               if cfg.plant_engine != "auto" else None))


def scene_limits(cfg: ServiceConfig) -> SceneLimits:
    """The design, and the bench's wall stiffness limit: the profile's
    ``wall_stiffness_max_n_per_m`` where it sets one, else the design's
    ``limits.wall_stiffness_max_n_per_m`` (the bench's loop enforces the same)."""
    design = load_design(cfg.design)
    kmax, source = wall_stiffness_limit(load_profile(cfg.profile, design.limits), design)
    return SceneLimits(design=design, wall_stiffness_max_n_per_m=kmax, control_rate_hz=cfg.rate_hz,
                       wall_stiffness_source=source)


def create_app(cfg: ServiceConfig, client_factory: ClientFactory | None = None,
               min_free_bytes: int = 50 * 2**20) -> FastAPI:
    factory = client_factory or spawn_bench
    limits = scene_limits(cfg)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        cfg.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        # one service per data directory (``brakebench serve`` has taken it already)
        release_dir = hold_data_dir(cfg.data_dir)
        try:
            async with _serving(app):
                yield
        finally:
            release_dir()

    @asynccontextmanager
    async def _serving(app: FastAPI):
        try:  # research data of one user (the token, the database, the logs)
            cfg.data_dir.chmod(0o700)
        except OSError as exc:
            log.warning("cannot make %s private: %s", cfg.data_dir, exc)
        app.state.token = resolve_token(cfg.data_dir, cfg.token)
        store = Store(cfg.data_dir / "brakebench.sqlite3")  # created 0600
        interrupted = store.recover()
        if interrupted:
            log.warning("marked interrupted after restart: %s", ", ".join(interrupted))
        client = factory(cfg)
        gw = BenchGateway(client)
        scene = Scene(store, gw, limits)
        try:
            scene.push()
        except Exception as exc:  # a refusing bench must not stop the service from starting
            log.warning("could not push the saved walls: %s", exc)
        runner = QueueRunner(store, gw, scene, limits, cfg.data_dir, min_free_bytes)
        hub = TelemetryHub(gw, cfg.telemetry_poll_s, cfg.ring_frames)
        app.state.store, app.state.bench, app.state.scene = store, gw, scene
        app.state.cache = ReadCache(store)
        app.state.runner, app.state.hub = runner, hub
        app.state.interrupted = interrupted
        app.state.heavy = HeavyWork()
        app.state.replays = ReplayRunner(store, cfg.data_dir)
        sup = BenchSupervisor(gw, lambda: factory(cfg), scene)
        app.state.supervisor = sup
        runner.start()
        hub.start()
        sup.start()
        try:
            yield
        finally:
            sup.stop()
            app.state.heavy.close()
            await hub.stop()
            runner.shutdown()
            try:
                gw.close()  # brakes released, logs closed, child processes gone
            finally:
                store.close()

    app = FastAPI(title="brakebench", version=__version__, lifespan=lifespan,
                  description="Operate a passive-haptics rig: bench state, walls, experiments, "
                              "telemetry, logs, passive-FME analysis. Mutating requests need "
                              "`Authorization: Bearer <token>` and the control lease "
                              "`X-Bench-Lease` (POST /api/control). Log downloads "
                              "(`/api/experiments/{eid}/log.*`, research data) need the token "
                              "too, as that header or as `?token=<token>` for a plain link; "
                              "missing or wrong: 401, nothing served. So do recent telemetry "
                              "and the heavy analysis (`POST /api/analysis/fme`, "
                              "`/api/analysis/beta-map`). Read-only status is open (to the "
                              "service's own host names only: other Host headers get 400). "
                              "Bad input: 422 naming the `field` and the allowed range; "
                              "bodies over 2 MiB: 413; a full disk: 507.")
    app.state.config = cfg
    app.state.limits = limits
    app.state.control = ControlLock(cfg.lease_ttl_s)
    app.state.token = cfg.token or ""
    errors.install(app)
    # heavy analysis: token and admission before its large body is read
    app.add_middleware(HeavyGate, get_state=lambda: app.state)
    app.add_middleware(BodyLimit)  # 413 for bodies over 2 MiB, before parsing
    # outermost: a request for another host name (DNS rebinding) reaches nothing
    app.add_middleware(HostCheck, hosts=allowed_hosts(cfg.host))
    for r in (bench, control, walls, shapes, experiments, logs, reports, telemetry, analysis):
        app.include_router(r.router)

    web = cfg.web_dir or WEB_DIR
    if web.is_dir():
        app.mount("/ui", StaticFiles(directory=web, html=True), name="web")

        @app.get("/", include_in_schema=False)
        def root() -> Any:
            return RedirectResponse("/ui/")

        @app.get("/favicon.ico", include_in_schema=False)
        def favicon() -> Any:  # browsers ask for it at the root, whatever the page links
            return RedirectResponse("/ui/favicon.svg")

    return app
