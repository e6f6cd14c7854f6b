"""Exception handlers: every bad input becomes HTTP 422 naming the field and the allowed range.

Body shape (the same as FastAPI's own validation errors, plus ``field``)::

    {"detail": [{"loc": ["body", "walls[0].stiffness_n_per_m"], "msg": "...",
                 "type": "value_error"}],
     "field": "walls[0].stiffness_n_per_m"}
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from control.experiment import ExperimentError

from .bench import BenchRefused
from .store import Conflict, NotFound


def _field_of(exc: ValueError) -> str:
    if isinstance(exc, ExperimentError):
        return exc.field
    msg = str(exc)
    head = msg.split(":", 1)[0]
    return head if ":" in msg and " " not in head.strip() else "body"


def unprocessable(field: str, msg: str) -> JSONResponse:
    return JSONResponse(status_code=422, content={
        "detail": [{"loc": ["body", field], "msg": msg, "type": "value_error"}], "field": field})


def install(app: FastAPI) -> None:
    @app.exception_handler(ValueError)
    async def _value_error(request: Request, exc: ValueError):
        return unprocessable(_field_of(exc), str(exc))

    @app.exception_handler(BenchRefused)
    async def _refused(request: Request, exc: BenchRefused):
        return JSONResponse(status_code=409, content={"detail": f"bench refused: {exc}"})

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict):
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound):
        return JSONResponse(status_code=404, content={"detail": f"no experiment {exc.args[0]!r}"})
