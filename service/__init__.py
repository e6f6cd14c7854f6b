"""The bench service: a thin FastAPI layer over :class:`runtime.client.BenchClient`.

Routers per resource live in :mod:`service.routers`; request/response schemas in
:mod:`service.schemas`; the queue and history in SQLite (:mod:`service.store`); the queue
runner in :mod:`service.runner`; the live telemetry fan-out in :mod:`service.telemetry`.
:func:`service.app.create_app` builds the application.
"""
