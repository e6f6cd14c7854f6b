"""The docs' query examples, extracted from the markdown and run as pasted against real small
logs and a real small sweep: every ``brakebench logs query`` command of the README, cli.md
and sweeps.md, and the sweeps guide's pandas snippet. A figure that comes back NaN or NULL
(an aggregate over a column that is NaN where undefined) fails; so does a relative path in a
scripts document that does not resolve where the guide says."""

from __future__ import annotations

import json
import math
import re
import shlex
import shutil
from pathlib import Path

import pytest
from brakebench.runtime.inprocess import run_experiment

from brakebench.cli import main

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "wall_following.json"
DOCS = (ROOT / "README.md", ROOT / "docs" / "cli.md", ROOT / "docs" / "guide" / "sweeps.md")


def _blocks(path: Path, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", path.read_text(), re.M | re.S)


def _query_commands() -> list[tuple[str, list[str]]]:
    """(where, argv after ``brakebench``) of every ``brakebench logs query`` in a sh block."""
    out = []
    for doc in DOCS:
        for block in _blocks(doc, "sh"):
            tokens = shlex.split(block.replace("\\\n", " "), comments=True)
            cmds, cur = [], None
            for t in tokens:
                if t == "brakebench":
                    cur = []
                    cmds.append(cur)
                elif cur is not None:
                    cur.append(t)
            out += [(doc.name, c) for c in cmds if c[:2] == ["logs", "query"]]
    return out


COMMANDS = _query_commands()


def test_the_docs_have_query_examples():
    assert len(COMMANDS) >= 4, COMMANDS


@pytest.fixture(scope="module")
def cwd_with_data(tmp_path_factory):
    """A working directory whose ``data/`` holds two short §8 logs (the docs' default data
    directory) and whose ``examples/sweep_wall_following.sweep`` holds a small sweep."""
    from brakebench.runtime.sweep import run_sweep
    from brakebench.runtime.sweepspec import parse_sweep

    d = tmp_path_factory.mktemp("cwd")
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.1
    for design in ("before", "after"):
        run_experiment(doc, design=design, controller="approximation", data_dir=d / "data",
                       experiment_id=f"wf-{design}")
    spec = parse_sweep({"experiment": doc, "parameters": {
        "design": ["before", "after"], "controller": ["approximation", "coercive"]}})
    run_sweep(spec, d / "examples" / "sweep_wall_following.sweep", progress=False)
    return d


def _values(rows: list[dict]) -> list:
    return [v for r in rows for k, v in r.items() if k not in ("experiment_id", "status")]


@pytest.mark.parametrize("where, argv", COMMANDS, ids=[" ".join(c[2:3])[:60] for _, c in COMMANDS])
def test_a_doc_query_runs_as_pasted_and_gives_numbers(where, argv, cwd_with_data, monkeypatch,
                                                      capsys):
    monkeypatch.chdir(cwd_with_data)
    assert main(argv) == 0, (where, argv, capsys.readouterr().err)
    pasted = capsys.readouterr().out
    assert "nan" not in pasted.lower().replace("nanosec", ""), (where, pasted)
    as_json = [a for a in argv if a not in ("--csv", "--json")] + ["--json"]
    assert main(as_json) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows, (where, argv)
    for v in _values(rows):  # --json gives NaN as null: an undefined figure
        assert v is not None and not (isinstance(v, float) and math.isnan(v)), (where, rows)


def test_the_sweeps_guide_pandas_snippet_runs_on_a_sweep(cwd_with_data, monkeypatch):
    (block,) = [b for b in _blocks(ROOT / "docs" / "guide" / "sweeps.md", "python")
                if "sweep_wall_following.sweep/points.parquet" in b]
    *body, last = block.strip().splitlines()
    monkeypatch.chdir(cwd_with_data)
    ns: dict = {}
    exec("\n".join(body), ns)  # noqa: S102 - the doc's own code
    result = eval(last, ns)  # noqa: S307
    assert result.shape == (4, 2) and not result.isna().any().any()


def test_the_scripts_document_of_the_guide_reads_its_experiment_where_it_says(tmp_path):
    """design-analysis.md: the scripts document, saved as my_scripts.json in the repository's
    root (the command's working directory), finds its experiment; a relative path that does
    not resolve says what it was resolved against."""
    from brakebench.runtime.simdesign import ScriptsError, load_scripts

    text = (ROOT / "docs" / "guide" / "design-analysis.md").read_text()
    (block,) = [b for b in _blocks(ROOT / "docs" / "guide" / "design-analysis.md", "json")
                if '"scripts"' in b]
    assert "--scripts my_scripts.json" in text
    (tmp_path / "examples").mkdir()
    shutil.copy(EXAMPLE, tmp_path / "examples" / "wall_following.json")
    (tmp_path / "my_scripts.json").write_text(block)
    scripts = load_scripts(tmp_path / "my_scripts.json")
    assert len(scripts) == len(json.loads(block)["scripts"])
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "my_scripts.json").write_text(block)
    with pytest.raises(ScriptsError) as ei:
        load_scripts(tmp_path / "sub" / "my_scripts.json")
    msg = str(ei.value)
    assert msg.startswith("experiment: cannot read ") and "\n" not in msg
    assert str(tmp_path / "sub" / "examples" / "wall_following.json") in msg
    assert f"the directory of the scripts file {str(tmp_path / 'sub' / 'my_scripts.json')!r}" \
        in msg, msg
