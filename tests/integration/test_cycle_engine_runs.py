"""The compiled control cycle in lockstep runs and sweeps: chosen by ``cycle_engine``, recorded
in the run's numerics, the same log over both transports and as the Python cycle's."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from brakebench.control.cycle import compute_cycle
from brakebench.runtime.inprocess import build_point, log_bits, run_experiment, summary_figures
from brakebench.runtime.sweep import run_sweep
from brakebench.runtime.sweepspec import SweepSpecError, expand, parse_sweep, point_id

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"
COMPILED_PLANT = {"plant_engine": "compiled"}


def _doc(follow_s: float | None = None) -> dict:
    doc = json.loads(EXAMPLE.read_text())
    if follow_s is not None:
        doc["hand"]["segments"][2]["duration_s"] = follow_s
    return doc


def test_section8_compiled_cycle_is_the_python_cycle():
    """§8 (design after, coercive, compiled plant, the whole run) with the compiled control
    cycle against the Python one: the same kernels in both engines, so the same log bit for bit
    and the same summary (the run's numerics aside, which name the engine)."""
    doc = {**_doc(), "design": "after", "controller": "coercive"}
    py = run_experiment(doc, rows=True, emulator_options=COMPILED_PLANT)
    jit = run_experiment(doc, rows=True, emulator_options=COMPILED_PLANT, cycle_engine="compiled")
    a, b = py.summary, jit.summary
    assert a["numerics"]["cycle_engine"] == "python"
    assert b["numerics"]["cycle_engine"] == "compiled"
    assert a["numerics"]["plant_engine"] == b["numerics"]["plant_engine"] == "compiled"
    assert a["status"] == b["status"] == "completed"
    assert py.table.num_rows == jit.table.num_rows > 4000
    assert len(a["reference_forces_used"]) >= 2 and a["max_penetration_m"] > 0
    assert summary_figures(a) == summary_figures(b)
    assert log_bits(py.table) == log_bits(jit.table)


def test_the_default_is_the_python_cycle_and_a_bad_engine_names_the_field():
    doc = _doc(0.2)
    assert build_point(doc).loop_config.cycle_engine == "python"
    assert build_point(doc, cycle_engine="compiled").loop_config.cycle_engine == "compiled"
    r = run_experiment(doc)
    assert r.summary["numerics"]["cycle_engine"] == "python"
    plugged = run_experiment(doc, compute=compute_cycle, cycle_engine="compiled")
    assert plugged.summary["numerics"]["cycle_engine"] == "plugged-in"  # compute= wins
    for bad in ("fast", "", None):
        with pytest.raises(ValueError, match="^cycle_engine: "):
            run_experiment(doc, cycle_engine=bad)


def test_a_scene_the_compiled_cycle_does_not_cover_is_recorded_as_python():
    """The compiled cycle hands a controller with a memory (``smooth``) to the Python one: the
    run's numerics say so rather than claim the compiled cycle."""
    r = run_experiment({**_doc(0.2), "controller": "smooth"}, cycle_engine="compiled")
    assert r.summary["status"] == "completed"
    assert r.summary["numerics"]["cycle_engine"] == "python"


def _cli_run(args: list[str], capsys) -> dict:
    rc = main(["run", *args, "--summary-json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    return json.loads(out)


def test_modbus_compiled_cycle_equals_inprocess_compiled_cycle_bit_for_bit(tmp_path, capsys):
    """``brakebench run --cycle-engine compiled`` over Modbus TCP (bench and emulator
    processes) and in this process: the same log and summary, as the Python cycle is across
    transports (tests/integration/test_inprocess.py)."""
    doc = {**_doc(1.0), "design": "before", "controller": "coercive"}
    p = tmp_path / "exp.json"
    p.write_text(json.dumps(doc))
    s_tcp = _cli_run([str(p), "--cycle-engine", "compiled", "--plant-engine", "compiled",
                      "--data-dir", str(tmp_path / "tcp")], capsys)
    r = run_experiment(doc, rows=True, emulator_options=COMPILED_PLANT, cycle_engine="compiled")
    tcp = pq.read_table(Path(s_tcp["log_path"]) / "telemetry.parquet")
    meta = json.loads((Path(s_tcp["log_path"]) / "meta.json").read_text())
    assert s_tcp["status"] == r.summary["status"] == "completed"
    assert s_tcp["numerics"]["cycle_engine"] == meta["numerics"]["cycle_engine"] == "compiled"
    assert s_tcp["numerics"]["transport"] == "modbus"
    assert tcp.num_rows == r.table.num_rows > 1500
    assert log_bits(tcp) == log_bits(r.table)
    assert summary_figures(s_tcp) == summary_figures(r.summary)
    assert s_tcp["numerics"] == {**r.summary["numerics"], "transport": "modbus"}


def test_run_cycle_engine_flag_inprocess_and_a_bad_value(tmp_path, capsys):
    p = tmp_path / "exp.json"
    p.write_text(json.dumps(_doc(0.3)))
    base = [str(p), "--transport", "inprocess", "--data-dir", str(tmp_path / "data")]
    py = _cli_run(base, capsys)
    jit = _cli_run([*base, "--cycle-engine", "compiled"], capsys)
    assert py["numerics"]["cycle_engine"] == "python"
    assert jit["numerics"]["cycle_engine"] == "compiled"
    meta = json.loads((Path(jit["log_path"]) / "meta.json").read_text())
    assert meta["numerics"]["cycle_engine"] == "compiled"
    assert jit["status"] == py["status"] == "completed" and jit["cycles"] == py["cycles"]
    with pytest.raises(SystemExit) as e:  # argparse's choices: one line, exit 2
        main(["run", *base, "--cycle-engine", "cython"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "--cycle-engine" in err


def _spec(**over) -> dict:
    d = {"experiment": _doc(0.1), "mode": "grid",
         "parameters": {"design": ["before", "after"]}}
    d.update(over)
    return d


def test_sweep_cycle_engine_runs_its_own_points_and_records_the_engine(tmp_path):
    """``cycle_engine: compiled``: other point ids (a resume never mixes cycles), the ids of
    the Python cycle unchanged (with either plant), the engine in sweep.json and in each row."""
    py, jit = parse_sweep(_spec()), parse_sweep(_spec(cycle_engine="compiled"))
    assert py.cycle_engine == "python" and jit.cycle_engine == "compiled"
    pts_py, pts_jit = expand(py), expand(jit)
    ids_py, ids_jit = [p.point_id for p in pts_py], [p.point_id for p in pts_jit]
    assert set(ids_py).isdisjoint(ids_jit)
    assert ids_py == [point_id(p.doc) for p in pts_py]
    assert ids_py == [p.point_id for p in expand(parse_sweep(_spec(cycle_engine="python")))]
    plant = [p.point_id for p in expand(parse_sweep(_spec(plant_engine="compiled")))]
    assert plant == [point_id(p.doc, "compiled") for p in pts_py]  # as before cycle_engine
    both = [p.point_id for p in expand(parse_sweep(_spec(plant_engine="compiled",
                                                         cycle_engine="compiled")))]
    assert len(set(ids_py) | set(ids_jit) | set(plant) | set(both)) == 8
    a = run_sweep(py, tmp_path / "s", progress=False)
    b = run_sweep(jit, tmp_path / "s", progress=False)
    assert a.ran == b.ran == 2  # the same directory: the Python cycle's rows are not reused
    assert json.loads((tmp_path / "s" / "sweep.json").read_text())["cycle_engine"] == "compiled"
    ra = {r["index"]: r for r in a.table.to_pylist()}
    rb = {r["index"]: r for r in b.table.to_pylist()}
    for i in (0, 1):
        assert ra[i]["cycle_engine"] == "python" and rb[i]["cycle_engine"] == "compiled"
        assert ra[i]["plant_engine"] == rb[i]["plant_engine"] == "python"
        assert ra[i]["status"] == rb[i]["status"] == "completed"
        assert ra[i]["cycles"] == rb[i]["cycles"]
        assert ra[i]["reference_forces_used"] == rb[i]["reference_forces_used"]
        assert rb[i]["max_gamma_deg"] == pytest.approx(ra[i]["max_gamma_deg"], abs=1e-6)
        assert rb[i]["max_penetration_m"] == pytest.approx(ra[i]["max_penetration_m"],
                                                           abs=1e-9)


@pytest.mark.parametrize("bad", ["fortran", "auto", None, 1])
def test_sweep_spec_refuses_a_bad_cycle_engine(bad):
    with pytest.raises(SweepSpecError) as ei:
        parse_sweep(_spec(cycle_engine=bad))
    assert str(ei.value).startswith("cycle_engine: must be one of ['python', 'compiled']")
    assert ei.value.field == "cycle_engine" and "\n" not in str(ei.value)
