"""The queue runner: one thread that starts queued experiments on the bench and records ends.

For each experiment it (1) validates the stored document again against the bench as it is
now, (2) fills in the scene's walls and shapes when the document names neither, (3) checks
that the log directory is writable and the disk has room, (4) checks the bench is idle or
armed, (5) starts the experiment and (6) polls for the summary. Every end is written to the
store with a status (completed, stopped, faulted with reason, cancelled: one vocabulary with the
run's ``summary.json``, docs/api.md "Status words"). The queue does not
restart by itself after a service restart: a run that was interrupted needs a human to look
first.
"""

from __future__ import annotations

import logging
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any

from .bench import BenchGateway, BenchRefused
from .scene import Scene
from .store import Conflict, Store
from .validation import SceneLimits, check_experiment

log = logging.getLogger("brakebench.service")

POLL_S = 0.05


class QueueRunner:
    def __init__(self, store: Store, bench: BenchGateway, scene: Scene, limits: SceneLimits,
                 data_dir: Path, min_free_bytes: int = 50 * 2**20):
        self.store, self.bench, self.scene, self.limits = store, bench, scene, limits
        self.logs_dir = Path(data_dir) / "logs"
        self.min_free_bytes = min_free_bytes
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._run_now: str | None = None
        self._cancel: str | None = None  # id of the running experiment the user cancelled
        self._stopping: str | None = None  # id the user stopped (ends as "stopped")
        self.current: str | None = None
        self.note: str | None = None  # why the queue is waiting, for the page
        self._thread = threading.Thread(target=self._main, name="queue-runner", daemon=True)
        # never resume a batch by itself after a restart
        self.store.set_flag("queue_running", "0")
        self._queue_running = False  # the flag, mirrored: read on every GET /api/queue

    # -- control from the API ------------------------------------------------------------------
    @property
    def queue_running(self) -> bool:
        return self._queue_running

    def start(self) -> None:
        self._thread.start()

    def shutdown(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def start_queue(self) -> None:
        """Run the queue; refused (:class:`Conflict`) while the bench is faulted, where it
        would stop again at once."""
        self._refuse_if_faulted()
        self.store.set_flag("queue_running", "1")
        self._queue_running = True
        self.note = None
        self._wake.set()

    def stop_queue(self) -> None:
        """Start nothing new; the running experiment (if any) runs to its end."""
        self._queue_running = False  # first: the runner must not start one more meanwhile
        self.store.set_flag("queue_running", "0")

    def _refuse_if_faulted(self) -> None:
        st = self.bench.cached_status(max_age_s=0.2) or self.bench.status()
        if st.get("state") == "faulted":
            raise Conflict(f"the bench is faulted ({st.get('fault')}): reset the fault first")

    def run_now(self, eid: str) -> None:
        self._refuse_if_faulted()  # it would not start: say so now, not in a note later
        with self._lock:
            if self.current is not None:
                raise Conflict(f"experiment {self.current} is running; stop it first")
            rec = self.store.get(eid)
            if rec["status"] != "queued":
                raise Conflict(f"experiment {eid} is {rec['status']}, only queued ones can run")
            self._run_now = eid
        self._wake.set()

    def cancel(self, eid: str) -> str:
        """Cancel a queued experiment (``cancelled``: it never ran), or stop a running one
        (``stopping``: it ends ``stopped``, as its summary and log say)."""
        if self.store.cancel_queued(eid):
            return "cancelled"
        if self.current == eid:
            self._cancel = eid
            self.bench.command("stop_experiment")
            return "stopping"
        raise Conflict(f"experiment {eid} is {self.store.get(eid)['status']}; nothing to cancel")

    def stop_current(self) -> str:
        eid = self.current
        if eid is None:
            raise Conflict("no experiment is running")
        self._stopping = eid
        self.bench.command("stop_experiment")
        return eid

    # -- the thread ----------------------------------------------------------------------------
    def _main(self) -> None:
        while not self._stop.is_set():
            try:
                if self.current is not None:
                    self._poll_current()
                else:
                    self._maybe_start()
            except Exception as exc:  # the runner must not die; say why and keep going
                log.exception("queue runner: %s", exc)
                self.note = f"queue runner error: {exc}"
                time.sleep(0.5)
            self._wake.wait(POLL_S)
            self._wake.clear()
        if self.current is not None:  # service shutting down during a run
            try:
                self.bench.command("stop_experiment")
                summary = None
                for _ in range(40):
                    summary = self.bench.call("wait_experiment", 0.05)
                    if summary:
                        break
                self._record(self.current, summary, "stopped",
                             "the service was shut down during the experiment")
            except Exception as exc:
                self.store.finish(self.current, "interrupted", f"service shut down: {exc}")
            self.current = None

    def _next(self) -> str | None:
        with self._lock:
            if self._run_now is not None:
                eid, self._run_now = self._run_now, None
                return eid
        if not self.queue_running:
            return None
        q = self.store.queue()
        return q[0]["id"] if q else None

    def _maybe_start(self) -> None:
        eid = self._next()
        if eid is None:
            return
        rec = self.store.get(eid)
        if rec["status"] != "queued":
            return
        # (1) validate again: the rig, its limits or the design may have changed since queuing
        try:
            doc = check_experiment(rec["doc"], self.limits)
        except ValueError as exc:
            self.store.finish(eid, "faulted", f"invalid when about to run: {exc}")
            return
        # (2) the scene's walls and shapes apply when the document names neither
        if "walls" not in doc and "shapes" not in doc:
            doc["walls"] = self.scene.for_bench()
            doc["shapes"] = self.scene.shapes_for_bench()
        # (3) the log must be writable, or the run faults before the brakes are ever engaged
        problem = self._disk_problem(eid)
        if problem:
            self.store.finish(eid, "faulted", problem, run_doc=doc)
            self.stop_queue()
            self.note = f"queue stopped: {problem}"
            return
        # (4) the bench must be able to run it
        st = self.bench.status()
        if st.get("state") == "faulted":
            self.stop_queue()
            self.note = f"queue stopped: bench faulted ({st.get('fault')}); reset the fault"
            return
        if st.get("state") in ("running", "stopping"):
            return  # someone else's run (e.g. the CLI); try again later
        self.store.mark_running(eid, doc)
        self.current = eid
        try:  # the bench starts an experiment from idle or armed
            self.bench.command("start_experiment", eid, doc)
        except (BenchRefused, ValueError) as exc:
            self.current = None
            self.store.finish(eid, "faulted", f"the bench refused to start it: {exc}")
            self.stop_queue()
            self.note = f"queue stopped: {exc}"
            return
        log.info("experiment %s started", eid)

    def _disk_problem(self, eid: str) -> str | None:
        # Probe next to (not inside) logs/<id>/: the bench creates that directory itself and
        # refuses an id that already has one.
        try:
            self.logs_dir.mkdir(parents=True, exist_ok=True)
            probe = self.logs_dir / f".write-probe-{eid}"
            probe.write_bytes(b"x" * 4096)
            fd = os.open(probe, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)  # one descriptor a run leaked here until the service ran out
            probe.unlink()
            free = shutil.disk_usage(self.logs_dir).free
        except OSError as exc:
            return f"data directory not writable: {exc}"
        if free < self.min_free_bytes:
            return (f"disk full: {free / 2**20:.1f} MiB free in the data directory, "
                    f"need at least {self.min_free_bytes / 2**20:.0f} MiB")
        self.store.keep_reserve()  # room again: the store's reserve comes back
        return None

    def _poll_current(self) -> None:
        eid = self.current
        try:
            summary = self.bench.call("wait_experiment", 0.0)
        except BenchRefused as exc:
            self._record(eid, None, "faulted", f"lost the bench process: {exc}")
            self.current = None
            return
        if summary is None:
            return
        self._record(eid, summary, None, None)
        self.current = None

    def _record(self, eid: str, summary: dict[str, Any] | None, status: str | None,
                reason: str | None) -> None:
        s = dict(summary or {})
        st = status or s.get("status") or "completed"
        if s.get("log_error") and st != "faulted":  # e.g. disk full while logging
            st, reason = "faulted", f"log not written: {s['log_error']}"
        if eid in (self._cancel, self._stopping) and not s:  # no summary: it did not say
            st, reason = "stopped", reason or "stopped by request"
        # otherwise the record says what the run's summary (summary.json, logs query) says: a
        # run stopped or cancelled while running is "stopped", one that ended first its own
        if st not in ("completed", "stopped", "faulted", "cancelled", "interrupted"):
            st, reason = "faulted", f"bench reported unknown status {st!r}: {s.get('reason')}"
        self._cancel = self._stopping = None
        self.store.finish(eid, st, reason or s.get("reason"), s or None)
        try:  # the live scene applies again between experiments
            self.scene.push()
        except Exception as exc:
            log.warning("could not restore the scene's walls after %s: %s", eid, exc)
        if st == "faulted":
            self.stop_queue()
            self.note = f"queue stopped: experiment {eid} faulted ({reason or s.get('reason')})"
        log.info("experiment %s ended: %s", eid, st)
