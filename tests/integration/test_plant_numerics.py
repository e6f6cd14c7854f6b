"""The plant's numerics and what a run reports of them.

* 10: every integrator is passive: with the hand released the kinetic energy never rises
  (explicit Karnopp used to, in 987 of 6 000 steps at 1 ms);
* 11: a start at or next to After's parallel singularity is refused up front, naming
  ``hand.start_m`` and the closure margin (it used to crash the emulator with a
  ZeroDivisionError), and a step whose inertia matrix is singular is a stop, never an exception,
  in the Python and the compiled step alike;
* 12: a hand script's derived durations are bounded at validation (a line at 1e-12 m/s was
  accepted, 2.2e10 s long);
* 13: a handle held at a stop while the hand pushes is reported (``stop_hits``, ``jammed_s``).

The end-to-end tests run the real processes: ``brakebench run`` (bench and emulator processes
over Modbus TCP, lockstep) and ``brakebench serve`` as a subprocess.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from brakebench.control.design import load_design
from brakebench.control.experiment import ExperimentError, Fidelity, parse_experiment, parse_hand
from brakebench.control.loopstate import JAM_MIN_S, ExperimentRun, account
from brakebench.emulator.plant import (
    INTEGRATORS,
    Plant,
    PlantCommand,
    PlantConfig,
    check_start,
    start_pose,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from brakebench import jit
from brakebench.cli import main

_solve2 = jit.interpreted("brakebench.emulator.kernels.friction").solve2

DESIGNS = {n: load_design(n) for n in ("after", "before")}
#: After's parallel singularity on the x axis (links 3 and 4 collinear)
SINGULAR_M = (0.13912376391812784, 0.0)
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


# ------------------------------------------------------------------ 10: passivity

@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from(INTEGRATORS),
    st.sampled_from(sorted(DESIGNS)),
    st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
    st.lists(st.tuples(*[st.floats(0.0, 2.0)] * 4), min_size=30, max_size=30),
    st.sampled_from([1e-5, 1e-4, 2.5e-4, 1e-3, 5e-3, 1e-2]),
    st.booleans(),
)
def test_every_integrator_is_passive_with_the_hand_released(integrator, name, v0, currents,
                                                            dt, lag):
    """Hand released: the kinetic energy never increases over random brake currents, for
    every integrator, at every step from 10 µs to 10 ms."""
    plant = Plant(DESIGNS[name], None, PlantConfig(integrator=integrator,
                                                   fidelity=Fidelity(brake_lag=lag)))
    s = plant.initial_state((0.3, 0.05))
    s = s._replace(v=v0, omega_b=tuple(ax * v0[0] + ay * v0[1] for ax, ay in s.kin.a))
    e = plant.kinetic_energy(s)
    for cur in currents:
        s = plant.step(s, PlantCommand(cur), dt)
        e1 = plant.kinetic_energy(s)
        assert math.isfinite(e1)
        assert e1 <= e * (1 + 1e-12) + 1e-300, (integrator, e, e1)
        e = e1


def test_karnopp_at_1ms_never_gains_energy_over_6000_steps():
    """The issue's measurement: 200 kicks of 30 steps with random currents, hand released."""
    import random

    for name in DESIGNS:
        rng = random.Random(1)
        plant = Plant(DESIGNS[name], None, PlantConfig(integrator="karnopp"))
        rises = 0
        for _ in range(200):
            s = plant.initial_state((0.3, 0.05))._replace(v=(rng.uniform(-3, 3),
                                                             rng.uniform(-3, 3)))
            e = plant.kinetic_energy(s)
            for _ in range(30):
                s = plant.step(s, PlantCommand(tuple(rng.uniform(0, 2) for _ in range(4))),
                               1e-3)
                e1 = plant.kinetic_energy(s)
                rises += e1 > e * (1 + 1e-12) + 1e-300
                e = e1
        assert rises == 0, (name, rises)


# ------------------------------------------------------------------ 11: singular starts

