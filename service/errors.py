"""Exception handlers: every bad input becomes HTTP 422 naming the field and the allowed range.

Body shape (the same as FastAPI's own validation errors, plus ``field``)::

    {"detail": [{"loc": ["body", "walls[0].stiffness_n_per_m"], "msg": "...",
                 "type": "value_error"}],
     "field": "walls[0].stiffness_n_per_m"}

FastAPI's own request validation errors (types, ranges, unknown fields of the fixed-shape
bodies, path and query parameters) get the same ``field``; the offending ``input`` is not
echoed back (it may be a megabyte), the constraint (``ctx``, e.g. ``{"le": 1000}``) is.
"""

from __future__ import annotations

import errno
import math
import sqlite3
from typing import Any

from brakebench.control.experiment import ExperimentError
from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount

from .bench import BenchRefused
from .store import Conflict, NotFound

_PARTS = ("body", "query", "path", "header", "cookie")


def _field_of(exc: ValueError) -> str:
    if isinstance(exc, ExperimentError):
        return exc.field
    msg = str(exc)
    head = msg.split(":", 1)[0]
    return head if ":" in msg and " " not in head.strip() else "body"


def field_name(loc: tuple | list) -> str:
    """``("body", "walls", 0, "point_m")`` → ``walls[0].point_m`` (the style of our messages)."""
    parts = list(loc[1:] if loc and loc[0] in _PARTS else loc)
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out or (str(loc[0]) if loc else "body")


def _plain(v: Any) -> Any:
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    return str(v)


MAX_MSG = 600  #: characters; a message quoting a huge input is cut


def unprocessable(field: str, msg: str) -> JSONResponse:
    if not field.strip():  # e.g. a document with a key "" or " "
        field, msg = "body", f"body: field {field!r}{msg}"
    field, msg = field[:200], (msg if len(msg) <= MAX_MSG else msg[:MAX_MSG] + " …")
    return JSONResponse(status_code=422, content={
        "detail": [{"loc": ["body", field], "msg": msg, "type": "value_error"}], "field": field})


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route takes at this path (a 405 from the router names only the first
    route's: ``GET`` for ``/api/walls``, which takes ``POST`` too). Mounted static files say
    their own; [] then."""
    scope = request.scope
    # inside a mount the scope's root_path has grown: match from the application's root
    base = {**scope, "root_path": scope.get("app_root_path", scope.get("root_path", ""))}
    routes = [r for r in request.app.router.routes if not isinstance(r, Mount)]
    return [m for m in _METHODS
            if any(r.matches({**base, "method": m})[0] is Match.FULL for r in routes)]


def install(app: FastAPI) -> None:
    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 405 and (allow := allowed_methods(request)):
            exc = StarletteHTTPException(405, exc.detail,
                                         headers={**(exc.headers or {}),
                                                  "Allow": ", ".join(allow)})
        return await http_exception_handler(request, exc)

    @app.exception_handler(ValueError)
    async def _value_error(request: Request, exc: ValueError):
        return unprocessable(_field_of(exc), str(exc))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        detail = []
        for e in exc.errors():
            item: dict[str, Any] = {"loc": [_plain(p) for p in e.get("loc", ())],
                                    "msg": str(e.get("msg", "invalid")),
                                    "type": str(e.get("type", "value_error"))}
            if isinstance(e.get("ctx"), dict):
                item["ctx"] = {str(k): _plain(v) for k, v in e["ctx"].items()}
            detail.append(item)
        field = field_name(detail[0]["loc"]) if detail else "body"
        return JSONResponse(status_code=422, content={"detail": detail, "field": field})

    @app.exception_handler(BenchRefused)
    async def _refused(request: Request, exc: BenchRefused):
        return JSONResponse(status_code=409, content={"detail": f"bench refused: {exc}"})

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict):
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound):
        return JSONResponse(status_code=404,
                            content={"detail": f"no experiment {short(exc.args[0])}"})

    @app.exception_handler(sqlite3.OperationalError)
    async def _db_error(request: Request, exc: sqlite3.OperationalError):
        return _storage_error(exc)

    @app.exception_handler(OSError)
    async def _os_error(request: Request, exc: OSError):
        return _storage_error(exc)


MAX_ECHO = 60  #: characters of a client-supplied value quoted back in an error


def short(value: Any) -> str:
    """``repr`` of a client-supplied value, cut to :data:`MAX_ECHO` characters."""
    r = repr(value)
    return r if len(r) <= MAX_ECHO else r[:MAX_ECHO] + "…"


def disk_full(exc: BaseException) -> bool:
    if isinstance(exc, sqlite3.OperationalError):
        return "full" in str(exc).lower()  # SQLITE_FULL: "database or disk is full"
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def _storage_error(exc: BaseException) -> JSONResponse:
    """507 for a full disk (nothing was changed: the store commits before the bench is told),
    503 for another storage failure; the reason in words, never a bare 500."""
    if disk_full(exc):
        return JSONResponse(status_code=507, content={
            "detail": f"disk full: the change was not saved and not applied ({exc})"})
    return JSONResponse(status_code=503, content={
        "detail": f"storage unavailable: the change was not saved ({type(exc).__name__}: {exc})"})
