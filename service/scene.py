"""The live scene: the virtual walls and shapes shown to the operator outside (and between)
experiments.

Walls and shapes (circles, polygons, guides) are resources with ids, persisted in the store so
they survive a restart. Every change is saved first and then pushed to the bench with
``set_scene`` (walls and shapes at once; the bench applies it within one control period): a
change that cannot be saved (a full disk) never reaches the rig, and one the bench refuses is
taken back out of the store. At most 16 primitives, walls and shapes together.
"""

from __future__ import annotations

import json
import secrets
import threading
from typing import Any

from brakebench.control.model.limits import MAX_PRIMITIVES

from .bench import BenchGateway
from .store import Store
from .validation import SceneLimits, check_shape, check_wall, shape_with_id

MAX_SCENE_WALLS = MAX_PRIMITIVES  #: walls and shapes together


class WallNotFound(KeyError):
    pass


class ShapeNotFound(KeyError):
    pass


class Scene:
    def __init__(self, store: Store, bench: BenchGateway, limits: SceneLimits):
        self.store, self.bench, self.limits = store, bench, limits
        self._lock = threading.Lock()
        self._walls: dict[str, dict[str, Any]] = {}
        saved = json.loads(store.get_flag("walls", "{}") or "{}")
        for wid, doc in saved.items():
            try:  # a wall saved under other limits is dropped rather than imposed
                self._walls[wid] = check_wall({k: v for k, v in doc.items() if k != "id"},
                                              limits).to_doc(wid)
            except ValueError:
                continue
        self._shapes: dict[str, dict[str, Any]] = {}
        for sid, doc in json.loads(store.get_flag("shapes", "{}") or "{}").items():
            if len(self._walls) + len(self._shapes) >= MAX_SCENE_WALLS:
                break
            try:  # as walls: a shape saved under other limits is dropped
                self._shapes[sid] = shape_with_id(
                    check_shape({k: v for k, v in doc.items() if k != "id"}, limits), sid)
            except ValueError:
                continue

    def walls(self) -> list[dict[str, Any]]:
        return list(self._walls.values())

    def shapes(self) -> list[dict[str, Any]]:
        return list(self._shapes.values())

    def for_bench(self) -> list[dict[str, Any]]:
        return [{k: v for k, v in w.items() if k != "id"} for w in self._walls.values()]

    def shapes_for_bench(self) -> list[dict[str, Any]]:
        return [{k: v for k, v in s.items() if k != "id"} for s in self._shapes.values()]

    def push(self) -> None:
        self.bench.command("set_scene", self.for_bench(), self.shapes_for_bench())

    def _commit(self, walls: dict[str, dict[str, Any]],
                shapes: dict[str, dict[str, Any]] | None = None) -> None:
        old, old_shapes = self._walls, self._shapes
        shapes = old_shapes if shapes is None else shapes
        # saved first: raises (507) before the bench is told
        self.store.set_flag("walls", json.dumps(walls))
        self.store.set_flag("shapes", json.dumps(shapes))
        self._walls, self._shapes = walls, shapes
        try:
            self.push()
        except BaseException:
            self._walls, self._shapes = old, old_shapes
            try:
                self.store.set_flag("walls", json.dumps(old))
                self.store.set_flag("shapes", json.dumps(old_shapes))
            except Exception:  # noqa: BLE001 - the bench refused; its scene is still the old
                pass
            raise

    def _room(self, what: str) -> None:
        if len(self._walls) + len(self._shapes) >= MAX_SCENE_WALLS:
            raise ValueError(f"{what}: at most {MAX_SCENE_WALLS} walls and shapes in the scene")

    def create(self, doc: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            self._room("walls")
            w = check_wall(doc, self.limits)
            wid = "w-" + secrets.token_hex(4)
            walls = dict(self._walls)
            walls[wid] = w.to_doc(wid)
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
            walls[wid] = w.to_doc(wid)
            self._commit(walls)
            return walls[wid]

    def delete(self, wid: str) -> None:
        with self._lock:
            self.get(wid)
            walls = {k: v for k, v in self._walls.items() if k != wid}
            self._commit(walls)

    # -- shapes: circles, polygons, guides (the experiment document's ``shapes`` form)
    def get_shape(self, sid: str) -> dict[str, Any]:
        if sid not in self._shapes:
            raise ShapeNotFound(sid)
        return self._shapes[sid]

    def create_shape(self, doc: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            self._room("shapes")
            sh = check_shape({k: v for k, v in doc.items() if k != "id"}, self.limits)
            sid = "s-" + secrets.token_hex(4)
            shapes = dict(self._shapes)
            shapes[sid] = shape_with_id(sh, sid)
            self._commit(self._walls, shapes)
            return shapes[sid]

    def update_shape(self, sid: str, changes: dict[str, Any]) -> dict[str, Any]:
        """Replace the given top-level fields (a guide's ``path`` as a whole)."""
        with self._lock:
            cur = {k: v for k, v in self.get_shape(sid).items() if k != "id"}
            if "kind" in changes and changes["kind"] != cur["kind"]:
                raise ValueError(f"kind: a {cur['kind']} stays a {cur['kind']} (delete it and "
                                 "create another kind)")
            cur.update({k: v for k, v in changes.items() if k != "id"})
            sh = check_shape(cur, self.limits)
            shapes = dict(self._shapes)
            shapes[sid] = shape_with_id(sh, sid)
            self._commit(self._walls, shapes)
            return shapes[sid]

    def delete_shape(self, sid: str) -> None:
        with self._lock:
            self.get_shape(sid)
            self._commit(self._walls, {k: v for k, v in self._shapes.items() if k != sid})
