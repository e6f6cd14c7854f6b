"""The log's column dictionary: names carry their units, the docs list every column and every
code, a log file carries the dictionary and the codes, and its CSV has no ``-0``."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pyarrow.parquet as pq
from brakebench.control.fme import LABELS
from brakebench.control.loopstate import (
    LOG_CODES,
    LOG_COLUMNS,
    LOG_DICTIONARY,
    MODE_CODES,
    STATE_CODES,
)
from brakebench.runtime.logwriter import INT_COLUMNS, LogWriter, write_csv

DOC = Path(__file__).resolve().parents[2] / "docs" / "guide" / "logs.md"
UNIT_SUFFIX = {"rad": "_rad", "rad/s": "_rad_per_s", "m": "_m", "m/s": "_m_per_s", "N": "_n",
               "N·m": "_nm", "A": "_a", "s": "_s", "µs": "_us"}


def test_every_column_with_a_unit_names_it():
    assert len(set(LOG_COLUMNS)) == len(LOG_COLUMNS) == 43
    for name, unit, meaning in LOG_DICTIONARY:
        assert meaning
        if unit in UNIT_SUFFIX:
            assert name.endswith(UNIT_SUFFIX[unit]), (name, unit)
        else:
            assert name in INT_COLUMNS, (name, unit)  # codes, bits, counters


def test_codes_are_the_loops():
    assert LOG_CODES["state"] == {str(i): s.value for s, i in STATE_CODES.items()}
    assert {int(k): v for k, v in LOG_CODES["mode"].items() if k != "-1"} == {
        i: m for m, i in MODE_CODES.items()}
    assert list(LOG_CODES["active"].values()) == list(LABELS)
    assert set(LOG_CODES) == INT_COLUMNS - {"cycle"}


def test_the_docs_list_every_column_and_code():
    text = DOC.read_text()
    table = text.split("## Columns", 1)[1].split("\n## ", 1)[0]
    listed = set(re.findall(r"^\| `([a-z0-9_]+)`", table, flags=re.M))
    assert listed == set(LOG_COLUMNS), sorted(set(LOG_COLUMNS) ^ listed)
    codes = text.split("## Codes", 1)[1].split("\n## ", 1)[0]
    for col, codes_of in LOG_CODES.items():
        assert f"`{col}`" in codes, col
        for k, v in codes_of.items():
            assert re.search(rf"\| {re.escape(k)} \| {re.escape(v)}", codes), (col, k, v)


def test_a_log_carries_its_dictionary_and_writes_no_negative_zero(tmp_path):
    w = LogWriter(tmp_path, flush_interval_s=0.02)
    d = w.begin("e1", {"columns": list(LOG_COLUMNS)})
    row = [-0.0] * len(LOG_COLUMNS)
    row[LOG_COLUMNS.index("cycle")] = 0
    w.row(tuple(row))
    w.row(tuple(-1.5 if c == "fdx_n" else 0.0 for c in LOG_COLUMNS))
    w.end({"status": "completed"})
    assert w.wait_idle(30)
    w.close()
    assert not (Path(d) / "telemetry.csv").exists()  # CSV on request only
    csv = write_csv(d).read_text()
    assert not re.search(r"(^|,)-0(,|$)", csv, flags=re.M), csv.splitlines()[1]
    assert "-1.5" in csv
    table = pq.read_table(Path(d) / "telemetry.parquet")
    import math
    assert math.copysign(1.0, table.column("fdx_n")[0].as_py()) == -1.0  # Parquet keeps the bits
    md = json.loads(table.schema.metadata[b"brakebench"])
    assert md["codes"] == LOG_CODES
    assert md["columns"]["omega_b1_rad_per_s"]["unit"] == "rad/s"
    assert list(md["columns"]) == list(LOG_COLUMNS)
