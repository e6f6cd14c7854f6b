"""Bad input, endpoint by endpoint: 4xx naming the field and the allowed range, never a 5xx
(the generated counterpart is test_service_schema.py)."""

from __future__ import annotations

import json

import httpx
import pytest
from brakebench.service.bodylimit import MAX_BODY_BYTES
from support.fakebench import FakeBench
from support.service import TOKEN, controller, running_service

DOC = {"name": "short", "duration_s": 0.4}
JSON = {"content-type": "application/json"}


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    with running_service(d, lambda cfg: FakeBench(cfg.data_dir, speed=50.0)) as (base, app):
        yield base


# (method, path, request kwargs, status, field or None, words the message must contain)
CASES = [
    ("post", "/api/experiments", {"json": {**DOC, "design": "before"}}, 422, "design",
     ["bench's design 'after'"]),
    ("post", "/api/experiments", {"json": {**DOC, "design": {"l_m": [1e300] * 5}}}, 422,
     "design", ["bench's design"]),
    ("post", "/api/experiments", {"json": {**DOC, "control_rate_hz": 500}}, 422,
     "control_rate_hz", ["1000 Hz"]),
    ("post", "/api/experiments", {"json": {**DOC, "duration_s": 1e6}}, 422, "duration_s",
     ["(0, 86400]"]),
    ("post", "/api/experiments", {"content": b'{"name": "n", "duration_s": NaN}',
                                  "headers": JSON}, 422, "duration_s", ["(0, 86400]"]),
    ("post", "/api/experiments", {"content": b'{"name": "n", "duration_s": 1e400}',
                                  "headers": JSON}, 422, "duration_s", ["(0, 86400]"]),
    ("post", "/api/experiments", {"json": {**DOC, "seed": 10**400}}, 422, "seed", ["2**32"]),
    ("post", "/api/experiments", {"json": {**DOC, "smooth_fade_s": 5}}, 422, "smooth_fade_s",
     ["[0, 1] s"]),
    ("post", "/api/experiments/validate", {"content": b'{"name": "n", "duration_s": 1, '
                                           b'"pathfollow_deadband_rad": NaN}', "headers": JSON},
     422, "pathfollow_deadband_rad", ["[0, 1] rad"]),
    ("post", "/api/experiments/validate", {"content": b"null", "headers": JSON}, 422, None, []),
    ("post", "/api/experiments/validate", {"json": {**DOC, "": 1}}, 422, "body",
     ["field ''", "unknown field"]),
    ("post", "/api/walls", {"json": {"point_m": [0.3, 0], "normal": [1e308, 1e308],
                                     "stiffness_n_per_m": 1}}, 422, "normal", ["finite"]),
    ("post", "/api/walls", {"json": {"point_m": ["a", 0], "normal": [1, 0],
                                     "stiffness_n_per_m": 1}}, 422, "point_m[0]", ["number"]),
    ("post", "/api/walls", {"content": b'{"point_m": [0.3, 0], "normal": [1, 0], '
                                       b'"stiffness_n_per_m": Infinity}', "headers": JSON},
     422, "stiffness_n_per_m", ["finite"]),
    ("post", "/api/experiments/20261214-000000-abcdef/move", {"json": {"to": -1}}, 422, "to",
     ["greater than or equal to 0"]),
    ("post", "/api/experiments/20261214-000000-abcdef/move", {"json": {"to": 1, "x": 2}}, 422,
     "x", ["Extra"]),
    ("post", "/api/experiments/20261214-000000-abcdef/move", {"json": {"to": 1}}, 404, None,
     ["20261214-000000-abcdef"]),
    ("post", "/api/control", {"json": {"client": ""}}, 422, "client", ["at least 1"]),
    ("get", "/api/experiments/" + "x" * 5000, {}, 422, "eid", ["at most 64"]),
    ("get", "/api/experiments/bad%20id", {}, 422, "eid", ["pattern"]),
    ("delete", "/api/experiments/bad.id", {}, 422, "eid", ["pattern"]),
    ("get", "/api/experiments/20261214-000000-abcdef", {}, 404, None, []),
    ("get", "/api/experiments?limit=0", {}, 422, "limit", ["greater than or equal to 1"]),
    ("get", "/api/experiments?limit=abc", {}, 422, "limit", ["integer"]),
    ("get", "/api/telemetry/recent?n=100000", {}, 422, "n", ["5000"]),
    ("get", "/api/analysis/fme?x_m=0.3&y_m=0&fd_x_n=1", {}, 422, "fd_y_n", ["both"]),
    ("get", "/api/analysis/fme?x_m=0.3&y_m=inf", {}, 422, "y_m", ["finite"]),
    ("get", "/api/analysis/beta-map?nx=400&ny=400", {}, 422, "nx", ["at most"]),
    ("post", "/api/analysis/fme", {"json": {"points_m": [[0.3, 0]] * 10001}}, 422, "points_m",
     ["10000"]),
    ("patch", "/api/walls/nope", {"json": {"stiffness_n_per_m": -1}}, 422, "stiffness_n_per_m",
     ["greater than 0"]),
]


