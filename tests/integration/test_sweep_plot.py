"""``sweep --plot``: a log axis for a logspace parameter, one line per combination of the other
parameters, each the mean over repeats (seeds) sorted by x. Checked on the matplotlib objects
of a real small sweep's figure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from brakebench.runtime.sweep import run_sweep
from brakebench.runtime.sweepspec import parse_sweep

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.1
    # the stiffness last (fastest) and descending: table order is not x order
    spec = parse_sweep({"experiment": doc, "parameters": {
        "design": ["before", "after"], "seed": [1, 2],
        "walls.0.stiffness_n_per_m": {"logspace": [7, 5, 3]}}})
    res = run_sweep(spec, tmp_path_factory.mktemp("s"), progress=False)
    assert set(res.table.column("status").to_pylist()) == {"completed"}
    return spec, res.table


def _log(spec) -> set[str]:
    return {p.path for p in spec.parameters if p.kind in ("logspace", "loguniform")}


def test_logspace_x_is_a_log_axis_one_mean_line_per_design_sorted_by_x(sweep):
    from brakebench.cli.plots import sweep_figure

    spec, table = sweep
    k = "walls.0.stiffness_n_per_m"
    fig = sweep_figure(table, "max_penetration_m", [k], parameters=spec.names, log=_log(spec))
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"
    lines = [ln for ln in ax.get_lines() if ln.get_label().startswith("design")]
    assert sorted(ln.get_label() for ln in lines) == ["design = after", "design = before"]
    rows = table.to_pylist()
    for ln in lines:
        design = ln.get_label().split(" = ")[1]
        xs, ys = ln.get_data()
        assert list(xs) == [1e5, 1e6, 1e7]  # sorted, one point per x: the seeds averaged
        for x, y in zip(xs, ys, strict=True):
            reps = [r["max_penetration_m"] for r in rows
                    if r["design"] == design and r[k] == pytest.approx(x)]
            assert len(reps) == 2 and y == pytest.approx(np.mean(reps))
    # the repeats' spread is drawn (error bars), one set per line
    assert len(ax.containers) == 2
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_second_input_colours_and_a_category_x_stays_linear(sweep):
    from brakebench.cli.plots import sweep_figure

    spec, table = sweep
    k = "walls.0.stiffness_n_per_m"
    fig = sweep_figure(table, "max_gamma_deg", ["design", k], parameters=spec.names,
                       log=_log(spec))
    ax = fig.axes[0]
    assert ax.get_xscale() == "linear"  # design names: categories
    assert [t.get_text() for t in ax.get_xticklabels()] == ["after", "before"]
    lines = [ln for ln in ax.get_lines() if ln.get_label().startswith(k)]
    assert len(lines) == 3 and len({ln.get_color() for ln in lines}) == 3
    for ln in lines:
        assert list(ln.get_data()[0]) == [0.0, 1.0]
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_cli_plot_writes_the_file(sweep, tmp_path, capsys):
    from brakebench.cli import main

    spec, _ = sweep
    p = tmp_path / "s.json"
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.1
    p.write_text(json.dumps({"experiment": doc, "parameters": {
        "walls.0.stiffness_n_per_m": {"logspace": [5, 6, 2]}}}))
    assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--no-progress", "--json",
                 "--plot", "max_penetration_m:walls.0.stiffness_n_per_m"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert Path(out["plots"][0]).stat().st_size > 1000
