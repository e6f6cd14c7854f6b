"""The fused lockstep engine (runtime/fused.py) against the loop it fuses.

The loop here is the in-process lockstep run with the compiled plant and the compiled cycle
(``run_experiment(..., emulator_options={"plant_engine": "compiled"}, cycle_engine=
"compiled")``: what ``brakebench run X --transport inprocess --plant-engine compiled
--cycle-engine compiled`` runs). The tolerance is none: every column a lockstep run
determines (``log_bits``: all but the four host-timing columns, the cycle counted from the
run's first row) is the same bit for bit, and so are the summary's plant figures, the status
and the fault reason.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
from brakebench.control.design import load_design
from brakebench.control.loopstate import LoopRefused
from brakebench.emulator.plant import check_start
from brakebench.emulator.sensors import encoder_counts
from brakebench.runtime.fused import fallback_note, run_fused, unsupported
from brakebench.runtime.inprocess import (
    build_point,
    log_bits,
    run_experiment,
    run_point,
    summary_figures,
)
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from brakebench import jit

pytestmark = pytest.mark.skipif(not jit.available(), reason="the fused engine needs numba")

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
COMPILED = {"plant_engine": "compiled"}


def _example(name: str) -> dict:
    return json.loads((EXAMPLES / f"{name}.json").read_text())


def _loop(doc, **kw):
    return run_experiment(doc, rows=True, emulator_options=COMPILED, cycle_engine="compiled",
                          **kw)


def _fused(doc, **kw):
    return run_experiment(doc, rows=True, lockstep_engine="fused", **kw)


def _same(loop, fused) -> None:
    assert fused.summary["numerics"]["lockstep_engine"] == "fused"
    assert loop.summary["numerics"]["lockstep_engine"] == "loop"
    assert summary_figures(fused.summary) == summary_figures(loop.summary)
    assert fused.table.num_rows == loop.table.num_rows
    a, b = log_bits(loop.table), log_bits(fused.table)
    assert [c for c in a if a[c] != b[c]] == []


def test_wall_following_is_the_loops_run():
    doc = _example("wall_following")
    loop, fused = _loop(doc), _fused(doc)
    _same(loop, fused)
    s = fused.summary
    assert (s["status"], s["cycles"]) == ("completed", 4721)
    # the numerics the loop records, and the engine
    n_loop = {k: v for k, v in loop.summary["numerics"].items() if k != "lockstep_engine"}
    n_fused = {k: v for k, v in s["numerics"].items() if k != "lockstep_engine"}
    assert n_fused == n_loop


def test_the_log_files_are_the_loops(tmp_path):
    doc = _example("wall_following")
    doc["hand"]["segments"] = doc["hand"]["segments"][:2]  # 0.42 s
    loop = _loop(doc, data_dir=tmp_path / "loop")
    fused = _fused(doc, data_dir=tmp_path / "fused")
    import pyarrow.parquet as pq
    from brakebench.runtime.logwriter import read_log

    ta, tb = (pq.read_table(Path(r.log_dir) / "telemetry.parquet") for r in (loop, fused))
    assert log_bits(ta) == log_bits(tb) and log_bits(read_log(fused.log_dir)) == log_bits(tb)
    meta = json.loads((Path(fused.log_dir) / "meta.json").read_text())
    assert meta["numerics"]["lockstep_engine"] == "fused"
    assert meta["columns"] == json.loads((Path(loop.log_dir) / "meta.json").read_text()
                                         )["columns"]
    summary = json.loads((Path(fused.log_dir) / "summary.json").read_text())
    assert summary_figures(summary) == summary_figures(loop.summary)


def test_a_scene_it_cannot_run_goes_to_the_loop_and_says_why():
    guide = build_point(_example("circle_guide"), emulator_options=COMPILED,
                        cycle_engine="compiled")
    assert "guide" in unsupported(guide)
    doc = _example("wall_following")
    doc["hand"]["segments"] = doc["hand"]["segments"][:1]
    doc["controller"] = "smooth"
    r = _fused(doc)
    n = r.summary["numerics"]
    assert (n["lockstep_engine"], n["lockstep_engine_requested"]) == ("loop", "fused")
    assert "smooth" in n["lockstep_engine_fallback"]
    assert "ran the loop instead" in fallback_note(r.summary)
    with pytest.raises(ValueError, match="lockstep_engine: must be one of"):
        run_experiment(doc, lockstep_engine="fast")
    with pytest.raises(ValueError, match="fused cannot run this experiment: the scene has"):
        run_fused(guide)
    short = _example("wall_following")
    for change, why in ((dict(velocity_filter="window:4"), "velocity filter 'window'"),
                        (dict(integrator="karnopp"), "implicit integrator"),
                        (dict(fidelity={"level": "rigid", "sensor_noise": True}), "noise")):
        pt = build_point({**short, **change}, emulator_options=COMPILED,
                         cycle_engine="compiled")
        assert why in unsupported(pt)


@st.composite
def scenes(draw):
    """A short wall or circle scene, a hand that reaches it, presses and slides, a design,
    a memoryless controller and a velocity filter."""
    design = draw(st.sampled_from(["after", "before"]))
    x0 = draw(st.floats(0.26, 0.30))
    y0 = draw(st.floats(0.0, 0.14))
    try:
        check_start(design, (x0, y0))
    except ValueError:
        assume(False)
    gap = draw(st.floats(0.004, 0.03))
    k = draw(st.sampled_from([1e3, 1e5, 1e6, 1e7]))
    doc = {
        "name": "prop", "design": design,
        "controller": draw(st.sampled_from(["passive", "approximation", "coercive"])),
        "control_rate_hz": draw(st.sampled_from([500, 1000])),
        "hand": {"start_m": [x0, y0],
                 "stiffness_n_per_m": draw(st.floats(100.0, 800.0)),
                 "damping_ns_per_m": draw(st.floats(2.0, 20.0)),
                 "segments": [
                     {"kind": "hold", "duration_s": 0.02},
                     {"kind": "line", "to_m": [x0 + gap + 0.002, y0],
                      "speed_m_per_s": draw(st.floats(0.05, 0.3))},
                     {"kind": "follow_wall", "direction": [0.0, -1.0],
                      "speed_m_per_s": draw(st.floats(0.02, 0.1)),
                      "duration_s": draw(st.floats(0.05, 0.3)),
                      "press_n": [draw(st.floats(0.0, 6.0)), 0.0]}]},
        "fidelity": {"level": "rigid", "brake_lag": draw(st.booleans()),
                     "encoder_quantisation": True, "sensor_noise": False},
        "velocity_filter": draw(st.sampled_from(["lowpass:150", "lowpass:40", "diff"])),
        "seed": 0,
    }
    kind = draw(st.sampled_from(["wall", "circle", "polygon"]))
    if kind == "wall":
        ang = draw(st.floats(-0.4, 0.4))
        doc["walls"] = [{"point_m": [x0 + gap, y0], "normal": [-math.cos(ang), math.sin(ang)],
                         "stiffness_n_per_m": k}]
    elif kind == "polygon":
        x, h = x0 + gap, draw(st.floats(0.01, 0.05))
        doc["walls"] = []
        doc["shapes"] = [{"kind": "polygon", "side": "outside", "stiffness_n_per_m": k,
                          "vertices_m": [[x, y0 - h], [x + 0.04, y0 - h], [x + 0.04, y0 + h],
                                         [x, y0 + h]]}]
    else:
        r = draw(st.floats(0.01, 0.05))
        doc["walls"] = []
        doc["shapes"] = [{"kind": "circle", "center_m": [x0 + gap + r, y0], "radius_m": r,
                          "side": "outside", "stiffness_n_per_m": k}]
    return doc


#: profiles that fault some runs: a force limit the press passes, an encoder offset whose
#: loop-closure error grows past the tolerance as the handle moves
profiles = st.one_of(
    st.none(),
    st.builds(lambda f: {"force_max_n": f}, st.floats(1.0, 8.0)),
    st.builds(lambda j, o: {"encoder_offset_rad": [o if i == j else 0.0 for i in range(4)]},
              st.integers(0, 3), st.floats(-0.07, 0.07)))


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=scenes(), profile=profiles)
def test_random_scenes_hands_and_designs_agree(doc, profile):
    try:
        loop = _loop(copy.deepcopy(doc), profile=profile)
    except (LoopRefused, ValueError) as exc:  # a start the loop refuses: the same refusal
        with pytest.raises(type(exc), match="^" + re_escape(str(exc)) + "$"):
            _fused(doc, profile=profile)
        return
    _same(loop, _fused(doc, profile=profile))


def re_escape(s: str) -> str:
    import re

    return re.escape(s)


def _short_s8() -> dict:
    doc = _example("wall_following")
    doc["hand"]["segments"][2]["duration_s"] = 0.5
    return doc


@pytest.mark.parametrize("profile, reason", [
    ({"force_max_n": 2.0}, "handle force 3.6 N above the profile's force_max_n 2 N"),
    ({"force_scale": [1e308, 1e308]}, "non-finite sensor data (NaN/inf)"),
    ({"encoder_offset_rad": [0.0, 0.0, 0.0205, 0.0]}, "encoders inconsistent: loop-closure "
     "error 2.0 mm (> 2 mm; a frozen or slipping encoder?)"),
])
def test_faults_at_the_same_cycle_with_the_same_reason(profile, reason):
    """A limit (the profile's force), a non-finite value (a force past float64) and a refused
    cycle (an encoder offset the pose reaches mid-run)."""
    doc = _short_s8()
    loop, fused = _loop(doc, profile=profile), _fused(doc, profile=profile)
    _same(loop, fused)
    assert (fused.summary["status"], fused.summary["reason"]) == ("faulted", reason)
    assert fused.loop["fault"] == loop.loop["fault"] == reason


def test_a_singular_pose_is_refused_at_the_start_with_the_loops_words():
    """Encoder offsets that put the measured pose on the parallel singularity (links 3 and 4
    collinear), the closure check out of the way: the start's arm check refuses it."""
    doc = _short_s8()
    d = load_design("after")
    th = (0.3, 1.2, 0.5, -0.4)  # φ3 = φ4
    k = d.k
    sing = (th[0] / k[0], th[1] / k[1], th[2] / k[2] + th[0], th[3] / k[3] + th[1])
    probe = build_point(doc, emulator_options=COMPILED, cycle_engine="compiled")
    counts = encoder_counts(probe.rig.plant, probe.rig.state)
    scale = 2 * math.pi / probe.profile.encoder_counts_per_rev
    prof = {"encoder_offset_rad": [s - c * scale for s, c in zip(sing, counts, strict=True)]}
    errors = []
    for run in (run_point, run_fused):
        pt = build_point(doc, profile=prof, emulator_options=COMPILED, cycle_engine="compiled")
        pt.cycle = replace(pt.cycle, closure_tol_m=1e3)
        with pytest.raises(LoopRefused) as exc:
            run(pt)
        errors.append(str(exc.value))
    assert errors[0] == errors[1] == "start: singular pose: the force map is undefined"


def test_a_sweep_takes_the_engine_and_records_it(tmp_path):
    from brakebench.runtime.sweep import run_sweep
    from brakebench.runtime.sweepspec import parse_sweep

    doc = _example("wall_following")
    doc["hand"]["segments"] = doc["hand"]["segments"][:2]
    base = {"experiment": doc, "parameters": {"controller": ["passive", "coercive"]},
            "plant_engine": "compiled", "cycle_engine": "compiled"}
    loop = run_sweep(parse_sweep(base), tmp_path / "loop", progress=False).table
    spec = parse_sweep({**base, "lockstep_engine": "fused"})
    fused = run_sweep(spec, tmp_path / "fused", progress=False).table
    assert fused.column("lockstep_engine").to_pylist() == ["fused", "fused"]
    assert loop.column("lockstep_engine").to_pylist() == ["loop", "loop"]
    for c in ("status", "max_gamma_deg", "stuck_s", "max_penetration_m",
              "distance_along_wall_m", "cycles"):
        assert fused.column(c).to_pylist() == loop.column(c).to_pylist(), c
    assert set(fused.column("point_id").to_pylist()).isdisjoint(
        loop.column("point_id").to_pylist())  # a fused point has its own id
    with pytest.raises(ValueError, match="^lockstep_engine: must be one of"):
        parse_sweep({**base, "lockstep_engine": "fast"})


def test_python_sees_block_boundaries_progress_and_cancel():
    doc = _example("wall_following")
    seen = []
    pt = build_point(doc, emulator_options=COMPILED, cycle_engine="compiled")
    r = run_fused(pt, rows=True, block_cycles=500, progress=lambda t, d: seen.append((t, d)),
                  cancel=lambda: len(seen) >= 2)
    assert [round(t, 3) for t, _ in seen] == [0.499, 0.999] and seen[0][1] == 4.72
    assert (r.summary["status"], r.summary["reason"]) == ("stopped", "cancelled")
    assert r.table.num_rows == 1000
    full = _loop(doc)
    assert log_bits(r.table) == log_bits(full.table.slice(0, 1000))


def _short_file(tmp_path, doc=None) -> Path:
    doc = doc or _example("wall_following")
    doc["hand"]["segments"] = doc["hand"]["segments"][:2]
    p = tmp_path / "short.json"
    p.write_text(json.dumps(doc))
    return p


def _parquet_bits(out: Path):
    import pyarrow.parquet as pq

    (log,) = (out / "logs").iterdir()
    return log, log_bits(pq.read_table(log / "telemetry.parquet"))


def test_the_command_lines_take_the_engine(tmp_path, capsys):
    from brakebench.cli import main

    exp = _short_file(tmp_path)
    assert main(["run", str(exp), "--lockstep-engine", "fused", "--data-dir",
                 str(tmp_path / "f"), "--summary-json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["numerics"]["lockstep_engine"] == "fused"
    assert main(["run", str(exp), "--transport", "inprocess", "--plant-engine", "compiled",
                 "--cycle-engine", "compiled", "--data-dir", str(tmp_path / "l"),
                 "--summary-json"]) == 0
    assert json.loads(capsys.readouterr().out)["numerics"]["lockstep_engine"] == "loop"
    log, bits = _parquet_bits(tmp_path / "f")
    assert bits == _parquet_bits(tmp_path / "l")[1]
    # replay: the source's script, on the fused engine
    assert main(["replay", str(log), "--mode", "intent", "--out", str(tmp_path / "r"),
                 "--lockstep-engine", "fused", "--summary-json"]) == 0
    assert json.loads(capsys.readouterr().out)["numerics"]["lockstep_engine"] == "fused"
    # a bad combination: one line, exit 2
    assert main(["run", str(exp), "--lockstep-engine", "fused", "--realtime"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["brakebench: error: --lockstep-engine: fused runs the emulator in lockstep "
                   "in this process; it needs --rig emulator and no --realtime"]
    with pytest.raises(SystemExit) as exc:
        main(["run", str(exp), "--lockstep-engine", "fast"])
    assert exc.value.code == 2
    # what it cannot run: the loop, said in one line
    doc = _example("wall_following")
    doc["controller"] = "smooth"
    assert main(["run", str(_short_file(tmp_path, doc)), "--lockstep-engine", "fused",
                 "--data-dir", str(tmp_path / "s"), "--summary-json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["numerics"]["lockstep_engine"] == "loop"
    assert "brakebench: --lockstep-engine fused: ran the loop instead (controller 'smooth' " \
           "has a memory" in out.err
    # a sweep
    spec = tmp_path / "sweep.json"
    spec.write_text(json.dumps({"experiment": "short.json",
                                "parameters": {"controller": ["passive", "coercive"]}}))
    assert main(["sweep", str(spec), "--lockstep-engine", "fused", "--no-progress", "--json",
                 "--out", str(tmp_path / "sw")]) == 0
    import pyarrow.parquet as pq

    t = pq.read_table(tmp_path / "sw" / "points.parquet")
    assert t.column("lockstep_engine").to_pylist() == ["fused", "fused"]