def _scan(n: int = 400, step_m: float = 1.5e-11):
    return [SINGULAR_M[0] + k * step_m for k in range(-n, n + 1)]


@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_starts_at_the_singularity_are_refused_and_steps_never_raise(engine):
    """±6 nm round After's singularity: each start is refused with a ValueError naming
    start_m, or steps (the handle pushed toward the singularity) without an exception."""
    if engine == "compiled" and not jit.available():
        pytest.skip("numba is not installed")
    d = DESIGNS["after"]
    refused = 0
    for x in _scan():
        hand = parse_hand({"start_m": [x, 0.0], "segments": [
            {"kind": "hold", "duration_s": 1.0, "press_n": [-84.0, 0.0]}]})
        plant = Plant(d, hand, PlantConfig(engine=engine))
        try:
            s = plant.initial_state()
        except ValueError as exc:
            assert str(exc).startswith("start_m: ") and "closure margin" in str(exc)
            refused += 1
            continue
        for _ in range(5):
            s = plant.step(s, PlantCommand((0.1, 0.2, 0.3, 0.4)), 1e-3)
        assert all(math.isfinite(v) for v in (*s.q, *s.v))
    assert refused > 0


def test_the_exact_singular_start_names_start_m_and_the_margin():
    with pytest.raises(ValueError, match=r"^start_m: .* too close to the parallel singularity"
                       r" of design 'after': closure margin 1 - \|cos\| = .*at least 1e-09"):
        start_pose(DESIGNS["after"], SINGULAR_M)
    with pytest.raises(ExperimentError) as e:
        check_start("after", SINGULAR_M)
    assert e.value.field == "hand.start_m"
    start_pose(DESIGNS["after"], (0.30, 0.05))  # an ordinary start is accepted


def test_solve2_and_the_step_on_a_singular_inertia():
    """A singular or non-finite 2×2 gives NaNs, not ZeroDivisionError; a step whose H is not
    positive definite is refused as a stop (v = 0, limit_hits + 1) by both engines."""
    assert all(math.isnan(v) for v in _solve2(1.0, 1.0, 1.0, 1.0, 2.0))
    assert all(math.isnan(v) for v in _solve2(math.inf, 0.0, 1.0, 1.0, 2.0))
    engines = ["python"] + (["compiled"] if jit.available() else [])
    for engine in engines:
        plant = Plant(DESIGNS["after"], parse_hand({"start_m": [0.3, 0.05], "segments": [
            {"kind": "hold", "duration_s": 1.0}]}), PlantConfig(engine=engine))
        s0 = plant.initial_state()
        s = s0._replace(m=(1e300, 1e300, 1e300), v=(0.1, -0.1))  # det overflows: not finite
        s1 = plant.step(s, PlantCommand((0.5,) * 4), 1e-3)
        assert s1.q == s0.q and s1.v == (0.0, 0.0), engine
        assert s1.limit_hits == s.limit_hits + 1 and s1.steps == s.steps + 1, engine


