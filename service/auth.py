"""Who may touch the rig: the access token, and the one-controller lock.

* Every mutating request and the WebSocket need the token: ``Authorization: Bearer <token>``
  (or ``X-Bench-Token``; the WebSocket takes ``?token=`` since browsers cannot set its
  headers). Missing or wrong: 401, and nothing changes. Read-only status is open.
* Commands additionally need the control lease: a client takes the lock explicitly
  (``POST /api/control``) and sends the lease back as ``X-Bench-Lease``. Without it: 423.
  Another client may take over only by asking explicitly (``force: true``). The e-stop needs
  the token only: anyone allowed on the bench may stop it.
"""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass

from fastapi import Depends, HTTPException, Request


@dataclass(frozen=True, slots=True)
class Holder:
    lease: str
    client: str
    since: float


class ControlLock:
    def __init__(self) -> None:
        self._holder: Holder | None = None
        self._lock = threading.Lock()

    @property
    def holder(self) -> Holder | None:
        return self._holder

    def take(self, client: str, force: bool = False) -> Holder:
        with self._lock:
            if self._holder is not None and not force:
                since = time.strftime("%H:%M:%S", time.gmtime(self._holder.since))
                raise HTTPException(423, f"the rig is controlled by {self._holder.client!r} "
                                         f"since {since} UTC; send force=true to take over")
            self._holder = Holder(secrets.token_urlsafe(16), client, time.time())
            return self._holder

    def release(self, lease: str | None) -> None:
        with self._lock:
            if self._holder is not None and lease is not None and secrets.compare_digest(
                    lease, self._holder.lease):
                self._holder = None

    def check(self, lease: str | None) -> None:
        h = self._holder
        if h is None:
            raise HTTPException(423, "take the control lock first (POST /api/control)")
        if lease is None or not secrets.compare_digest(lease, h.lease):
            raise HTTPException(423, f"the rig is controlled by {h.client!r}; watch, or take "
                                     "the lock with POST /api/control and force=true")


def token_ok(expected: str, given: str | None) -> bool:
    return given is not None and secrets.compare_digest(given.encode(), expected.encode())


def request_token(request: Request) -> str | None:
    auth = request.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return request.headers.get("x-bench-token")


def require_token(request: Request) -> None:
    if not token_ok(request.app.state.token, request_token(request)):
        raise HTTPException(401, "missing or wrong access token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})


def require_control(request: Request, _: None = Depends(require_token)) -> None:
    request.app.state.control.check(request.headers.get("x-bench-lease"))
