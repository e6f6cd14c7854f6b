"""The bench service: a thin FastAPI layer over :class:`brakebench.runtime.client.BenchClient`.

Routers per resource live in :mod:`brakebench.service.routers`; request/response schemas in
:mod:`brakebench.service.schemas`; the queue and history in SQLite
(:mod:`brakebench.service.store`); the queue runner in :mod:`brakebench.service.runner`; the live
telemetry fan-out in :mod:`brakebench.service.telemetry`. :func:`brakebench.service.app.create_app`
builds the application.
"""