def test_brakebench_run_refuses_a_singular_start_in_one_line(tmp_path, capsys):
    doc = {"name": "singular", "walls": [], "fidelity": "rigid",
           "hand": {"start_m": list(SINGULAR_M), "segments": [{"kind": "hold",
                                                               "duration_s": 0.5}]}}
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc))
    rc = main(["run", str(p), "--design", "after", "--data-dir", str(tmp_path / "data")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("brakebench: error: hand.start_m: (0.13912376391812784, 0.0) m is "
                          "too close to the parallel singularity") and "closure margin" in err


# ------------------------------------------------------------------ 12: durations

@pytest.mark.parametrize("seg,field", [
    ({"kind": "line", "to_m": [0.30, 0.12], "speed_m_per_s": 1e-12},
     "hand.segments[0].speed_m_per_s"),
    ({"kind": "circle", "center_m": [0.3, 0.1], "radius_m": 0.02, "speed_m_per_s": 1e-9},
     "hand.segments[0].speed_m_per_s"),
    ({"kind": "follow_path", "speed_m_per_s": 1e-9,
      "path": {"kind": "polyline", "points_m": [[0.28, 0.12], [0.3, 0.1]]}},
     "hand.segments[0].speed_m_per_s"),
])
def test_a_segment_longer_than_a_day_is_refused_naming_its_speed(seg, field):
    doc = {"hand": {"start_m": [0.28, 0.12], "segments": [seg]}}
    with pytest.raises(ExperimentError) as e:
        parse_experiment(doc)
    assert e.value.field == field and "more than the 86400 s" in e.value.reason


def test_a_script_longer_than_a_day_in_all_is_refused():
    segs = [{"kind": "hold", "duration_s": 50_000.0}, {"kind": "hold", "duration_s": 50_000.0}]
    with pytest.raises(ExperimentError) as e:
        parse_experiment({"hand": {"start_m": [0.28, 0.12], "segments": segs}})
    assert e.value.field == "hand.segments" and "100000 s in all" in e.value.reason
    long = {"kind": "recorded_force", "start_m": [0.28, 0.12], "t_s": [0.0, 1e6],
            "force_n": [[0.0, 0.0], [0.0, 0.0]]}
    with pytest.raises(ExperimentError) as e:
        parse_experiment({"hand": long, "fidelity": "rigid"})
    assert e.value.field == "hand.t_s"
    ok = parse_experiment({"hand": {"start_m": [0.28, 0.12], "segments": [
        {"kind": "line", "to_m": [0.30, 0.12], "speed_m_per_s": 0.05},
        {"kind": "hold", "duration_s": 86_000.0}]}})
    assert ok.duration_s == pytest.approx(86_000.4)


# ------------------------------------------------------------------ 13: jams

class _Frame:
    def __init__(self, f):
        self.force_n = f


class _Result:
    def __init__(self, v, i, pfc=False):
        from brakebench.control.passive import Decision

        self.decision = Decision((0.0,) * 4, 0.0, 0.0, math.nan, 0, (False,) * 4, pfc, "free")
        self.v_m_per_s, self.current_a, self.max_penetration_m = v, i, 0.0


def test_account_counts_a_jam_once_it_has_lasted():
    from brakebench.control.passive import ControlParams

    exp = parse_experiment({"hand": {"start_m": [0.28, 0.12], "segments": [
        {"kind": "line", "to_m": [0.30, 0.12], "speed_m_per_s": 0.01}]}})
    run = ExperimentRun("x", exp)
    p, dt = ControlParams(), 1e-3
    n_short = int(JAM_MIN_S / dt) - 5
    for _ in range(n_short):  # too short to be a jam (a brake letting go)
        run.t_s += dt
        account(run, _Result((0.0, 0.0), (0.0,) * 4), _Frame((5.0, 0.0)), dt, (), p)
    account(run, _Result((0.05, 0.0), (0.0,) * 4), _Frame((5.0, 0.0)), dt, (), p)  # moves
    assert run.stop_hits == 0 and run.jammed_s == 0.0
    for _ in range(300):  # at rest, pushed, every brake released: a jam
        run.t_s += dt
        account(run, _Result((0.0, 0.0), (0.0,) * 4), _Frame((5.0, 0.0)), dt, (), p)
    for _ in range(100):  # held by a brake: not a jam
        account(run, _Result((0.0, 0.0), (0.0, 0.4, 0.0, 0.0)), _Frame((5.0, 0.0)), dt, (), p)
    assert run.stop_hits == 1
    assert run.jammed_s == pytest.approx(0.3) and run.jammed_moving_s == pytest.approx(0.3)
    assert run.stuck_s == 0.0


def _jam_doc(press_n: float) -> dict:
    """After's handle started 0.38 mm from its parallel-singularity stop, pulled toward it."""
    return {"name": "jam", "controller": "coercive", "walls": [], "fidelity": "rigid",
            "hand": {"start_m": [0.1395, 0.0], "segments": [
                {"kind": "hold", "duration_s": 0.1},
                {"kind": "line", "to_m": [0.12, 0.0], "speed_m_per_s": 0.02,
                 "press_n": [press_n, 0.0]}]}}


def test_brakebench_run_reports_a_jam_at_the_stop(tmp_path, capsys):
    """Over the bench and emulator processes (lockstep, Modbus TCP)."""
    p = tmp_path / "jam.json"
    p.write_text(json.dumps(_jam_doc(-84.0)))
    rc = main(["run", str(p), "--design", "after", "--data-dir", str(tmp_path / "data"),
               "--summary-json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out)
    assert s["status"] == "completed" and s["stuck_s"] == 0.0
    assert s["stop_hits"] >= 1
    assert s["jammed_moving_s"] > 0.5 and s["jammed_s"] >= s["jammed_moving_s"]
    rc = main(["run", str(EXAMPLES / "wall_following.json"), "--data-dir",
               str(tmp_path / "data"), "--summary-json"])
    s = json.loads(capsys.readouterr().out)
    assert rc == 0 and s["stop_hits"] == 0 and s["jammed_s"] == 0.0 and s["stuck_s"] > 0


# ------------------------------------------------------------------ through `brakebench serve`

class _Serve:
    """``brakebench serve`` (the emulated rig in lockstep) in its own session."""

    def __init__(self, data: Path):
        self.err = open(data.parent / "serve.err", "w+")  # noqa: SIM115 - closed in stop()
        self.p = subprocess.Popen(
            [sys.executable, "-m", "brakebench", "serve", "--port", "0", "--data-dir", str(data),
             "--emulator-mode", "lockstep"], stdout=subprocess.PIPE, stderr=self.err, text=True,
            start_new_session=True, env={**os.environ, "BRAKEBENCH_NO_REALTIME": "1"})
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(self.p.stdout),
                                       daemon=True)
        self.reader.start()
        t_end = time.monotonic() + 180
        while not any("/ui/#token=" in ln for ln in self.lines):
            if self.p.poll() is not None or time.monotonic() > t_end:
                self.stop()
                raise AssertionError(f"serve did not start: {self.lines}")
            time.sleep(0.05)
        m = next(re.search(r"(http://[^/]+)/ui/#token=(\S+)", ln) for ln in self.lines
                 if "/ui/#token=" in ln)
        self.c = httpx.Client(base_url=m.group(1), timeout=60,
                              headers={"Authorization": f"Bearer {m.group(2)}"})
        lease = self.c.post("/api/control", json={"client": "t", "force": True})
        lease.raise_for_status()
        self.c.headers["X-Bench-Lease"] = lease.json()["lease"]

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait()
        if hasattr(self, "c"):
            self.c.close()
        self.reader.join(10)
        self.p.stdout.close()
        self.err.close()


def test_serve_answers_422_for_a_singular_start_and_an_endless_script(tmp_path):
    serve = _Serve(tmp_path / "data")
    try:
        base = {"name": "bad", "walls": [], "fidelity": "rigid"}
        r = serve.c.post("/api/experiments", json={**base, "hand": {
            "start_m": list(SINGULAR_M), "segments": [{"kind": "hold", "duration_s": 0.5}]}})
        assert r.status_code == 422, r.text
        body = json.dumps(r.json())
        assert "hand.start_m" in body and "closure margin" in body
        r = serve.c.post("/api/experiments", json={**base, "hand": {
            "start_m": [0.28, 0.12],
            "segments": [{"kind": "line", "to_m": [0.30, 0.12], "speed_m_per_s": 1e-12}]}})
        assert r.status_code == 422, r.text
        body = json.dumps(r.json())
        assert "hand.segments[0].speed_m_per_s" in body and "86400" in body
        # an ordinary document is still queued
        r = serve.c.post("/api/experiments", json=json.loads(
            (EXAMPLES / "wall_following.json").read_text()))
        assert r.status_code in (200, 201), r.text
    finally:
        serve.stop()