@pytest.mark.parametrize("method,path,kw,status,field,words", CASES,
                         ids=[f"{c[0]} {c[1][:50]} {c[4]}" for c in CASES])
def test_bad_input_is_4xx_naming_the_field(svc, method, path, kw, status, field, words):
    c = controller(svc)
    r = c.request(method.upper(), path, **kw)
    assert r.status_code == status, r.text
    body = r.json()
    if field is not None:
        assert body["field"] == field, body
        assert all("input" not in d for d in body["detail"])  # the bad value is not echoed
    for w in words:
        assert w in r.text, (w, r.text)


def test_huge_bodies_are_413_declared_or_chunked(svc):
    c = controller(svc)
    big = b'{"name": "' + b"x" * MAX_BODY_BYTES + b'"}'
    r = c.post("/api/experiments", content=big, headers=JSON)
    assert r.status_code == 413 and r.json()["field"] == "body"

    def chunks(n):
        for _ in range(n):
            yield b" " * 2**16

    r = c.post("/api/experiments/validate", content=chunks(MAX_BODY_BYTES // 2**16 + 2),
               headers=JSON)
    assert r.status_code == 413 and str(MAX_BODY_BYTES) in r.json()["detail"]
    # a chunked body under the limit reaches the endpoint whole
    doc = json.dumps(DOC).encode()
    r = c.post("/api/experiments/validate", content=iter([doc[:5], doc[5:]]), headers=JSON)
    assert r.status_code == 200 and r.json() == {"ok": True}
    r = c.post("/api/experiments/validate", content=b"[" * 100_000, headers=JSON)
    assert r.status_code == 422 and r.json()["field"] == "body"  # too deep: refused, no crash
    assert c.get("/api/queue").json()["items"] == []


def test_non_ascii_credentials_are_401_or_423_not_500(svc):
    for headers in ({"Authorization": b"Bearer \xe9\xe9\xe9\xe9\xe9\xe9\xe9\xe9"},
                    {"X-Bench-Token": b"\xff" * 10}):
        assert httpx.post(svc + "/api/bench/arm", headers=headers).status_code == 401
        assert httpx.get(svc + "/api/experiments/x/log.csv", headers=headers).status_code == 401
    assert httpx.get(svc + "/api/experiments/x/log.csv",
                     params={"token": "\u00e9\u4e2d" * 8}).status_code == 401
    c = controller(svc)
    r = httpx.post(svc + "/api/bench/arm",
                   headers={"Authorization": f"Bearer {TOKEN}", "X-Bench-Lease": b"\xe9" * 22})
    assert r.status_code == 423, r.text
    r = httpx.request("DELETE", svc + "/api/control",
                      headers={"Authorization": f"Bearer {TOKEN}", "X-Bench-Lease": b"\xe9"})
    assert r.status_code == 423 and c.get("/api/control").json()["held"] is True
