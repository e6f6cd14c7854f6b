"""Replays started from the API: one at a time, each in its own lockstep bench beside the
service's bench (:func:`brakebench.runtime.replay.run_lockstep`), recorded in the store.

The record is ``running`` from the start (never queued, so the queue runner leaves it alone)
and is finished with the replay's summary, which carries ``replay`` (source, mode, operator).
Its document in the store is the compact one (:func:`~brakebench.runtime.replay.compact_document`);
the log goes to ``<data_dir>/logs/<id>/`` like every run's, so the log and report endpoints
serve it as any other.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from .store import FINAL, Conflict, Store

log = logging.getLogger("brakebench.service")


class ReplayRunner:
    def __init__(self, store: Store, data_dir: Path):
        self.store, self.data_dir = store, Path(data_dir)
        self._lock = threading.Lock()
        self.current: str | None = None
        self._thread: threading.Thread | None = None

    def start(self, source_id: str, mode: str, design: str | None, controller: str | None,
              intent_from: str, walls: list | None) -> dict[str, Any]:
        from brakebench.runtime.replay import compact_document, replay_document

        from brakebench.report.source import read_meta, read_table

        src = self.store.get(source_id)
        if src["status"] not in FINAL:
            raise Conflict(f"experiment {source_id} is {src['status']}; only a finished run "
                           "can be replayed")
        log_dir = self.data_dir / "logs" / source_id
        if not (log_dir / "meta.json").is_file():
            raise Conflict(f"experiment {source_id} has no log to replay")
        doc, rec = replay_document(read_meta(log_dir), read_table(log_dir), mode, design,
                                   controller, walls, intent_from, source_id=source_id)
        with self._lock:
            if self.current is not None:
                raise Conflict(f"replay {self.current} is running; one replay at a time")
            new = self.store.add_running(compact_document(doc, rec), doc["name"])
            self.current = new["id"]
        self._thread = threading.Thread(target=self._run, args=(new["id"], doc, rec),
                                        name="brakebench-replay", daemon=True)
        self._thread.start()
        return {"id": new["id"], "status": "running", "replay": rec}

    def _run(self, eid: str, doc: dict, rec: dict) -> None:
        from brakebench.runtime.replay import annotate, clean, run_lockstep

        try:
            summary = clean(run_lockstep(doc, self.data_dir, eid))
            summary["replay"] = rec
            if summary.get("log_path"):
                annotate(summary["log_path"], rec)
            status = summary.get("status")
            self.store.finish(eid, status if status in FINAL else "faulted",
                              summary.get("reason"), summary)
        except Exception as exc:  # noqa: BLE001 - recorded on the run, never lost
            log.exception("replay %s failed", eid)
            self.store.finish(eid, "faulted", f"replay failed: {str(exc).splitlines()[0]}",
                              {"replay": rec})
        finally:
            with self._lock:
                self.current = None

    def join(self, timeout_s: float = 60.0) -> None:
        t = self._thread
        if t is not None:
            t.join(timeout_s)
