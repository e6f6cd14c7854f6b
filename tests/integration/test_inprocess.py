"""The in-process coupling gives the Modbus path's log, bit for bit.

The Modbus side is the real one: the bench process with its emulator process (what
``brakebench run`` spawns), and, for the fault case, the loop on ``ModbusDevice`` against the
emulator's TCP server on loopback. Only the three columns that time the host differ.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from brakebench.device.modbus import ModbusDevice
from brakebench.emulator.server import EmulatorHandle
from brakebench.runtime.client import BenchClient
from brakebench.runtime.inprocess import (
    TIMING_COLUMNS,
    InProcessDevice,
    build_point,
    log_bits,
    run_experiment,
    run_point,
    summary_figures,
)
from brakebench.runtime.logwriter import read_log

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _doc(follow_s: float | None = None) -> dict:
    doc = json.loads(EXAMPLE.read_text())
    if follow_s is not None:
        doc["hand"]["segments"][2]["duration_s"] = follow_s
    return doc


def _modbus_run(doc: dict, data_dir: Path, exp_id: str,
                emulator_options: dict | None = None) -> dict:
    """The experiment through the bench process and its lockstep emulator process."""
    client = BenchClient.spawn(rig="emulator", design=doc["design"], emulator_mode="lockstep",
                               data_dir=data_dir, rate_hz=doc["control_rate_hz"],
                               controller=doc["controller"], realtime=False, scene=doc,
                               emulator_options=emulator_options)
    try:
        client.start_experiment(exp_id, doc)
        summary = client.wait_experiment(timeout_s=300.0)
    finally:
        client.close()
    assert summary is not None
    return summary


@pytest.mark.parametrize("design,controller", [("before", "coercive"), ("after", "coercive"),
                                               ("before", "approximation"),
                                               ("after", "approximation")])
def test_wall_following_inprocess_equals_modbus_bit_for_bit(tmp_path, design, controller):
    doc = {**_doc(), "design": design, "controller": controller}  # the whole §8 run
    s_tcp = _modbus_run(doc, tmp_path / "tcp", "wf")
    r = run_experiment(doc, data_dir=tmp_path / "mem", experiment_id="wf", rows=True)
    tcp = pq.read_table(tmp_path / "tcp" / "logs" / "wf" / "telemetry.parquet")
    mem = pq.read_table(tmp_path / "mem" / "logs" / "wf" / "telemetry.parquet")
    assert s_tcp["status"] == r.summary["status"] == "completed"
    assert tcp.num_rows == mem.num_rows == r.table.num_rows > 4000
    assert log_bits(tcp) == log_bits(mem) == log_bits(r.table)
    assert summary_figures(s_tcp) == summary_figures(r.summary)
    assert s_tcp["numerics"] == {**r.summary["numerics"], "transport": "modbus"}
    assert r.summary["numerics"]["transport"] == "inprocess"
    # the timing columns are measurements of this host, not of the plant: they are the only
    # ones left out, and they do differ between the two runs
    assert set(tcp.column_names) - set(log_bits(tcp)) == set(TIMING_COLUMNS)
    assert tcp.column("io_us").to_pylist() != mem.column("io_us").to_pylist()


def test_compiled_plant_inprocess_equals_modbus_compiled_bit_for_bit(tmp_path):
    """``--plant-engine compiled``: the numba step in the emulator process and in this one give
    the same log; against the Python step it agrees to rounding and says which engine ran."""
    doc = {**_doc(1.0), "design": "before", "controller": "coercive"}
    engine = {"plant_engine": "compiled"}
    s_tcp = _modbus_run(doc, tmp_path / "tcp", "wf", emulator_options=engine)
    r = run_experiment(doc, data_dir=tmp_path / "mem", experiment_id="wf", rows=True,
                       emulator_options=engine)
    tcp = pq.read_table(tmp_path / "tcp" / "logs" / "wf" / "telemetry.parquet")
    assert s_tcp["status"] == r.summary["status"] == "completed"
    assert tcp.num_rows == r.table.num_rows > 1500
    assert log_bits(tcp) == log_bits(r.table)
    assert summary_figures(s_tcp) == summary_figures(r.summary)
    assert s_tcp["numerics"]["plant_engine"] == r.summary["numerics"]["plant_engine"] \
        == "compiled"
    py = run_experiment(doc, rows=True)
    assert py.summary["numerics"]["plant_engine"] == "python"
    assert py.table.num_rows == r.table.num_rows
    a, b = (t.column("x_m").to_numpy() for t in (py.table, r.table))
    # the same formulas: the handle paths agree to far below a micrometre (not promised to
    # the bit: math.hypot may round differently in numba)
    assert abs(a - b).max() < 1e-7


def test_value_exchange_equals_the_fc23_frames_bit_for_bit():
    """The default cycle exchanges values with the rig (no words); ``frames=True`` packs and
    checks every FC23 as over TCP. The same log, and the value path is the one taken."""
    doc = _doc(0.5)
    runs = {}
    for frames in (False, True):
        point = build_point(doc)
        dev = InProcessDevice(point.rig, point.profile, frames=frames)
        runs[frames] = (run_point(point, dev, rows=True), dev.value_cycles)
    (fast, n_fast), (framed, n_framed) = runs[False], runs[True]
    assert fast.summary["status"] == framed.summary["status"] == "completed"
    assert n_framed == 0 and n_fast >= fast.summary["cycles"]
    assert log_bits(fast.table) == log_bits(framed.table)


def test_a_plugged_in_compute_runs_every_cycle_and_drives_the_brakes():
    from brakebench.control.cycle import compute_cycle

    calls = []

    def same(*args):
        calls.append(args[6])  # the sample's plant time
        return compute_cycle(*args)

    def release(*args):
        return compute_cycle(*args)._replace(current_a=(0.0, 0.0, 0.0, 0.0))

    doc = _doc(0.3)
    base = run_experiment(doc, rows=True)
    a = run_experiment(doc, rows=True, compute=same)
    b = run_experiment(doc, rows=True, compute=release)
    assert log_bits(a.table) == log_bits(base.table)
    assert len(calls) >= a.summary["cycles"] and calls == sorted(calls)
    cur = [f"i{k}_a" for k in (1, 2, 3, 4)]
    assert sum(float(base.table.column(c).to_numpy().sum()) for c in cur) > 0
    assert all(not b.table.column(c).to_numpy().any() for c in cur)
    assert b.summary["max_penetration_m"] > base.summary["max_penetration_m"]


def test_log_bits_sees_a_one_ulp_change(tmp_path):
    import numpy as np
    import pyarrow as pa

    r = run_experiment(_doc(0.2), rows=True)
    t = r.table
    x = t.column("x_m").to_numpy().copy()
    x[100] = np.nextafter(x[100], np.inf)
    changed = t.set_column(t.column_names.index("x_m"), "x_m", pa.array(x))
    assert log_bits(changed) != log_bits(t)
    assert log_bits(t) == log_bits(pa.Table.from_batches(t.to_batches()))


def _inject_at_step(rig, step: int, **fault) -> None:
    """Inject ``fault`` right after the rig's ``step``-th lockstep period (plant time, so the
    same instant on either transport)."""
    orig = rig.step_period

    def stepped() -> None:
        orig()
        if rig.sample_counter == step:
            rig.inject(**fault)

    rig.step_period = stepped


@pytest.mark.parametrize("fault", [{"amplifier_fault": True}, {"estop": True},
                                   {"freeze_sample": True}])
def test_a_fault_mid_run_gives_the_same_log_on_both_transports(tmp_path, fault):
    doc = _doc(0.5)
    tcp_point = build_point(doc)
    _inject_at_step(tcp_point.rig, 600, **fault)
    with EmulatorHandle(tcp_point.rig, "127.0.0.1", 0) as emu:
        dev = ModbusDevice("127.0.0.1", emu.port, tcp_point.profile, timeout_s=2.0)
        a = run_point(tcp_point, dev, data_dir=tmp_path / "tcp", experiment_id="f",
                      transport="modbus")
    mem_point = build_point(doc)
    _inject_at_step(mem_point.rig, 600, **fault)
    b = run_point(mem_point, InProcessDevice(mem_point.rig, mem_point.profile),
                  data_dir=tmp_path / "mem", experiment_id="f")
    assert a.summary["status"] == b.summary["status"] == "faulted"
    assert a.summary["reason"] == b.summary["reason"]
    assert a.loop["faults"] == b.loop["faults"] == 1
    ta, tb = read_log(tmp_path / "tcp" / "logs" / "f"), read_log(tmp_path / "mem" / "logs" / "f")
    assert 500 < ta.num_rows == tb.num_rows
    assert log_bits(ta) == log_bits(tb)
    assert summary_figures(a.summary) == summary_figures(b.summary)


def test_run_transport_inprocess_from_the_command_line(tmp_path, capsys):
    p = tmp_path / "exp.json"
    p.write_text(json.dumps(_doc(0.3)))
    rc = main(["run", str(p), "--transport", "inprocess", "--design", "before",
               "--data-dir", str(tmp_path / "data"), "--summary-json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out)
    assert s["status"] == "completed" and s["numerics"]["transport"] == "inprocess"
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    assert meta["experiment"]["design"] == "before"
    assert (Path(s["log_path"]) / "telemetry.parquet").exists()
    assert s["numerics"]["plant_engine"] == meta["numerics"]["plant_engine"] == "python"
    # the one-source kernels' numerics, recorded in the summary and the log's metadata
    assert s["numerics"]["numerics_version"] == meta["numerics"]["numerics_version"] == 2
    rc = main(["run", str(p), "--transport", "inprocess", "--design", "before",
               "--plant-engine", "compiled", "--data-dir", str(tmp_path / "data"),
               "--summary-json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    c = json.loads(out)
    assert c["status"] == "completed" and c["numerics"]["plant_engine"] == "compiled"
    assert c["cycles"] == s["cycles"]
    assert c["max_penetration_m"] == pytest.approx(s["max_penetration_m"], abs=1e-9)


def test_run_transport_inprocess_refuses_realtime_and_real_rigs(tmp_path, capsys):
    p = tmp_path / "exp.json"
    p.write_text(json.dumps(_doc(0.3)))
    for extra in (["--realtime"], ["--rig", "modbus://127.0.0.1:1502"]):
        rc = main(["run", str(p), "--transport", "inprocess", *extra,
                   "--data-dir", str(tmp_path / "data")])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "--transport" in err
