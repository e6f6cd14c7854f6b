"""The queue and history of experiments, in SQLite (stdlib :mod:`sqlite3`).

One row per experiment; the queue is the set of rows with status ``queued`` ordered by
``position``. Every change is one transaction with ``synchronous=FULL`` in WAL mode, so a
``kill -9`` of the service loses nothing that was acknowledged. On open, rows left ``running``
by a service that died are marked ``interrupted`` (:meth:`Store.recover`).

:attr:`Store.generation` counts committed changes (bumped under the lock, after ``COMMIT``):
readers that keep encoded copies (:mod:`brakebench.service.readcache`) rebuild them only when it
moves. This process is the database's only writer, so the counter sees every change.
"""

from __future__ import annotations

import json
import os
import secrets
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

STATUSES = ("queued", "running", "completed", "stopped", "faulted", "cancelled", "interrupted")
FINAL = ("completed", "stopped", "faulted", "cancelled", "interrupted")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS experiments (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    doc TEXT NOT NULL,
    run_doc TEXT,
    status TEXT NOT NULL,
    position REAL,
    created_at REAL NOT NULL,
    started_at REAL,
    ended_at REAL,
    reason TEXT,
    summary TEXT
);
CREATE INDEX IF NOT EXISTS experiments_status ON experiments(status, position);
CREATE TABLE IF NOT EXISTS kv (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class NotFound(KeyError):
    """No experiment with that id."""


class Conflict(RuntimeError):
    """The experiment's status does not allow the change."""


def new_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + secrets.token_hex(3)


#: bytes kept in reserve next to the database: given up when a commit finds the disk full, so
#: the record of the run that the full disk ended can still be written
RESERVE_BYTES = 4 * 2**20


class Store:
    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        # the queue and history are one user's: the file (and SQLite's -wal and -shm, which
        # take its mode) 0600 from the start
        os.close(os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600))
        os.chmod(self.path, 0o600)
        self.reserve = self.path.with_name(self.path.name + ".reserve")
        self.keep_reserve()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        self._generation = 0

    @property
    def generation(self) -> int:
        """Number of committed changes since open; a reader's copy from an older generation is
        stale."""
        return self._generation

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- helpers -------------------------------------------------------------------------------
    def keep_reserve(self) -> bool:
        """(Re)create the reserve file if it is missing and there is room; True if it exists."""
        if self.reserve.exists():
            return True
        try:
            fd = os.open(self.reserve, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError:
            return False
        try:
            os.posix_fallocate(fd, 0, RESERVE_BYTES)
            return True
        except OSError:
            os.close(fd)
            fd = -1
            self.reserve.unlink(missing_ok=True)
            return False
        finally:
            if fd >= 0:
                os.close(fd)

    def _tx(self, fn):
        try:
            return self._tx_once(fn)
        except sqlite3.OperationalError as exc:
            # a full disk: give up the reserve once and try again (the change was rolled back)
            if "full" not in str(exc).lower() or not self.reserve.exists():
                raise
            self.reserve.unlink(missing_ok=True)
            return self._tx_once(fn)

    def _tx_once(self, fn):
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                out = fn(self._db)
                self._db.execute("COMMIT")
            except BaseException:
                # SQLITE_FULL rolls the transaction back by itself: a second ROLLBACK would
                # raise "no transaction is active" and hide the real error
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise
            self._generation += 1  # still under the lock: a read sees the change and the bump
            return out

    @staticmethod
    def _row(r: sqlite3.Row) -> dict[str, Any]:
        d = dict(r)
        d["doc"] = json.loads(d["doc"])
        d["run_doc"] = json.loads(d["run_doc"]) if d["run_doc"] else None
        d["summary"] = json.loads(d["summary"]) if d["summary"] else None
        return d

    # -- recovery ------------------------------------------------------------------------------
    def recover(self) -> list[str]:
        """Mark experiments left ``running`` by a dead service as ``interrupted``; their ids."""

        def fn(db):
            ids = [r["id"] for r in db.execute("SELECT id FROM experiments WHERE status='running'")]
            db.execute(
                "UPDATE experiments SET status='interrupted', ended_at=?, position=NULL, "
                "reason='the service stopped while the experiment was running' "
                "WHERE status='running'", (time.time(),))
            return ids

        return self._tx(fn)

    # -- queue ---------------------------------------------------------------------------------
    def add(self, doc: dict, name: str) -> dict[str, Any]:
        eid = new_id()

        def fn(db):
            top = db.execute(
                "SELECT MAX(position) FROM experiments WHERE status='queued'").fetchone()[0]
            db.execute(
                "INSERT INTO experiments (id, name, doc, status, position, created_at) "
                "VALUES (?, ?, ?, 'queued', ?, ?)",
                (eid, name, json.dumps(doc), (top or 0.0) + 1.0, time.time()))

        self._tx(fn)
        return self.get(eid)

    def add_running(self, doc: dict, name: str) -> dict[str, Any]:
        """A record that is ``running`` from the start (a replay, run beside the queue): never
        queued, so the queue runner cannot pick it up."""
        eid = new_id()
        now = time.time()

        def fn(db):
            db.execute(
                "INSERT INTO experiments (id, name, doc, run_doc, status, created_at, "
                "started_at) VALUES (?, ?, ?, ?, 'running', ?, ?)",
                (eid, name, json.dumps(doc), json.dumps(doc), now, now))

        self._tx(fn)
        return self.get(eid)

    def get(self, eid: str) -> dict[str, Any]:
        with self._lock:
            r = self._db.execute("SELECT * FROM experiments WHERE id=?", (eid,)).fetchone()
        if r is None:
            raise NotFound(eid)
        return self._row(r)

    def queue(self) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM experiments WHERE status='queued' ORDER BY position, created_at"
            ).fetchall()
        return [self._row(r) for r in rows]

    def history(self, limit: int = 100) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM experiments WHERE status!='queued' "
                "ORDER BY COALESCE(started_at, created_at) DESC LIMIT ?", (limit,)).fetchall()
        return [self._row(r) for r in rows]

    def running(self) -> dict[str, Any] | None:
        with self._lock:
            r = self._db.execute("SELECT * FROM experiments WHERE status='running'").fetchone()
        return self._row(r) if r else None

    def move(self, eid: str, to_index: int) -> list[dict[str, Any]]:
        """Move a queued experiment to index ``to_index`` of the queue (clamped)."""

        def fn(db):
            ids = [r["id"] for r in db.execute(
                "SELECT id FROM experiments WHERE status='queued' ORDER BY position, created_at")]
            if eid not in ids:
                st = db.execute("SELECT status FROM experiments WHERE id=?", (eid,)).fetchone()
                if st is None:
                    raise NotFound(eid)
                raise Conflict(f"experiment {eid} is {st['status']}, only queued ones can be moved")
            ids.remove(eid)
            ids.insert(max(0, min(to_index, len(ids))), eid)
            for i, x in enumerate(ids):
                db.execute("UPDATE experiments SET position=? WHERE id=?", (float(i + 1), x))

        self._tx(fn)
        return self.queue()

    def remove(self, eid: str) -> None:
        """Delete a queued (or finished) experiment record; a running one cannot be removed."""

        def fn(db):
            st = db.execute("SELECT status FROM experiments WHERE id=?", (eid,)).fetchone()
            if st is None:
                raise NotFound(eid)
            if st["status"] == "running":
                raise Conflict(f"experiment {eid} is running; cancel it first")
            db.execute("DELETE FROM experiments WHERE id=?", (eid,))

        self._tx(fn)

    def cancel_queued(self, eid: str) -> bool:
        """Cancel a queued experiment. False if it is not queued (e.g. running)."""

        def fn(db):
            st = db.execute("SELECT status FROM experiments WHERE id=?", (eid,)).fetchone()
            if st is None:
                raise NotFound(eid)
            if st["status"] != "queued":
                return False
            db.execute("UPDATE experiments SET status='cancelled', position=NULL, ended_at=?, "
                       "reason='cancelled before it ran' WHERE id=?", (time.time(), eid))
            return True

        return self._tx(fn)

    # -- runs ----------------------------------------------------------------------------------
    def mark_running(self, eid: str, run_doc: dict) -> None:
        def fn(db):
            st = db.execute("SELECT status FROM experiments WHERE id=?", (eid,)).fetchone()
            if st is None:
                raise NotFound(eid)
            if st["status"] != "queued":
                raise Conflict(f"experiment {eid} is {st['status']}, not queued")
            db.execute("UPDATE experiments SET status='running', position=NULL, started_at=?, "
                       "run_doc=? WHERE id=?", (time.time(), json.dumps(run_doc), eid))

        self._tx(fn)

    def finish(self, eid: str, status: str, reason: str | None,
               summary: dict[str, Any] | None = None, run_doc: dict | None = None) -> None:
        """End an experiment (from queued or running) in one transaction."""
        if status not in FINAL:
            raise ValueError(f"status: must be one of {FINAL}, got {status!r}")

        def fn(db):
            db.execute("UPDATE experiments SET status=?, position=NULL, ended_at=?, reason=?, "
                       "summary=?, run_doc=COALESCE(?, run_doc) WHERE id=?",
                       (status, time.time(), reason,
                        json.dumps(summary, default=str) if summary is not None else None,
                        json.dumps(run_doc) if run_doc is not None else None, eid))

        self._tx(fn)

    # -- key/value -----------------------------------------------------------------------------
    def get_flag(self, key: str, default: str = "") -> str:
        with self._lock:
            r = self._db.execute("SELECT value FROM kv WHERE key=?", (key,)).fetchone()
        return r["value"] if r else default

    def set_flag(self, key: str, value: str) -> None:
        self._tx(lambda db: db.execute(
            "INSERT INTO kv (key, value) VALUES (?, ?) "
            "ON CONFLICT(key) DO UPDATE SET value=excluded.value", (key, value)))
