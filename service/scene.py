"""The live scene: the virtual walls shown to the operator outside (and between) experiments.

Walls are resources with ids, persisted in the store so they survive a restart. Every change
is saved first and then pushed to the bench with ``set_walls`` (the bench applies it within
one control period): a change that cannot be saved (a full disk) never reaches the rig, and
one the bench refuses is taken back out of the store.
"""

from __future__ import annotations

import json
import secrets
import threading
from typing import Any

from .bench import BenchGateway
from .store import Store
from .validation import SceneLimits, check_wall, wall_doc

MAX_SCENE_WALLS = 16


class WallNotFound(KeyError):
    pass


class Scene:
    def __init__(self, store: Store, bench: BenchGateway, limits: SceneLimits):
        self.store, self.bench, self.limits = store, bench, limits
        self._lock = threading.Lock()
        self._walls: dict[str, dict[str, Any]] = {}
        saved = json.loads(store.get_flag("walls", "{}") or "{}")
        for wid, doc in saved.items():
            try:  # a wall saved under other limits is dropped rather than imposed
                self._walls[wid] = wall_doc(check_wall({k: v for k, v in doc.items() if k != "id"},
                                                       limits), wid)
            except ValueError:
                continue

    def walls(self) -> list[dict[str, Any]]:
        return list(self._walls.values())

    def for_bench(self) -> list[dict[str, Any]]:
        return [{k: v for k, v in w.items() if k != "id"} for w in self._walls.values()]

    def push(self) -> None:
        self.bench.command("set_walls", self.for_bench())

    def _commit(self, walls: dict[str, dict[str, Any]]) -> None:
        old = self._walls
        self.store.set_flag("walls", json.dumps(walls))  # raises (507) before the bench is told
        self._walls = walls
        try:
            self.push()
        except BaseException:
            self._walls = old
            try:
                self.store.set_flag("walls", json.dumps(old))
            except Exception:  # noqa: BLE001 - the bench refused; its walls are still the old
                pass
            raise

    def create(self, doc: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            if len(self._walls) >= MAX_SCENE_WALLS:
                raise ValueError(f"walls: at most {MAX_SCENE_WALLS} walls in the scene")
            w = check_wall(doc, self.limits)
            wid = "w-" + secrets.token_hex(4)
            walls = dict(self._walls)
            walls[wid] = wall_doc(w, wid)
            self._commit(walls)
            return walls[wid]

    def get(self, wid: str) -> dict[str, Any]:
        if wid not in self._walls:
            raise WallNotFound(wid)
        return self._walls[wid]

    def update(self, wid: str, changes: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            cur = {k: v for k, v in self.get(wid).items() if k != "id"}
            cur.update({k: v for k, v in changes.items() if v is not None})
            w = check_wall(cur, self.limits)
            walls = dict(self._walls)
            walls[wid] = wall_doc(w, wid)
            self._commit(walls)
            return walls[wid]

    def delete(self, wid: str) -> None:
        with self._lock:
            self.get(wid)
            walls = {k: v for k, v in self._walls.items() if k != wid}
            self._commit(walls)
