"""The route class of every router: JSON bodies parsed strictly, error answers documented.

**Strict JSON.** FastAPI parses a JSON body with ``json.loads``, where the last of two equal
keys wins (a second ``"walls": []`` queued an experiment without its wall) and 3 000 levels of
nesting end in a ``RecursionError`` (400 "There was an error parsing the body"). An
:class:`ApiRoute` with a body parses it first with
:func:`brakebench.control.jsondoc.loads_document`, the command line's reader: a duplicate key
is 422 naming the key, too deep a nesting or broken JSON 422 naming ``body``. The parsed body is
then what the route's own validation sees.

**Documented errors.** Each route's OpenAPI ``responses`` get the answers it can give besides
its own: 401 (and 423, the control lease) for a route behind the token, 404 for a route with a
path parameter (each names an experiment, a wall, a shape or a figure). 409 is listed where a
route says so (:data:`CONFLICT`): the bench or the queue refusing in its state.
"""

from __future__ import annotations

import email.message
from collections.abc import Callable, Coroutine
from typing import Any

from brakebench.control.experiment import ExperimentError
from brakebench.control.jsondoc import loads_document
from fastapi import Request, Response
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute

from .auth import require_control, require_download_token, require_token
from .errors import unprocessable

UNAUTHORIZED = {401: {"description": "missing or wrong access token"}}
LOCKED = {423: {"description": "the control lease is missing or another client's "
                               "(POST /api/control)"}}
NOT_FOUND = {404: {"description": "no such experiment, wall, shape, log or figure"}}
CONFLICT = {409: {"description": "refused in the present state of the bench or the queue "
                                 "(the reason in `detail`)"}}


def _json_content(request: Request) -> bool:
    """The body is JSON by its content type (FastAPI's own rule, strict content type)."""
    value = request.headers.get("content-type")
    if not value:
        return False
    msg = email.message.Message()
    msg["content-type"] = value
    sub = msg.get_content_subtype()
    return msg.get_content_maintype() == "application" and (sub == "json"
                                                            or sub.endswith("+json"))


class _StrictRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_strict_json"):
            self._strict_json = loads_document(await self.body())
        return self._strict_json


def _calls(dep: Dependant) -> set[Any]:
    out = set()
    for d in dep.dependencies:
        if d.call is not None:
            out.add(d.call)
        out |= _calls(d)
    return out


class ApiRoute(APIRoute):
    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, endpoint, **kwargs)
        calls = _calls(self.dependant)
        extra: dict[int | str, Any] = {}
        if calls & {require_token, require_control, require_download_token}:
            extra |= UNAUTHORIZED
        if require_control in calls:
            extra |= LOCKED
        if self.dependant.path_params:
            extra |= NOT_FOUND
        self.responses = {**extra, **(self.responses or {})}

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        if self.body_field is None:  # no body to parse
            return handler

        async def strict(request: Request) -> Response:
            req = _StrictRequest(request.scope, request.receive)
            if _json_content(req) and await req.body():
                try:
                    await req.json()
                except ExperimentError as exc:
                    return unprocessable(exc.field, str(exc))
            return await handler(req)

        return strict
