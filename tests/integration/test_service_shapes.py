"""The scene's shapes over the API (/api/scene/shapes): store-first, 422 naming the field,
the control lease, pushed to the bench with the walls, filled into documents without a scene."""

from __future__ import annotations

import httpx
import pytest
from support.fakebench import FakeBench
from support.service import controller, running_service, wait_for

CIRCLE = {"kind": "circle", "center_m": [0.32, 0.05], "radius_m": 0.02, "side": "outside",
          "stiffness_n_per_m": 1e5}
POLYGON = {"kind": "polygon", "vertices_m": [[0.3, 0.0], [0.34, 0.0], [0.32, 0.03]],
           "side": "inside", "stiffness_n_per_m": 1e5}
GUIDE = {"kind": "guide", "band_m": 0.002, "stiffness_n_per_m": 2e4,
         "path": {"kind": "polyline", "points_m": [[0.26, 0.1], [0.34, 0.1], [0.34, 0.02]]}}
ARC = {"kind": "guide", "band_m": 0.0, "stiffness_n_per_m": 2e4,
       "path": {"kind": "arc", "center_m": [0.32, 0.05], "radius_m": 0.03, "start_rad": 0.0,
                "end_rad": 3.0}}
WALL = {"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e4}


@pytest.fixture
def svc(tmp_path):
    benches = []

    def factory(cfg):
        b = FakeBench(cfg.data_dir, speed=4.0)
        benches.append(b)
        return b

    with running_service(tmp_path, factory) as (base, app):
        yield base, app, benches


def test_shapes_crud_pushed_with_the_walls_and_persisted(svc, tmp_path):
    base, app, benches = svc
    bench = benches[0]
    assert httpx.post(base + "/api/scene/shapes", json=CIRCLE).status_code == 401  # no token
    c = controller(base)
    ids = []
    for doc in (CIRCLE, POLYGON, GUIDE, ARC):
        r = c.post("/api/scene/shapes", json=doc)
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
        assert r.json()["kind"] == doc["kind"]
    assert [s["kind"] for s in bench.shapes] == ["circle", "polygon", "guide", "guide"]
    assert "id" not in bench.shapes[0]
    # drag the circle: a PATCH of its centre and radius reaches the bench
    r = c.patch(f"/api/scene/shapes/{ids[0]}", json={"center_m": [0.33, 0.06], "radius_m": 0.025})
    assert r.status_code == 200 and r.json()["center_m"] == [0.33, 0.06]
    assert bench.shapes[0]["center_m"] == [0.33, 0.06] and bench.shapes[0]["radius_m"] == 0.025
    # a guide point moved: the path is replaced whole
    path = {**GUIDE["path"], "points_m": [[0.26, 0.11], [0.34, 0.1], [0.34, 0.02]]}
    r = c.patch(f"/api/scene/shapes/{ids[2]}", json={"path": path})
    assert r.status_code == 200 and bench.shapes[2]["path"]["points_m"][0] == [0.26, 0.11]
    assert c.get(f"/api/scene/shapes/{ids[2]}").json()["path"] == path
    assert c.get("/api/scene/shapes/nope").status_code == 404
    assert c.patch("/api/scene/shapes/nope", json={}).status_code == 404
    # refused edits leave the scene as it was
    r = c.patch(f"/api/scene/shapes/{ids[0]}", json={"kind": "polygon"})
    assert r.status_code == 422 and r.json()["field"] == "kind"
    r = c.patch(f"/api/scene/shapes/{ids[0]}", json={"radius_m": -1})
    assert r.status_code == 422 and r.json()["field"] == "radius_m"
    assert bench.shapes[0]["radius_m"] == 0.025
    # walls and shapes together: at most 16
    for _ in range(12):
        assert c.post("/api/walls", json=WALL).status_code == 201
    assert bench.walls and len(bench.walls) == 12 and len(bench.shapes) == 4
    r = c.post("/api/scene/shapes", json=CIRCLE)
    assert r.status_code == 422 and "16" in r.text
    assert c.post("/api/walls", json=WALL).status_code == 422
    assert c.delete(f"/api/scene/shapes/{ids[1]}").status_code == 204
    assert [s["id"] for s in c.get("/api/scene/shapes").json()] == [ids[0], ids[2], ids[3]]
    assert len(bench.shapes) == 3


def test_shapes_survive_a_restart(tmp_path):
    made = []

    def factory(cfg):
        b = FakeBench(cfg.data_dir, speed=4.0)
        made.append(b)
        return b

    with running_service(tmp_path, factory) as (base, app):
        sid = controller(base).post("/api/scene/shapes", json=GUIDE).json()["id"]
    with running_service(tmp_path, factory) as (base, app):
        got = httpx.get(base + "/api/scene/shapes").json()
        assert [s["id"] for s in got] == [sid] and got[0]["path"] == GUIDE["path"]
        assert made[-1].shapes == [{k: v for k, v in got[0].items() if k != "id"}]


BAD = [
    (CIRCLE, {"radius_m": 0}, "radius_m"),
    (CIRCLE, {"center_m": [0.0, 0.0]}, "center_m"),  # the base: not reachable
    (CIRCLE, {"center_m": [0.3, "x"]}, "center_m"),
    (CIRCLE, {"side": "up"}, "side"),
    (CIRCLE, {"stiffness_n_per_m": 0}, "stiffness_n_per_m"),
    (CIRCLE, {"stiffness_n_per_m": 2e8}, "stiffness_n_per_m"),
    (CIRCLE, {"damping_ns_per_m": -1}, "damping_ns_per_m"),
    (CIRCLE, {"kind": "blob"}, "kind"),
    (CIRCLE, {"colour": "red"}, "colour"),
    (POLYGON, {"vertices_m": [[0.3, 0.0], [0.34, 0.0]]}, "vertices_m"),
    (POLYGON, {"vertices_m": [[0.3, 0], [0.34, 0], [0.34, 0.03], [0.33, 0.01], [0.3, 0.03]]},
     "vertices_m"),
    (POLYGON, {"vertices_m": [[1.5, 1.5], [1.6, 1.5], [1.5, 1.6]]}, "vertices_m"),  # unreachable
    (GUIDE, {"band_m": -0.1}, "band_m"),
    (GUIDE, {"path": {"kind": "polyline", "points_m": [[0.26, 0.1], [0.0, 0.0]]}},
     "path.points_m[1]"),
    (GUIDE, {"path": {"kind": "polyline", "points_m": [[0.26, 0.1], [0.26, 0.1]]}},
     "path.points_m[1]"),
    (GUIDE, {"path": {"kind": "zigzag"}}, "path.kind"),
    (ARC, {"path": {**ARC["path"], "radius_m": 5.0}}, "path.radius_m"),
    (ARC, {"path": {**ARC["path"], "end_rad": 9.0}}, "path.end_rad"),
]


@pytest.mark.parametrize(("base_doc", "change", "field"), BAD)
def test_bad_shapes_are_422_naming_the_field(svc, base_doc, change, field):
    base, app, benches = svc
    c = controller(base)
    r = c.post("/api/scene/shapes", json={**base_doc, **change})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field, r.text
    assert benches[0].shapes == []


def test_bad_shapes_in_an_experiment_name_the_list_entry(svc):
    base, app, benches = svc
    c = controller(base)
    r = c.post("/api/experiments", json={"duration_s": 0.5, "shapes": [CIRCLE, {
        **CIRCLE, "center_m": [0.0, 0.0]}]})
    assert r.status_code == 422 and r.json()["field"] == "shapes[1].center_m", r.text
    r = c.post("/api/experiments", json={"duration_s": 0.5, "shapes": [{**CIRCLE,
                                                                          "radius_m": 3}]})
    assert r.status_code == 422 and r.json()["field"] == "shapes[0].radius_m", r.text


def test_scene_shapes_fill_a_document_without_walls_or_shapes(svc):
    base, app, benches = svc
    c = controller(base)
    c.post("/api/scene/shapes", json=CIRCLE)
    c.post("/api/walls", json=WALL)
    eid = c.post("/api/experiments", json={"duration_s": 0.3}).json()["id"]
    eid2 = c.post("/api/experiments", json={"duration_s": 0.3, "shapes": [GUIDE]}).json()["id"]
    c.post("/api/queue/start")

    def done(i):
        return c.get(f"/api/experiments/{i}").json()["status"] in ("completed", "faulted")

    wait_for(lambda: done(eid) and done(eid2), timeout_s=30)
    run = c.get(f"/api/experiments/{eid}").json()["run_doc"]
    assert [s["kind"] for s in run["shapes"]] == ["circle"] and len(run["walls"]) == 1
    run2 = c.get(f"/api/experiments/{eid2}").json()["run_doc"]
    assert "walls" not in run2 and [s["kind"] for s in run2["shapes"]] == ["guide"]
