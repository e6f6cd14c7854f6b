"""Design by simulation: the scripts, the simulated score, its penalties, the seeded optimiser
and ``brakebench optimize --objective simulated``. Short scripts (≈0.5 s of plant time) and a
handful of evaluations keep it fast."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from brakebench.control.design import load_design
from brakebench.control.optimize import x_from_design
from brakebench.runtime.simdesign import (
    DEFAULT_SCRIPTS,
    SECTION8,
    ScriptsError,
    SimObjective,
    SimSettings,
    build_scripts,
    default_scripts,
    fault_score,
    infeasible_score,
    load_scripts,
    optimize_simulated,
    script_score,
)
from brakebench.runtime.sweep import Executor

from brakebench import jit
from brakebench.cli import main

ROOT = Path(__file__).resolve().parents[2]
#: §8 cut to 0.1 s along the wall and a 0.05 s final hold: 0.57 s of plant time
SHORT = {"short": {"hand.segments.2.duration_s": 0.1, "hand.segments.3.duration_s": 0.05}}
#: in bounds, but l2..l4 of 0.1 m cannot reach §8's hand path (x ≈ 0.3 m, y 0.12 → -0.08 m)
UNREACHABLE = [1.0, 0.34, 0.34, 0.34, 0.5, 0.5]


def short_scripts():
    return build_scripts(SECTION8, SHORT)


def test_section8_is_the_example():
    assert json.loads((ROOT / "examples" / "wall_following.json").read_text()) == SECTION8


def test_default_scripts_are_section8_and_two_hand_variants():
    sc = default_scripts()
    assert [s.name for s in sc] == list(DEFAULT_SCRIPTS)
    s8 = sc[0].doc
    assert {k: v for k, v in s8.items() if k != "name"} == {
        k: v for k, v in SECTION8.items() if k != "name"}
    fast = sc[1].doc["hand"]["segments"][2]
    assert fast["speed_m_per_s"] == 0.1 and fast["duration_s"] == 2.0
    assert sc[2].doc["hand"]["segments"][2]["press_n"] == [6.0, 0.0]
    # the hand target path: start, onto the wall, 0.2 m along -y, in every script
    for s in sc:
        assert np.allclose(s.path_m[0], [0.28, 0.12])
        assert np.allclose(s.path_m[-1], [0.302, -0.08])


def test_objective_of_after_is_finite_and_reproducible():
    x = x_from_design(load_design("after"))
    a = SimObjective(short_scripts()).evaluate_many([x])[0]
    b = SimObjective(short_scripts()).evaluate_many([x])[0]  # no shared cache
    assert a.feasible and math.isfinite(a.score) and a.violation == 0
    (f,) = a.scripts
    assert f.status == "completed" and math.isclose(f.duration_s, 0.57)
    assert math.isclose(a.score, f.stuck_s / f.duration_s + f.max_gamma_deg / 90.0)
    assert a.score == b.score and a.scripts[0].max_gamma_deg == b.scripts[0].max_gamma_deg


def test_weights_trade_the_terms():
    x = x_from_design(load_design("after"))
    stuck = SimObjective(short_scripts(), SimSettings(weights=(1.0, 0.0))).evaluate_many([x])[0]
    f = stuck.scripts[0]
    assert math.isclose(stuck.score, f.stuck_s / f.duration_s)


def test_a_design_that_cannot_reach_the_path_is_penalised_not_run():
    obj = SimObjective(short_scripts())
    v = obj.violation(UNREACHABLE)
    ev = obj.evaluate_many([UNREACHABLE])[0]
    assert v > 0 and not ev.feasible and ev.scripts == ()
    assert ev.score == infeasible_score(obj.settings, v) > fault_score(obj.settings)
    # just inside the bounds and reaching: no violation; a bound crossed: a violation
    assert obj.violation([1, 1, 1, 1, 0.1, 0.1]) == 0
    assert obj.violation([1, 1, 1, 1, 0.1, 0.099]) > 0


def test_the_working_volume_can_be_required_as_well():
    from brakebench.control.workspace import load_workspace

    _, table1 = load_workspace("table1")
    # short l1, l2: reaches the strip along the wall but not most of table1
    x = [0.4229, 0.5070, 0.8914, 0.9774, 0.9996, 0.1221]
    assert SimObjective(short_scripts()).violation(x) == 0
    vol = SimObjective(short_scripts(), reach_m=table1)
    assert vol.violation(x) > 0
    assert vol.violation(x_from_design(load_design("after"))) == 0
    assert not vol.evaluate_many([x])[0].feasible


def test_a_run_that_does_not_complete_scores_the_fault_penalty():
    s = SimSettings()
    ok = {"script": "a", "status": "completed", "duration_s": 1.0, "stuck_s": 0.5,
          "max_gamma_deg": 45.0}
    assert script_score(ok, s).score == 1.0
    for bad in ({"status": "faulted"}, {"status": "error", "duration_s": None},
                {"max_gamma_deg": None}, {"max_gamma_deg": math.nan}, {"duration_s": 0.0}):
        f = script_score({**ok, **bad}, s)
        assert f.score == fault_score(s) == 4.0, bad


def test_scripts_document_and_its_errors(tmp_path):
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"experiment": str(ROOT / "examples" / "wall_following.json"),
                             "scripts": SHORT}))
    (sc,) = load_scripts(f)
    assert sc.name == "short" and sc.doc["hand"]["segments"][2]["duration_s"] == 0.1
    with pytest.raises(ScriptsError, match="scripts.x.design.l1"):
        build_scripts(SECTION8, {"x": {"design.l1": 0.2}})
    with pytest.raises(ScriptsError, match="scripts.x.hand.segments.9"):
        build_scripts(SECTION8, {"x": {"hand.segments.9.duration_s": 1.0}})
    with pytest.raises(ScriptsError, match="scripts.x"):
        build_scripts(SECTION8, {"x": {"hand.segments.2.speed_m_per_s": -1.0}})
    f.write_text("{{")
    with pytest.raises(ScriptsError, match="--scripts"):
        load_scripts(f)
    f.write_text(json.dumps({"scripts": SHORT, "extra": 1}))
    with pytest.raises(ScriptsError, match="extra"):
        load_scripts(f)


def test_optimiser_with_a_seed_gives_the_same_design_in_process_and_on_two_workers():
    seeds = [load_design("after")]
    calls = []
    a = optimize_simulated(SimObjective(short_scripts()), seeds=seeds, maxiter=1, popsize=1,
                           seed=3, callback=calls.append)
    with Executor(workers=2) as ex:
        b = optimize_simulated(SimObjective(short_scripts(), executor=ex), seeds=seeds,
                               maxiter=1, popsize=1, seed=3)
    assert a.best.x == b.best.x and a.best.score == b.best.score
    assert a.design.l_m == b.design.l_m and a.design.k == b.design.k
    # 6 members, 2 generations' batches; the seed is one of them and is not run twice
    assert a.n_eval <= 12 and [c.generation for c in calls] == [0, 1]
    assert calls[-1].n_total == 12 and calls[-1].n_eval == a.n_eval
    assert a.seeds[0].x == tuple(round(v, 12) for v in x_from_design(seeds[0]))
    assert a.best.score <= a.seeds[0].score and a.best.score == calls[-1].best.score
    lo, hi = 0.1 / 0.3, 1.0
    assert all(lo - 1e-12 <= v <= hi + 1e-12 for v in a.best.x[:4])


def test_optimiser_budget_errors():
    obj = SimObjective(short_scripts())
    with pytest.raises(ValueError, match="--popsize"):
        optimize_simulated(obj, popsize=0)
    with pytest.raises(ValueError, match="--seed"):
        optimize_simulated(obj, seed=-1)


def _err(capsys, argv):
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    return rc, err.strip().splitlines()


@pytest.mark.parametrize("argv, needle", [
    (["--popsize", "3"], "--popsize"),
    (["--workers", "2"], "--workers"),
    (["--seed", "1"], "--seed"),
    (["--scripts", "x.json"], "--scripts"),
    (["--reach", "path"], "--reach"),
    (["--objective", "simulated", "--xatol", "1e-3"], "--xatol"),
    (["--objective", "simulated", "--progress-every", "3"], "--progress-every"),
    (["--objective", "simulated", "--workers", "0"], "--workers"),
    (["--objective", "simulated", "--workers", "300"], "--workers"),
    (["--objective", "simulated", "--popsize", "0"], "--popsize"),
    (["--objective", "simulated", "--seed", "-1"], "--seed"),
    (["--objective", "simulated", "--scheduler", "nowhere"], "--scheduler"),
    (["--objective", "simulated", "--scheduler", "tcp://h:1", "--workers", "2"], "--scheduler"),
    (["--objective", "simulated", "--sim-weights", "0,0"], "--sim-weights"),
    (["--objective", "simulated", "--sim-weights", "1"], "--sim-weights"),
    (["--objective", "simulated", "--scripts", "/no/such.json"], "--scripts"),
    (["--objective", "nope"], "--objective"),
])
def test_optimize_flag_errors(capsys, tmp_path, argv, needle):
    rc, lines = _err(capsys, ["optimize", *argv, "--out", str(tmp_path / "o.json")])
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0].startswith("brakebench: error:") and needle in lines[0]
    assert not (tmp_path / "o.json").exists()


def test_objective_gp_is_the_default(capsys, tmp_path):
    vol = tmp_path / "v.json"
    vol.write_text(json.dumps({"kind": "polar", "r_m": [0.35, 0.5], "n_r": 4,
                               "angle_deg": [-61, 61], "n_angle": 3}))
    base = ["optimize", "--workspace", str(vol), "--maxiter", "30", "--quiet", "--json"]
    docs = []
    for extra in ([], ["--objective", "gp"]):
        assert main([*base, *extra, "--out", str(tmp_path / "o.json")]) == 0
        d = json.loads(capsys.readouterr().out)
        d.pop("time_s")
        docs.append(d)
    assert docs[0] == docs[1] and "objective" not in docs[0]


def test_cli_simulated_writes_the_design_and_its_figures(capsys, tmp_path):
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"scripts": SHORT}))
    out = tmp_path / "sim.json"
    assert main(["optimize", "--objective", "simulated", "--scripts", str(f), "--maxiter", "1",
                 "--popsize", "1", "--seed", "2", "--out", str(out), "--json"]) == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert "[gen 0/1 eval" in cap.err and "ETA" in cap.err and "[gen 1/1" in cap.err
    d = load_design(out)
    assert list(d.l_m) == doc["l_m"] and list(d.k) == doc["k"]
    assert doc["objective"] == "simulated" and doc["scripts"] == ["short"]
    assert [s["design"] for s in doc["seeds"]] == ["before", "after", "gp-optimum"]
    assert doc["score"] <= min(s["score"] for s in doc["seeds"])
    (ps,) = doc["per_script"]
    assert ps["name"] == "short" and ps["status"] == "completed"
    assert doc["n_eval"] <= 12 and 1 <= doc["n_run"] <= doc["n_eval"] and doc["cpu_s"] > 0
    assert doc["GP_a"] > 0 and doc["GP_f"] > 0 and doc["wall_s"] > 0
    assert doc["reach"] == "volume" and doc["invalid"] == 0  # it serves all of table1
    assert doc["lockstep_engine"] == "loop" and doc["lockstep_engine_fallback"] is None
    assert ps["lockstep_engine"] == "loop"


@pytest.mark.skipif(not jit.available(), reason="the fused engine needs numba")
def test_cli_simulated_names_the_lockstep_engine_and_a_script_that_fell_back(capsys, tmp_path):
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"scripts": {**SHORT, "smooth": {**SHORT["short"],
                                                             "controller": "smooth"}}}))
    argv = ["optimize", "--objective", "simulated", "--scripts", str(f), "--maxiter", "1",
            "--popsize", "1", "--lockstep-engine", "fused", "--out", str(tmp_path / "o.json"),
            "--quiet"]
    assert main([*argv, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["lockstep_engine"] == "fused"
    assert {p["name"]: p["lockstep_engine"] for p in doc["per_script"]} == {
        "short": "fused", "smooth": "loop"}
    (why,) = doc["lockstep_engine_fallback"].values()
    assert list(doc["lockstep_engine_fallback"]) == ["smooth"] and "'smooth'" in why
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "lockstep engine fused" in out
    assert "script smooth: --lockstep-engine fused: ran the loop instead (controller" in out
