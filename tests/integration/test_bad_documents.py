"""Bad documents, through the real ``brakebench serve`` and the real ``brakebench run``:
a key given twice is refused naming the key (it was accepted, the last
one winning: a second ``"walls": []`` queued and ran an experiment without its wall), 3 000
levels of nesting are one line (a 29-line ``RecursionError`` in the command line) and a 422
over HTTP, and the service and the command line agree on names: one check
(``control.experiment.check_name``), printable text with emoji, no NUL, U+202E or BOM.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from support.serve_process import ServeProcess

WALL = {"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e5}
JSON = {"content-type": "application/json"}
DUPLICATE = (b'{"name": "dup", "duration_s": 0.2, "walls": [' + json.dumps(WALL).encode()
             + b'], "walls": []}')
DEEP = b'{"name": "deep", "duration_s": 0.2, "seed": ' + b"[" * 3000 + b"]" * 3000 + b"}"


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    s = ServeProcess(tmp_path_factory.mktemp("bad-docs") / "data")
    yield s
    s.stop()


def _cli_run(tmp_path: Path, body: bytes) -> subprocess.CompletedProcess:
    doc = tmp_path / "doc.json"
    doc.write_bytes(body)
    return subprocess.run([sys.executable, "-m", "brakebench", "run", str(doc), "--rig", "fake",
                           "--data-dir", str(tmp_path / "data"), "--summary-json"],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "BRAKEBENCH_NO_REALTIME": "1"})


def _one_line_error(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("brakebench: error: "), r.stderr
    return lines[0]


def test_a_key_given_twice_is_refused_naming_it(serve, tmp_path):
    r = serve.c.post("/api/experiments", content=DUPLICATE, headers=JSON)
    assert r.status_code == 422 and r.json()["field"] == "walls", r.text
    assert "duplicate key 'walls'" in r.json()["detail"][0]["msg"]
    assert serve.c.get("/api/queue").json()["items"] == []  # nothing queued
    r = serve.c.post("/api/walls", headers=JSON, content=b'{"point_m": [0.3, 0.0], "normal": '
                     b'[-1, 0], "stiffness_n_per_m": 1e5, "stiffness_n_per_m": 1e9}')
    assert r.status_code == 422 and r.json()["field"] == "stiffness_n_per_m", r.text
    assert serve.c.get("/api/walls").json() == []
    line = _one_line_error(_cli_run(tmp_path, DUPLICATE))
    assert "walls: duplicate key 'walls'" in line, line


def test_deep_nesting_is_one_line_and_a_422(serve, tmp_path):
    for path in ("/api/experiments", "/api/experiments/validate", "/api/walls",
                 "/api/scene/shapes", "/api/analysis/fme"):
        r = serve.c.post(path, content=DEEP, headers=JSON)
        assert r.status_code in (413, 422), (path, r.status_code, r.text)
        assert "levels deep" in r.text and r.json()["field"] == "body", (path, r.text)
    line = _one_line_error(_cli_run(tmp_path, DEEP))
    assert "nested 3001 levels deep" in line, line


@pytest.mark.parametrize("name,ok", [("wall \U0001f600 test", True), ("a\u202eb", False),
                                     ("a\x00b", False), ("\ufeffname", False)],
                         ids=["emoji", "U+202E", "NUL", "BOM"])
def test_the_service_and_the_command_line_agree_on_names(serve, tmp_path, name, ok):
    body = json.dumps({"name": name, "duration_s": 0.2}).encode()
    r = serve.c.post("/api/experiments/validate", content=body, headers=JSON)
    cli = _cli_run(tmp_path, body)
    if ok:
        assert r.status_code == 200, r.text
        assert cli.returncode == 0, cli.stderr
        assert json.loads(cli.stdout)["status"] == "completed", cli.stdout
        return
    assert r.status_code == 422 and r.json()["field"] == "name", r.text
    msg = r.json()["detail"][0]["msg"]
    assert msg.startswith("name: must be printable text"), msg
    assert _one_line_error(cli) == f"brakebench: error: {msg}"
