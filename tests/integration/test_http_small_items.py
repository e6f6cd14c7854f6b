"""Small HTTP items, through the real ``brakebench serve``: the banner
says where the token came from, a 405 names every method of its path in ``Allow``, the
OpenAPI document lists the 401, 404 and 409 the routes answer, booleans are no numbers, and a
Host header with user information is refused."""

from __future__ import annotations

import re

import httpx
import pytest
from support.serve_process import TOKEN, ServeProcess

SAMPLE = {"eid": "20261224-000000-abcdef", "wall_id": "nope", "shape_id": "nope",
          "fmt": "csv", "name": "nope"}
METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    s = ServeProcess(tmp_path_factory.mktemp("small-items") / "data")
    yield s
    s.stop()


@pytest.fixture(scope="module")
def openapi(serve) -> dict:
    return serve.c.get("/openapi.json").json()


def _paths(openapi: dict):
    for path, ops in openapi["paths"].items():
        url = re.sub(r"\{(\w+)\}", lambda m: SAMPLE[m.group(1)], path)
        yield path, url, ops


def test_the_banner_says_where_the_token_came_from(serve, tmp_path):
    line = next(ln for ln in serve.lines if "access token" in ln)
    assert TOKEN in line and "BRAKEBENCH_TOKEN" in line, line
    assert not (serve.data_dir / "token").exists()
    assert "token'" not in line and str(serve.data_dir / "token") not in line, line
    other = ServeProcess(tmp_path / "data", env_token=False)  # a token file, generated
    try:
        line = next(ln for ln in other.lines if "access token" in ln)
        path = tmp_path / "data" / "token"
        assert str(path) in line and path.read_text().strip() in line, line
    finally:
        other.stop()


def _template(path: str) -> re.Pattern:
    parts = re.split(r"\{\w+\}", path)
    return re.compile("^" + "[^/]+".join(map(re.escape, parts)) + "$")


def test_405_names_every_method_of_its_path(serve, openapi):
    """Every method any route takes at the URL (``/api/experiments/validate`` is also
    ``/api/experiments/{eid}``): before, only the first route's."""
    templates = [(_template(p), ops) for p, ops in openapi["paths"].items()]
    seen = 0
    for path, url, _ in _paths(openapi):
        allowed = sorted({m.upper() for t, ops in templates if t.match(url) for m in ops})
        wrong = next(m for m in METHODS if m not in allowed)
        r = serve.c.request(wrong, url)
        assert r.status_code == 405, (wrong, path, r.status_code, r.text)
        got = sorted(m.strip() for m in r.headers.get("allow", "").split(",") if m.strip())
        assert got == allowed, (wrong, path, r.headers.get("allow"))
        seen += 1
    assert seen > 30


def test_openapi_lists_the_401_404_and_409_the_routes_answer(serve, openapi):
    anonymous = httpx.Client(base_url=serve.base, timeout=60)
    checked = {401: 0, 404: 0, 409: 0}
    try:
        for path, url, ops in _paths(openapi):
            for method, op in ops.items():
                documented = set(op["responses"])
                r = anonymous.request(method, url)  # no token
                if r.status_code == 401:
                    assert "401" in documented, (method, path)
                    checked[401] += 1
                if "{" in path and method == "get" and "log." not in path and \
                        "report" not in path:
                    r = serve.c.get(url)  # with the token: an id that does not exist
                    assert r.status_code == 404 and "404" in documented, (path, r.status_code)
                    checked[404] += 1
        for method, url, path in (("post", "/api/bench/reset-fault", None),
                                  ("post", "/api/experiments/current/stop", None),
                                  ("post", "/api/bench/disarm", None)):
            r = serve.c.request(method, url)  # nothing to reset, stop or disarm: refused
            assert r.status_code == 409, (url, r.status_code, r.text)
            assert "409" in openapi["paths"][path or url][method]["responses"], url
            checked[409] += 1
    finally:
        anonymous.close()
    assert checked[401] > 15 and checked[404] >= 3 and checked[409] == 3, checked


def test_booleans_are_not_numbers(serve):
    for body, field in (({"points_m": [[0.3, 0.0]], "fd_n": [False, 0.0]}, "fd_n[0]"),
                        ({"points_m": [[True, 0.0]]}, "points_m[0][0]")):
        r = serve.c.post("/api/analysis/fme", json=body)
        assert r.status_code == 422 and r.json()["field"] == field, r.text
    r = serve.c.post("/api/analysis/fme", json={"points_m": [[0.3, 0]], "fd_n": [1, 0.5]})
    assert r.status_code == 200, r.text  # an integer is a number


def test_host_with_user_information_is_refused(serve):
    ok = serve.c.get("/api/bench", headers={"Host": serve.host})
    assert ok.status_code == 200, ok.text
    for host in ("127.0.0.1:80@evil.example", "evil.example#@127.0.0.1", "127.0.0.1:x",
                 f"127.0.0.1:{serve.host.rsplit(':', 1)[1]}/x"):
        r = serve.c.get("/api/bench", headers={"Host": host})
        assert r.status_code == 400 and "invalid Host header" in r.text, (host, r.text)
