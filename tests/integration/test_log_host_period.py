"""The full-rate log says what ``t_s`` is (the rig's clock, not the host's) and carries the
host's measured period of every cycle (``period_us``), in realtime and in lockstep; the host
column stays out of every bit-identical comparison of lockstep logs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pyarrow.parquet as pq
from brakebench.control.loopstate import LOG_DICTIONARY
from brakebench.runtime.inprocess import TIMING_COLUMNS, log_bits

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _short(tmp_path: Path) -> Path:
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.2
    p = tmp_path / "exp.json"
    p.write_text(json.dumps(doc))
    return p


def _run(tmp_path: Path, capsys, *argv) -> tuple[dict, dict, object]:
    main(["run", str(_short(tmp_path)), "--data-dir", str(tmp_path / "data"), "--summary-json",
          *argv])
    s = json.loads(capsys.readouterr().out)
    log = Path(s["log_path"])
    return s, json.loads((log / "meta.json").read_text()), pq.read_table(log / "telemetry.parquet")


def test_the_dictionary_says_t_s_is_the_rigs_clock_and_period_us_the_hosts():
    d = {name: (unit, meaning) for name, unit, meaning in LOG_DICTIONARY}
    assert d["period_us"][0] == "µs" and "host" in d["period_us"][1]
    assert "realtime" in d["t_s"][1] and "not the host clock" in d["t_s"][1]
    assert "period_us" in TIMING_COLUMNS


def test_a_realtime_log_carries_the_host_period_of_every_cycle(tmp_path, capsys):
    # a realtime run on a loaded test host may fault on timing; its log still has its rows
    s, meta, t = _run(tmp_path, capsys, "--realtime")
    assert t.num_rows > 0, s
    per = t.column("period_us").to_pylist()
    assert all(math.isfinite(v) and v > 0 for v in per)
    assert "answered" in meta["clock"]["t_s"] and "host" in meta["clock"]["period_us"]
    # the dictionary travels in the Parquet file's metadata
    cols = json.loads(t.schema.metadata[b"brakebench"])["columns"]
    assert cols["period_us"]["unit"] == "µs" and "host" in cols["period_us"]["meaning"]
    assert "not the host clock" in cols["t_s"]["meaning"]


def test_a_lockstep_log_has_it_too_and_the_bits_leave_it_out(tmp_path, capsys):
    s, meta, t = _run(tmp_path, capsys)
    assert s["status"] == "completed"
    assert "one control period per row" in meta["clock"]["t_s"]
    assert all(v > 0 for v in t.column("period_us").to_pylist())
    assert "period_us" not in log_bits(t)
    assert [c for c in t.column_names if c not in log_bits(t)] == list(TIMING_COLUMNS)
