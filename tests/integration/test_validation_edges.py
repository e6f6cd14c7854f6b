"""Validation edges over the real paths: names within the documented 1–200 characters pass
the command line (a real ``brakebench run`` on the emulator) and the service (a real
``brakebench serve``), a blank one is refused; a duration of 0 (an emptied field) is refused;
``optimize --l5 1e-300`` writes nothing and says why in one line; the GP optimum prints the
digits that show it is a hair outside a bound, and says so; ``fme --at`` takes negative
numbers and refuses non-finite or far-off ones in one line without numpy warnings; a start at
p = 0 is refused with the status word ``serial_singular``; ``compute_cycle`` takes numpy scalars.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from support.serve_process import ServeProcess

NAMES_OK = ("wall_k1e+07", "x" * 150, "y" * 200, "Wand 壁 🧱")


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    env = {**os.environ, "BRAKEBENCH_NO_REALTIME": "1"}
    return subprocess.run([sys.executable, "-m", "brakebench", *args], capture_output=True,
                          text=True, timeout=600, env=env, cwd=cwd)


def _one_line_error(p: subprocess.CompletedProcess) -> str:
    assert p.returncode != 0, p
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("brakebench: error: "), p.stderr
    assert "Traceback" not in p.stderr and "Warning" not in p.stderr, p.stderr
    return lines[0]


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    s = ServeProcess(tmp_path_factory.mktemp("edges") / "data")
    yield s
    s.stop()


@pytest.mark.parametrize("name", NAMES_OK)
def test_names_within_1_to_200_run_at_the_command_line(tmp_path, name):
    doc = tmp_path / "e.json"
    doc.write_text(json.dumps({"name": name, "duration_s": 0.05}))
    p = _cli("run", str(doc), "--data-dir", str(tmp_path / "data"), "--summary-json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout.strip().splitlines()[-1])["status"] == "completed"


@pytest.mark.parametrize("name,ok", [*((n, True) for n in NAMES_OK), ("z" * 201, False),
                                     ("   ", False), ("", False), ("\t", False)])
def test_names_the_service_takes_are_the_documented_ones(serve, name, ok):
    r = serve.c.post("/api/experiments/validate", json={"name": name, "duration_s": 1})
    assert (r.status_code == 200) is ok, r.text
    if not ok:
        assert r.json()["field"] == "name"
        if name.strip() == "" and name:
            assert "blank" in r.text or "control" in r.text


def test_a_blank_name_is_refused_at_the_command_line(tmp_path):
    doc = tmp_path / "e.json"
    doc.write_text(json.dumps({"name": "   ", "duration_s": 0.05}))
    assert "name: must not be blank" in _one_line_error(_cli("run", str(doc)))


@pytest.mark.parametrize("dur", [0, 0.0, -1])
def test_a_duration_of_zero_is_refused(serve, tmp_path, dur):
    r = serve.c.post("/api/experiments/validate", json={"name": "n", "duration_s": dur})
    assert r.status_code == 422 and r.json()["field"] == "duration_s", r.text
    assert "(0, 86400] s" in r.json()["detail"][0]["msg"]
    doc = tmp_path / "e.json"
    doc.write_text(json.dumps({"name": "n", "duration_s": dur}))
    assert "duration_s: must be a number in (0, 86400] s" in _one_line_error(_cli("run", str(doc)))


def test_the_body_not_an_object_is_named(serve):
    r = serve.c.post("/api/experiments/validate", json=[])
    assert r.status_code == 422 and r.json()["field"] == "body", r.text


def test_a_start_at_the_fold_says_serial_singular(serve, tmp_path):
    hand = {"start_m": [0, 0], "segments": [{"kind": "hold", "duration_s": 0.5}]}
    r = serve.c.post("/api/experiments/validate", json={"name": "n", "hand": hand})
    assert r.status_code == 422 and "serial_singular" in r.text and "reachable" not in r.text
    doc = tmp_path / "e.json"
    doc.write_text(json.dumps({"name": "n", "hand": hand}))
    line = _one_line_error(_cli("run", str(doc), "--data-dir", str(tmp_path / "d")))
    assert "serial_singular" in line and "reachable" not in line, line


def test_optimize_refuses_a_scale_with_no_valid_point(tmp_path):
    out = tmp_path / "o.json"
    line = _one_line_error(_cli("optimize", "--l5", "1e-300", "--quiet", "--out", str(out)))
    assert "every point" in line and "nothing written" in line, line
    assert not out.exists()


def test_the_gp_optimum_prints_the_digits_that_show_a_bound(tmp_path):
    out = tmp_path / "o.json"
    p = _cli("optimize", "--quiet", "--out", str(out))
    assert p.returncode == 0, p.stderr
    k = json.loads(out.read_text())["k"]
    lk = next(ln for ln in p.stdout.splitlines() if ln.startswith("l [m] = "))
    printed = [float(v) for v in lk.split("k = ")[1].split(",")]
    assert printed == pytest.approx(k, rel=1e-5)  # six significant digits, not 0.100
    below = [(i, v) for i, v in enumerate(k[2:], start=3) if v < 0.1]
    for i, v in below:
        assert f"note: k{i} = {v:.6g} lies" in p.stderr and "below its bound 0.1" in p.stderr
    if not below:
        assert "note:" not in p.stderr


@pytest.mark.parametrize("x,y", [("0", "-1e-3"), ("-0.05", "-0.05"), ("0.1", "-.02")])
def test_fme_takes_negative_numbers(x, y):
    p = _cli("fme", "--at", x, y, "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["at_m"] == [float(x), float(y)]


@pytest.mark.parametrize("x,y,says", [("0", "-inf", "must be finite"), ("-inf", "0", "finite"),
                                      ("0", "-nan", "finite"), ("1e308", "1e308", "[-2, 2] m"),
                                      ("0", "-3", "[-2, 2] m")])
def test_fme_refuses_non_finite_or_far_positions_in_one_line(x, y, says):
    line = _one_line_error(_cli("fme", "--at", x, y))
    assert "--at" in line and says in line and "expected 2 arguments" not in line, line


def test_compute_cycle_takes_numpy_scalars():
    from brakebench.control.cycle import CycleConfig, compute_cycle
    from brakebench.control.design import load_design
    from brakebench.control.experiment import CONTROLLERS, parse_wall
    from brakebench.control.kinematics import brake_angles, inverse_kinematics

    design = load_design("after")
    tb = brake_angles(inverse_kinematics(design, [(0.3, 0.05)]).theta, design.k)[0].tolist()
    wall = parse_wall({"point_m": [0.29, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5})
    for ctrl in CONTROLLERS:
        cfg = CycleConfig(design, ctrl)
        ref = compute_cycle(cfg, [wall], tb, [0.1] * 4, (1.0, 0.0), t_s=0.001)
        assert ref.ok
        for conv in (np.float64, np.float32, np.array):
            got = compute_cycle(cfg, [wall], [conv(v) for v in tb], [conv(0.1)] * 4,
                                (conv(1.0), conv(0.0)), t_s=conv(0.001))
            assert got.ok, (ctrl, conv)
            # plain floats out (a numpy float32 in a result is not JSON, and spreads)
            for v in (*got.current_a, *got.p_m, *got.v_m_per_s, *got.fd_n):
                assert type(v) is float, (ctrl, conv, got)
            rel = 1e-3 if conv is np.float32 else 1e-12  # float32 angles: rounded at 1e-7
            assert np.allclose(got.current_a, ref.current_a, rtol=rel, atol=rel), (ctrl, conv)
            assert all(math.isfinite(v) for v in got.p_m)


@pytest.mark.parametrize("client", ["   ", "a\x00b", "\u202e"])
def test_a_blank_or_unprintable_lock_holder_name_is_refused(serve, client):
    r = serve.c.post("/api/control", json={"client": client, "force": True})
    assert r.status_code == 422 and r.json()["field"] == "client", r.text
    assert r.json()["detail"][0]["msg"].startswith("client: must "), r.text
    assert serve.c.post("/api/control", json={"client": "browser-1a2b", "force": True}).is_success
