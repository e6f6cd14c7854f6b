"""Sweeps: the spec (grid, random, errors), resuming, determinism, and the executors agree."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from brakebench.runtime.sweep import JOURNAL, OTHER, TABLE, comparable, run_sweep
from brakebench.runtime.sweepspec import SweepSpecError, expand, parse_sweep

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _short_doc() -> dict:
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.1  # ~0.6 s of plant time per point
    return doc


def _spec(**over) -> dict:
    d = {"experiment": _short_doc(), "mode": "grid",
         "parameters": {"design": ["before", "after"],
                        "walls.0.stiffness_n_per_m": [1e6, 1e7],
                        "controller": ["approximation", "coercive"]}}
    d.update(over)
    return d


def test_grid_is_the_product_in_key_order_last_fastest():
    pts = expand(parse_sweep(_spec()))
    assert len(pts) == 8
    assert [p.inputs["controller"] for p in pts[:2]] == ["approximation", "coercive"]
    assert [p.inputs["design"] for p in pts] == ["before"] * 4 + ["after"] * 4
    assert pts[1].doc["walls"][0]["stiffness_n_per_m"] == 1e6
    assert pts[2].doc["walls"][0]["stiffness_n_per_m"] == 1e7
    assert len({p.point_id for p in pts}) == 8


def test_linspace_logspace_and_design_parameters():
    pts = expand(parse_sweep(_spec(parameters={
        "design.l3": {"linspace": [0.11, 0.13, 3]},
        "walls.0.point_m.0": {"logspace": [-1, -0.5, 2]}})))
    assert [round(p.inputs["design.l3"], 12) for p in pts[::2]] == [0.11, 0.12, 0.13]
    d = pts[2].doc["design"]
    assert isinstance(d, dict) and d["l_m"][2] == pytest.approx(0.12)
    assert d["l_m"][0] == 0.3 and d["name"].startswith("after+l3=")
    assert pts[1].doc["walls"][0]["point_m"][0] == pytest.approx(10 ** -0.5)


def test_random_sample_is_deterministic_for_a_seed_and_changes_with_it():
    spec = {"experiment": _short_doc(), "mode": "random", "samples": 20, "seed": 7,
            "parameters": {"hand.segments.2.speed_m_per_s": {"uniform": [0.02, 0.08]},
                           "walls.0.stiffness_n_per_m": {"loguniform": [1e5, 1e7]},
                           "controller": {"choice": ["approximation", "coercive"]}}}
    a, b = expand(parse_sweep(spec)), expand(parse_sweep(json.loads(json.dumps(spec))))
    assert [p.point_id for p in a] == [p.point_id for p in b]
    speeds = [p.inputs["hand.segments.2.speed_m_per_s"] for p in a]
    assert all(0.02 <= s < 0.08 for s in speeds) and len(set(speeds)) == 20
    k = [p.inputs["walls.0.stiffness_n_per_m"] for p in a]
    assert all(1e5 <= x <= 1e7 for x in k)
    assert {p.inputs["controller"] for p in a} == {"approximation", "coercive"}
    c = expand(parse_sweep({**spec, "seed": 8}))
    assert [p.point_id for p in c] != [p.point_id for p in a]


@pytest.mark.parametrize("over,field", [
    ({"mode": "spiral"}, "mode"),
    ({"parameters": {}}, "parameters"),
    ({"parameters": {"walls.3.stiffness_n_per_m": [1.0]}}, "parameters.walls.3.stiffness_n_per_m"),
    ({"parameters": {"hand.nothing.x": [1.0]}}, "parameters.hand.nothing.x"),
    ({"parameters": {"design.l9": [0.1]}}, "parameters.design.l9"),
    ({"parameters": {"controller": {"uniform": [0, 1]}}}, "parameters.controller.uniform"),
    ({"parameters": {"controller": ["magic"]}}, "parameters.controller"),
    ({"parameters": {"design.l3": {"linspace": [0.1, 0.2]}}}, "parameters.design.l3.linspace"),
    ({"parameters": {"design.l3": {"linspace": [0.1, 0.2, 0]}}},
     "parameters.design.l3.linspace[2]"),
    ({"parameters": {"design.l3": []}}, "parameters.design.l3"),
    ({"samples": 5}, "samples"),
    ({"mode": "random", "samples": 0}, "samples"),
    ({"seed": -1}, "seed"),
    ({"experiment": {"controller": "magic"}}, "experiment"),
    ({"colour": "red"}, "colour"),
    ({"plant_engine": "fortran"}, "plant_engine"),
])
def test_bad_specs_name_the_field(over, field):
    with pytest.raises(SweepSpecError) as ei:
        expand(parse_sweep(_spec(**over)))
    assert str(ei.value).startswith(field + ":"), str(ei.value)
    assert "\n" not in str(ei.value)


def test_compiled_plant_engine_runs_its_own_points(tmp_path):
    """``plant_engine: compiled`` gives other point ids (a re-run with the other engine does not
    take the Python step's rows as its own), runs the numba step and agrees with the Python
    step to rounding."""
    base = _spec(parameters={"design": ["before", "after"]})
    py, jit = parse_sweep(base), parse_sweep({**base, "plant_engine": "compiled"})
    assert py.plant_engine == "python" and jit.plant_engine == "compiled"
    ids_py, ids_jit = ([p.point_id for p in expand(s)] for s in (py, jit))
    assert set(ids_py).isdisjoint(ids_jit)
    assert ids_py == [p.point_id for p in expand(parse_sweep({**base, "plant_engine": "python"}))]
    a = run_sweep(py, tmp_path / "s", progress=False)
    b = run_sweep(jit, tmp_path / "s", progress=False)
    assert a.ran == b.ran == 2  # the same directory: nothing of the other engine is reused
    assert json.loads((tmp_path / "s" / "sweep.json").read_text())["plant_engine"] == "compiled"
    ra = {r["index"]: r for r in a.table.to_pylist()}
    rb = {r["index"]: r for r in b.table.to_pylist() if r["point_id"] in ids_jit}
    for i in (0, 1):
        assert ra[i]["status"] == rb[i]["status"] == "completed"
        assert ra[i]["cycles"] == rb[i]["cycles"]
        assert rb[i]["max_gamma_deg"] == pytest.approx(ra[i]["max_gamma_deg"], abs=1e-6)
        assert rb[i]["max_penetration_m"] == pytest.approx(ra[i]["max_penetration_m"],
                                                           abs=1e-9)
    # the Python step's rows are kept beside the table, not dropped: running that document
    # again into the directory runs nothing and gives its table back
    assert b.table.num_rows == 2 and set(b.table.column("point_id").to_pylist()) == set(ids_jit)
    kept = [json.loads(line) for line in (tmp_path / "s" / OTHER).read_text().splitlines()]
    assert sorted(r["point_id"] for r in kept) == sorted(ids_py)
    again = run_sweep(py, tmp_path / "s", progress=False)
    assert (again.ran, again.skipped) == (0, 2)
    assert comparable(again.table).equals(comparable(a.table))
    kept = [json.loads(line) for line in (tmp_path / "s" / OTHER).read_text().splitlines()]
    assert sorted(r["point_id"] for r in kept) == sorted(ids_jit)


def test_a_random_range_in_a_grid_is_refused_and_loguniform_needs_positive_low():
    with pytest.raises(SweepSpecError, match=r"^parameters.seed.uniform: is for random"):
        parse_sweep(_spec(parameters={"seed": {"uniform": [0, 1]}}))
    with pytest.raises(SweepSpecError, match=r"loguniform: needs 0 < low"):
        parse_sweep(_spec(mode="random", samples=2,
                          parameters={"walls.0.stiffness_n_per_m": {"loguniform": [0, 1]}}))


def test_sweep_cli_bad_spec_is_one_line_exit_2(tmp_path, capsys):
    p = tmp_path / "s.json"
    p.write_text(json.dumps(_spec(parameters={"walls.3.stiffness_n_per_m": [1.0]})))
    assert main(["sweep", str(p), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "parameters.walls.3.stiffness_n_per_m" in err


def _small(n_stiff: int = 3) -> dict:
    return _spec(parameters={"design": ["before", "after"],
                             "walls.0.stiffness_n_per_m": [1e5, 1e6, 1e7][:n_stiff]})


def test_resume_skips_finished_points_and_reruns_a_deleted_row(tmp_path):
    spec = parse_sweep(_small())
    out = tmp_path / "out"
    first = run_sweep(spec, out, progress=False, max_points=2)  # an interrupted run
    assert (first.ran, first.skipped, first.table.num_rows) == (2, 0, 2)
    seen: list[str] = []
    second = run_sweep(spec, out, progress=False, on_row=lambda r: seen.append(r["point_id"]))
    assert (second.ran, second.skipped) == (4, 2)
    assert set(seen).isdisjoint(first.table.column("point_id").to_pylist())
    full = pq.read_table(out / TABLE)
    assert full.num_rows == 6 and full.column("index").to_pylist() == list(range(6))
    assert set(full.column("status").to_pylist()) == {"completed"}
    # delete one row from the table: only that point runs again, with the same result
    pq.write_table(full.filter(full.column("index").to_numpy() != 3), out / TABLE)
    seen.clear()
    third = run_sweep(spec, out, progress=False, on_row=lambda r: seen.append(r["index"]))
    assert (third.ran, third.skipped, seen) == (1, 5, [3])
    assert comparable(third.table).equals(comparable(full))
    # a killed run leaves its rows in the journal: they count as finished
    row = next(r for r in full.to_pylist() if r["index"] == 4)
    pq.write_table(full.filter(full.column("index").to_numpy() != 4), out / TABLE)
    (out / JOURNAL).write_text(json.dumps(row) + "\n")
    assert run_sweep(spec, out, progress=False).ran == 0


def test_same_spec_same_table_in_this_process_and_on_a_process_pool(tmp_path):
    spec = parse_sweep(_small(2))
    a = run_sweep(spec, tmp_path / "a", progress=False)
    b = run_sweep(spec, tmp_path / "b", workers=2, progress=False)
    assert a.table.num_rows == 4
    assert comparable(a.table).equals(comparable(b.table))
    assert len(set(b.table.column("host_pid").to_pylist())) >= 1


def test_process_pool_and_dask_local_cluster_give_the_same_table(tmp_path, capsys):
    from dask.distributed import LocalCluster

    p = tmp_path / "s.json"
    p.write_text(json.dumps(_spec(parameters={
        "design": ["before", "after"], "controller": ["approximation", "coercive"],
        "walls.0.stiffness_n_per_m": [1e6, 1e7]})))
    assert main(["sweep", str(p), "--out", str(tmp_path / "pool"), "--workers", "2",
                 "--no-progress", "--json"]) == 0
    pool = json.loads(capsys.readouterr().out)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        assert main(["sweep", str(p), "--out", str(tmp_path / "dask"), "--scheduler",
                     cluster.scheduler_address, "--no-progress", "--json"]) == 0
    dask = json.loads(capsys.readouterr().out)
    assert pool["points"] == dask["points"] == dask["ran"] == 8
    a, b = pq.read_table(pool["table"]), pq.read_table(dask["table"])
    assert comparable(a).equals(comparable(b))
    assert set(a.column("status").to_pylist()) == {"completed"}


def test_sweep_cli_plots_and_refuses_a_bad_plot(tmp_path, capsys):
    p = tmp_path / "s.json"
    p.write_text(json.dumps(_spec(parameters={"walls.0.stiffness_n_per_m": [1e6, 1e7],
                                              "design": ["before", "after"]})))
    out = tmp_path / "o"
    assert main(["sweep", str(p), "--out", str(out), "--no-progress",
                 "--plot", "max_gamma_deg:walls.0.stiffness_n_per_m,design",
                 "--plot", "stuck_s:design"]) == 0
    assert (out / "plot-max_gamma_deg-vs-walls.0.stiffness_n_per_m-design.png").stat().st_size
    assert (out / "plot-stuck_s-vs-design.png").stat().st_size > 1000
    capsys.readouterr()
    assert main(["sweep", str(p), "--out", str(out), "--no-progress",
                 "--plot", "max_gamma_deg:nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--plot: no column 'nope'" in err


def test_a_small_first_batch_does_not_shrink_the_pool_for_later_ones():
    """The pool was sized by its first batch: a first generation of one task left every later
    one on a single worker. A task with no experiment fails at once (an error row)."""
    from brakebench.runtime.sweep import Executor

    def task(i):
        return {"point_id": f"p{i}", "index": i, "inputs": {}, "doc": {}}

    with Executor(workers=2) as ex:
        first = list(ex.rows([task(0)]))
        assert [r["status"] for r in first] == ["error"]
        assert ex._pool._max_workers == 2
        later = list(ex.rows([task(i) for i in range(1, 5)]))
        assert sorted(r["index"] for r in later) == [1, 2, 3, 4]


def test_a_batched_sweep_gives_the_unbatched_table():
    """Several points per pool task (run_batch): the same table as one point per task, its
    rows in point order; a task's points run in one worker, one after the other."""
    import tempfile

    spec = parse_sweep(_small(3))  # 6 points
    tables = {}
    for chunk in (1, 4):  # 4: a task of four points and one of two
        with tempfile.TemporaryDirectory() as out:
            r = run_sweep(spec, out, workers=2, chunk=chunk, progress=False)
            tables[chunk] = r.table
            assert r.ran == 6 and pq.read_table(Path(out) / TABLE).equals(r.table)
    a, b = tables[1], tables[4]
    assert b.column("index").to_pylist() == list(range(6))
    assert set(b.column("status").to_pylist()) == {"completed"}
    assert comparable(a).equals(comparable(b))
    pids = b.column("host_pid").to_pylist()
    assert len(set(pids[:4])) == 1 and len(set(pids[4:])) == 1


def test_points_of_milliseconds_go_several_to_a_task_and_long_ones_one():
    """The batch size follows the points' time: one until a point has finished and for
    points of TASK_TARGET_S or more; for short ones a task of about TASK_TARGET_S, at most
    MAX_CHUNK and a quarter of a worker's share of what is left."""
    from brakebench.runtime.sweep import MAX_CHUNK, TASK_TARGET_S, _Batches, chunk_size

    assert chunk_size(None, 1000, 2) == 1
    assert chunk_size(TASK_TARGET_S, 1000, 2) == 1 and chunk_size(1.6, 1000, 2) == 1
    assert chunk_size(0.005, 1000, 2) == MAX_CHUNK
    assert chunk_size(0.05, 1000, 2) == 5
    assert chunk_size(0.005, 100, 2) == 12 and chunk_size(0.001, 7, 2) == 1
    assert chunk_size(0.005, 0, 2) == 1 and chunk_size(0.005, 10, 0) == 1
    tasks = [{"index": i} for i in range(100)]
    b = _Batches(tasks, 2, None)
    first = list(b.take(4))
    assert [len(x) for x in first] == [1, 1, 1, 1]
    b.finished([{"host_wall_s": 0.002}, {"host_wall_s": None}])
    nxt = list(b.take(2))
    assert [len(x) for x in nxt] == [12, 10]  # 96 // 8, then 84 // 8
    rest = list(b.take(1000))
    handed = [t["index"] for x in first + nxt + rest for t in x]
    assert handed == list(range(100))  # every point once, in order
    assert len(rest[-1]) == 1  # the last tasks are small: the workers finish together
    long = _Batches(tasks, 2, None)
    list(long.take(4))
    long.finished([{"host_wall_s": 1.6}])
    assert {len(x) for x in long.take(1000)} == {1}
    assert [len(x) for x in _Batches(tasks[:7], 2, 3).take(9)] == [3, 3, 1]


def test_executor_batches_tasks_and_refuses_a_bad_chunk():
    from brakebench.runtime.sweep import Executor

    def task(i):  # no experiment: an error row at once
        return {"point_id": f"p{i}", "index": i, "inputs": {}, "doc": {}}

    with Executor(workers=2, chunk=3) as ex:
        rows = list(ex.rows([task(i) for i in range(7)]))
    assert sorted(r["index"] for r in rows) == list(range(7))
    by_task = [[r["index"] for r in rows if r["host_pid"] == pid]
               for pid in dict.fromkeys(r["host_pid"] for r in rows)]
    assert all(ix == sorted(ix) for ix in by_task)  # a task's rows in their order
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError, match="chunk: must be"):
            Executor(workers=2, chunk=bad)
