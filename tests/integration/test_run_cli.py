"""``brakebench run`` and ``brakebench timing`` through the real bench and emulator processes."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _short(tmp_path, **over) -> Path:
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.4  # a short follow keeps the test fast
    doc.update(over)
    p = tmp_path / "exp.json"
    p.write_text(json.dumps(doc))
    return p


def test_run_summary_json_and_log(tmp_path, capsys):
    exp = _short(tmp_path)
    rc = main(["run", str(exp), "--design", "before", "--controller", "approximation",
               "--data-dir", str(tmp_path / "data"), "--summary-json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out)
    for k in ("status", "duration_s", "max_gamma_deg", "stuck_s", "max_penetration_m",
              "distance_along_wall_m", "achieved_rate_hz", "overruns", "log_path"):
        assert k in s
    assert s["status"] == "completed" and s["controller"] == "approximation"
    assert s["max_penetration_m"] > 0
    table = pq.read_table(Path(s["log_path"]) / "telemetry.parquet")
    assert table.num_rows >= s["cycles"]
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    assert meta["experiment"]["design"] == "before"
    # the log is written once: its Parquet; no segments left, no CSV unless asked for
    assert sorted(p.name for p in Path(s["log_path"]).iterdir()) == [
        "meta.json", "summary.json", "telemetry.parquet"]


def test_run_csv_writes_telemetry_csv_beside_the_parquet(tmp_path, capsys):
    import io

    import pyarrow.csv as pacsv
    from brakebench.runtime.logwriter import read_log, without_negative_zero

    exp = _short(tmp_path)
    assert main(["run", str(exp), "--transport", "inprocess", "--csv", "--data-dir",
                 str(tmp_path / "data"), "--summary-json"]) == 0
    log = Path(json.loads(capsys.readouterr().out)["log_path"])
    ref = io.BytesIO()
    pacsv.write_csv(without_negative_zero(read_log(log)), ref)
    assert (log / "telemetry.csv").read_bytes() == ref.getvalue()
    assert not list(log.glob("telemetry-*.arrows")) and not list(log.glob("*.tmp"))


@pytest.mark.parametrize("argv,field", [
    (["--controller", "magic"], "controller"),
])
def test_run_rejects_bad_arguments(tmp_path, argv, field, capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", str(_short(tmp_path)), *argv])
    assert e.value.code == 2
    assert field in capsys.readouterr().err


def test_run_bad_documents_one_line_exit_2(tmp_path, capsys):
    bad = _short(tmp_path, walls=[{"point_m": [0.3, 0], "normal": [-1, 0],
                                   "stiffness_n_per_m": -5}])
    assert main(["run", str(bad), "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "walls[0].stiffness_n_per_m" in err[0]
    broken = tmp_path / "broken.json"
    broken.write_text("{nope")
    assert main(["run", str(broken)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.json")]) == 2
    assert main(["run", str(_short(tmp_path)), "--rig", "modbus://nohost"]) == 2
    assert "rig" in capsys.readouterr().err


def test_timing_json_reports_the_contract(capsys):
    # the stand-in rig keeps this a test of the command, not of the machine (see bench_loop)
    rc = main(["timing", "--seconds", "1", "--json", "--no-rt", "--rig", "fake"])
    r = json.loads(capsys.readouterr().out)
    # exit 1 exactly when a target was missed (a shared machine may miss them)
    assert rc == (1 if r["targets"]["missed"] else 0), r["targets"]
    assert r["state"] == "armed"  # timing measures an armed loop, at the full rate
    for k in ("achieved_hz", "lateness_us", "overruns", "roundtrip_us", "compute_us", "realtime",
              "faults", "cost", "beside"):
        assert k in r
    assert set(r["lateness_us"]) >= {"p50", "p99", "p999"}
    assert r["cycles"] > 0
    assert main(["timing", "--rate", "1"]) == 2


def test_timing_verdict_fails_a_faulted_or_slow_run():
    from brakebench.cli.cmd_timing import timing_verdict

    good = {"rate_hz": 1000.0, "achieved_hz": 999.9, "overrun_pct": 0.1, "faults": 0,
            "state": "idle", "fault": None}
    assert timing_verdict(good)["missed"] == []
    faulted = {**good, "faults": 1, "state": "faulted", "fault": "amplifier fault bits 0x1"}
    assert any("fault" in m for m in timing_verdict(faulted)["missed"])
    slow = {**good, "achieved_hz": 738.0, "overrun_pct": 28.0}
    missed = timing_verdict(slow)["missed"]
    assert any("738.0 Hz" in m for m in missed) and any("overruns" in m for m in missed)


def test_serve_help_names_the_emulator_modes(capsys):
    """The way to run without real-time demands (lockstep) is in --help, with what each is for."""
    with pytest.raises(SystemExit) as e:
        main(["serve", "--help"])
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "--emulator-mode {realtime,lockstep}" in out
    assert "lockstep" in out.split("--emulator-mode {realtime,lockstep}", 1)[1]
    assert "shared or loaded computer" in out


def test_run_circle_guide_example_in_lockstep(tmp_path, capsys):
    """The shapes example runs at 1 kHz in the lockstep emulator; shapes are logged."""
    doc = json.loads((EXAMPLE.parent / "circle_guide.json").read_text())
    doc["hand"]["segments"] = doc["hand"]["segments"][:2]  # the guide, once round
    p = tmp_path / "cg.json"
    p.write_text(json.dumps(doc))
    rc = main(["run", str(p), "--data-dir", str(tmp_path / "data"), "--summary-json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out)
    assert s["status"] == "completed" and s["mode"] == "lockstep"
    table = pq.read_table(Path(s["log_path"]) / "telemetry.parquet").to_pandas()
    assert len(table) >= s["cycles"] > 3000
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    assert [sh["kind"] for sh in meta["experiment"]["shapes"]] == ["circle", "guide"]
    assert meta["experiment"]["hand"]["segments"][1]["path"]["kind"] == "arc"
    # the hand presses toward the obstacle: the handle reaches it, and F_d pushes it out
    import numpy as np

    r = np.hypot(table["x_m"] - 0.32, table["y_m"] - 0.05)
    fd_out = (table["fdx_n"] * (table["x_m"] - 0.32) + table["fdy_n"] * (table["y_m"] - 0.05))
    touching = r < 0.02
    assert touching.any() and (fd_out[touching] > 0).all()
    assert r.min() > 0.02 - 0.005  # held out of the obstacle within 5 mm
