"""Who may touch the rig: the access token, and the one-controller lock.

* Every mutating request and the WebSocket need the token: ``Authorization: Bearer <token>``
  (or ``X-Bench-Token``; the WebSocket takes ``?token=`` since browsers cannot set its
  headers). Missing or wrong: 401, and nothing changes. Read-only status is open.
* Experiment logs are research data: the downloads (``log.csv``, ``.parquet``, ``.arrow``,
  ``.meta.json`` with the document and summary) need the token too, as a header or as
  ``?token=`` (a plain link in a browser cannot carry a header). Missing or wrong: 401, and
  nothing is served. A token in a URL ends up in histories and logs, so mutating requests
  do not accept it there.
* Commands additionally need the control lease: a client takes the lock explicitly
  (``POST /api/control``) and sends the lease back as ``X-Bench-Lease``. Without it: 423.
  Another client may take over only by asking explicitly (``force: true``). The e-stop needs
  the token only: anyone allowed on the bench may stop it.
* A lease lives ``ttl_s`` (:data:`LEASE_TTL_S` unless the service is configured otherwise)
  after its last use: taking it again, and every command sent with it, renews it. A lease
  not renewed in time lapses, and the lock is free again (a closed tab or a script that died
  does not keep the rig locked). A running experiment is not stopped by a lapsed lease.

Tokens are compared in constant time (:func:`hmac.compare_digest`), and the first credential
presented decides (header, then ``X-Bench-Token``, then ``?token=``): a wrong header is not
rescued by a right query parameter.
"""

from __future__ import annotations

import hmac
import secrets
import threading
import time
from dataclasses import dataclass, replace
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Security
from fastapi.security import APIKeyHeader, APIKeyQuery, HTTPAuthorizationCredentials, HTTPBearer

#: how long a lease lives after its last use [s]: long enough for a background tab whose
#: timers the browser throttles to about once a minute, short enough that a lock left by a
#: closed tab or a dead script frees itself while someone waits
LEASE_TTL_S = 90.0


@dataclass(frozen=True, slots=True)
class Holder:
    lease: str
    client: str
    since: float
    expires: float = 0.0  #: time.monotonic() when the lease lapses unless renewed

    def expires_in_s(self) -> float:
        return max(0.0, self.expires - time.monotonic())


class ControlLock:
    def __init__(self, ttl_s: float = LEASE_TTL_S) -> None:
        self._holder: Holder | None = None
        self._lock = threading.Lock()
        self.ttl_s = float(ttl_s)

    def _live(self) -> Holder | None:
        """The holder, or None once its lease has lapsed (the lock is then free)."""
        h = self._holder
        if h is not None and time.monotonic() >= h.expires:
            self._holder = h = None
        return h

    def _renew(self, h: Holder) -> Holder:
        self._holder = replace(h, expires=time.monotonic() + self.ttl_s)
        return self._holder

    @property
    def holder(self) -> Holder | None:
        with self._lock:
            return self._live()

    def take(self, client: str, force: bool = False, lease: str | None = None) -> Holder:
        """Take the lock. The holder asking again (by its lease, or by its client name, which
        only a token holder can send) gets its own lease back: a double click on "Take
        control" must not lock the page out of itself."""
        with self._lock:
            h = self._live()
            if h is not None and (h.client == client or token_ok(h.lease, lease)):
                return self._renew(h)
            if self._holder is not None and not force:
                since = time.strftime("%H:%M:%S", time.gmtime(self._holder.since))
                raise HTTPException(423, f"the rig is controlled by {self._holder.client!r} "
                                         f"since {since} UTC; take over control to use it "
                                         "(force=true)")
            return self._renew(Holder(secrets.token_urlsafe(16), client, time.time()))

    def release(self, lease: str | None) -> None:
        """Release with the lease that holds the lock; a missing or wrong lease is a 423 (it
        releases nothing, and the caller must know). Nobody holding it: nothing to do."""
        with self._lock:
            if self._live() is None:
                return
            if not token_ok(self._holder.lease, lease):
                raise HTTPException(423, f"the rig is controlled by {self._holder.client!r}; "
                                         "only the lease that holds the lock releases it")
            self._holder = None

    def check(self, lease: str | None) -> None:
        """A command's lease: the holder's, and renewed by the command."""
        with self._lock:
            h = self._live()
            if h is None:
                raise HTTPException(423, "take control first (POST /api/control); a lease "
                                         f"lapses {self.ttl_s:g} s after its last use")
            if not token_ok(h.lease, lease):
                raise HTTPException(423, f"the rig is controlled by {h.client!r}; watch, or "
                                         "take over control (POST /api/control with "
                                         "force=true)")
            self._renew(h)


def token_ok(expected: str, given: str | None) -> bool:
    """Constant-time comparison; ``False`` for a missing token or an unset expected one."""
    return bool(given) and bool(expected) and hmac.compare_digest(
        given.encode("utf-8", "surrogateescape"), expected.encode("utf-8", "surrogateescape"))


# Declared through fastapi.security so the OpenAPI document names the schemes per operation.
_bearer = HTTPBearer(auto_error=False, scheme_name="bearer",
                     description="`Authorization: Bearer <token>` (the access token)")
_header = APIKeyHeader(name="X-Bench-Token", auto_error=False, scheme_name="header",
                       description="the access token in an `X-Bench-Token` header")
_query = APIKeyQuery(name="token", auto_error=False, scheme_name="query",
                     description="the access token as `?token=…` — log downloads only "
                                 "(plain links cannot carry a header)")


def _unauthorized(how: str) -> HTTPException:
    return HTTPException(401, f"missing or wrong access token ({how})",
                         headers={"WWW-Authenticate": "Bearer"})


Bearer = Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)]
Header = Annotated[str | None, Security(_header)]
QueryToken = Annotated[str | None, Security(_query)]


async def require_token(request: Request, bearer: Bearer, header: Header) -> None:
    given = bearer.credentials.strip() if bearer is not None else header
    if not token_ok(request.app.state.token, given):
        raise _unauthorized("Authorization: Bearer <token>")


async def require_download_token(request: Request, bearer: Bearer, header: Header,
                                 query: QueryToken) -> None:
    given = (bearer.credentials.strip() if bearer is not None
             else header if header is not None else query)
    if not token_ok(request.app.state.token, given):
        raise _unauthorized("Authorization: Bearer <token>, or ?token=<token> on a link")


async def require_control(request: Request, _: None = Depends(require_token)) -> None:
    request.app.state.control.check(request.headers.get("x-bench-lease"))
