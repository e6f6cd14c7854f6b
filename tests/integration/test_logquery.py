"""``brakebench logs query``: SQL over two real logs (in-process lockstep runs)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from brakebench.runtime.inprocess import run_experiment

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.1
    out = {}
    for design in ("before", "after"):
        r = run_experiment(doc, design=design, data_dir=d, experiment_id=f"wf-{design}")
        out[design] = r.summary
    return d, out


def test_cycles_and_experiments_across_two_logs(data_dir, capsys):
    d, summaries = data_dir
    assert main(["logs", "query", "SELECT experiment_id, count(*) AS n, max(penetration_m) AS p "
                 "FROM cycles GROUP BY 1 ORDER BY 1", "--data-dir", str(d), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["experiment_id"] for r in rows] == ["wf-after", "wf-before"]
    for r in rows:
        s = summaries[r["experiment_id"].split("-")[1]]
        assert r["n"] >= s["cycles"] and r["p"] == pytest.approx(s["max_penetration_m"])
    assert main(["logs", "query", "SELECT e.design, e.max_gamma_deg, e.transport, count(*) AS n "
                 "FROM experiments e JOIN cycles c USING (experiment_id) "
                 "WHERE c.state = 2 GROUP BY ALL ORDER BY 1", "--data-dir", str(d),
                 "--csv"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "design,max_gamma_deg,transport,n"
    assert [ln.split(",")[0] for ln in lines[1:]] == ["after", "before"]
    before = lines[2].split(",")
    assert float(before[1]) == pytest.approx(summaries["before"]["max_gamma_deg"])
    assert before[2] == "inprocess"
    assert int(before[3]) == summaries["before"]["cycles"] - 1  # the last one logs "stopping"


def test_table_output_and_one_line_errors(data_dir, capsys):
    d, _ = data_dir
    assert main(["logs", "query", "SELECT experiment_id, status FROM experiments ORDER BY 1",
                 "--data-dir", str(d)]) == 0
    out = capsys.readouterr().out
    assert "wf-after" in out and "completed" in out and "(2 rows)" in out
    for sql in ("SELEC 1", "SELECT nope FROM cycles", "SELECT * FROM missing_table", " "):
        assert main(["logs", "query", sql, "--data-dir", str(d)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("brakebench: error: query: ") and err.count("\n") == 1, err


def test_an_empty_data_directory_has_empty_views(tmp_path, capsys):
    assert main(["logs", "query", "SELECT count(*) AS n FROM cycles", "--data-dir",
                 str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"n": 0}]
    assert main(["logs", "query", "SELECT count(*) AS n FROM experiments", "--data-dir",
                 str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"n": 0}]
