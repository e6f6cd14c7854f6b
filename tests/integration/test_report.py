"""Reports of a real short lockstep run: the figures' contents (matplotlib objects), the PNG
files, the cache beside the log, side by side, and the CLI's one-line errors."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from support.report import run_doc, short_doc

from brakebench.cli import main
from brakebench.report.cache import ensure_report, report_dir
from brakebench.report.figures import FIGURES, report_figures, stuck_mask
from brakebench.report.source import load_run


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two real runs of §8 (shortened): ``after`` and ``before``, coercive."""
    tmp = tmp_path_factory.mktemp("report")
    return {design: Path(run_doc(short_doc(), tmp / "data", "--design", design)["log_path"])
            for design in ("after", "before")}


def _lines(ax) -> dict[str, object]:
    return {ln.get_label(): ln for ln in ax.get_lines()}


def test_figures_of_a_real_run(runs):
    log = runs["after"]
    run = load_run(log)
    table = pq.read_table(log / "telemetry.parquet")
    figs = report_figures([run])
    assert list(figs) == list(FIGURES)

    (ax,) = figs["path"].axes
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [m]", "y [m]")
    lines = _lines(ax)
    path = lines["handle path"]
    np.testing.assert_array_equal(path.get_xdata(), table["x_m"].to_numpy())
    np.testing.assert_array_equal(path.get_ydata(), table["y_m"].to_numpy())
    wall = lines["wall surface"]  # the §8 wall: x = 0.3 m
    np.testing.assert_allclose(wall.get_xdata(), [0.3, 0.3])
    assert ax.get_legend() is not None and ax.xaxis._major_tick_kw.get("gridOn", True)
    x0, x1 = ax.get_xlim()
    assert x0 < 0.3 < x1  # the wall is in view

    f = figs["forces"].axes
    assert [a.get_ylabel() for a in f] == ["F_h [N]", "F_d [N]", "F_disp [N]"]
    assert f[-1].get_xlabel() == "t [s]"
    fh = _lines(f[0])
    np.testing.assert_array_equal(fh["F_h,x"].get_ydata(), table["fhx_n"].to_numpy())
    np.testing.assert_array_equal(_lines(f[2])["F_disp,y"].get_ydata(),
                                  table["fdispy_n"].to_numpy())
    assert all(a.get_legend() is not None for a in f)

    (g,) = figs["gamma"].axes
    assert g.get_ylabel() == "γ [°]"
    np.testing.assert_array_equal(_lines(g)["γ"].get_ydata(),
                                  np.degrees(table["gamma_rad"].to_numpy()))
    mx = [k for k in _lines(g) if k.startswith("max γ")]
    assert len(mx) == 1 and float(mx[0].split()[2].rstrip("°")) == pytest.approx(
        np.degrees(np.nanmax(table["gamma_rad"].to_numpy())), abs=0.05)

    (r,) = figs["reference"].axes
    assert [t.get_text() for t in r.get_yticklabels()] == [
        "R1+", "R1-", "R2+", "R2-", "R3+", "R3-", "R4+", "R4-"]
    active = table["active"].to_numpy()
    drawn = [i for i, c in enumerate(r.collections) if len(c.get_paths())]
    assert len(drawn) == sum(1 for j in range(8) if ((active >> j) & 1).any())

    top, speed = figs["intervals"].axes
    assert [t.get_text() for t in top.get_yticklabels()] == ["F_h in PFC", "stuck"]
    dt = np.median(np.diff(run.t_s))
    stuck_s = stuck_mask(run).sum() * dt
    pfc_s = (table["pfc"].to_numpy() != 0).sum() * dt
    assert [t.get_text() for t in top.texts] == [f"in PFC {pfc_s:.2f} s, stuck {stuck_s:.2f} s"]
    assert speed.get_ylabel() == "speed [mm/s]"


def test_stuck_time_is_the_loops(runs):
    """The report's stuck intervals are the loop's stuck_s (same rule, same samples)."""
    import json

    s = json.loads((runs["after"] / "summary.json").read_text())
    run = load_run(runs["after"])
    assert stuck_mask(run).sum() * 1e-3 == pytest.approx(s["stuck_s"], abs=2.5e-3)


def test_cache_hit_and_invalidation(runs, tmp_path):
    import shutil

    log = tmp_path / "log"
    shutil.copytree(runs["after"], log)
    idx, cached = ensure_report(log)
    assert not cached
    d = report_dir(log)
    pngs = [d / f["file"] for f in idx["figures"]]
    assert [p.name for p in pngs] == [f"{n}.png" for n in FIGURES]
    for p in pngs:
        assert p.stat().st_size > 5000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stamps = [p.stat().st_mtime_ns for p in pngs]
    idx2, cached = ensure_report(log)
    assert cached and idx2 == idx and [p.stat().st_mtime_ns for p in pngs] == stamps
    # the log changes (a rewrite: other bytes, other time stamp): drawn again
    t = pq.read_table(log / "telemetry.parquet")
    pq.write_table(t.slice(0, t.num_rows // 2), log / "telemetry.parquet")
    _, cached = ensure_report(log)
    assert not cached
    _, cached = ensure_report(log)
    assert cached
    # a deleted figure is drawn again too
    (d / "gamma.png").unlink()
    _, cached = ensure_report(log)
    assert not cached and (d / "gamma.png").is_file()


def test_single_file_report_cached_beside_it(runs, tmp_path):
    import shutil

    f = tmp_path / "x.parquet"
    shutil.copyfile(runs["after"] / "telemetry.parquet", f)
    idx, cached = ensure_report(f)
    assert not cached and (tmp_path / "x.parquet.report" / "index.json").is_file()
    assert idx["label"] == tmp_path.name  # a bare file: no document, labelled by its folder
    figs = report_figures([load_run(f)])
    assert "wall surface" not in _lines(figs["path"].axes[0])


def test_side_by_side_shares_axes(runs):
    a, b = load_run(runs["after"]), load_run(runs["before"])
    figs = report_figures([a, b])
    pa_, pb = figs["path"].axes
    assert pa_.get_xlim() == pb.get_xlim() and pa_.get_ylim() == pb.get_ylim()
    fa = figs["forces"].axes  # 3 rows x 2 columns, row-major
    assert len(fa) == 6
    for row in range(3):
        assert fa[2 * row].get_ylim() == fa[2 * row + 1].get_ylim()
    ga, gb = figs["gamma"].axes
    assert ga.get_ylim() == gb.get_ylim() and ga.get_xlim() == gb.get_xlim()
    assert "before" in gb.get_title() and "after" in ga.get_title()
    ia, ib = figs["intervals"].axes[:2]  # first row: each run's own totals
    for ax, run in ((ia, a), (ib, b)):
        dt = np.median(np.diff(run.t_s))  # each sample stands for one period
        assert ax.texts[0].get_text().endswith(f"stuck {stuck_mask(run).sum() * dt:.2f} s")
    with pytest.raises(ValueError, match="1 to 4"):
        report_figures([a] * 5)


def test_cli_report_one_and_side_by_side(runs, tmp_path, capsys):
    assert main(["report", str(runs["after"]), "--out", str(tmp_path / "one")]) == 0
    out = capsys.readouterr().out.split()
    assert [Path(p).name for p in out] == [f"{n}.png" for n in FIGURES]
    assert all(os.path.getsize(p) > 0 for p in out)
    assert main(["report", str(runs["after"]), str(runs["before"]),
                 "--out", str(tmp_path / "two")]) == 0
    out = capsys.readouterr().out.split()
    assert [Path(p).name for p in out] == [f"compare-{n}.png" for n in FIGURES]


def test_cli_report_by_id_from_the_data_dir(runs, tmp_path, capsys):
    data = runs["after"].parent.parent  # <data>/logs/<id>
    assert main(["report", runs["after"].name, "--data-dir", str(data),
                 "--out", str(tmp_path)]) == 0
    assert len(capsys.readouterr().out.split()) == len(FIGURES)


@pytest.mark.parametrize("argv,words", [
    (["/nonexistent/log.parquet"], "no such log"),
    (["no-such-experiment-id"], "no such log file, directory or experiment id"),
    (["a", "b", "c", "d", "e"], "1 to 4"),
])
def test_cli_report_errors_one_line(tmp_path, argv, words, capsys):
    rc = main(["report", *argv, "--data-dir", str(tmp_path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0], err


def test_cli_report_refuses_a_file_that_is_no_log(tmp_path, capsys):
    p = tmp_path / "notes.txt"
    p.write_text("hello")
    assert main(["report", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "not a log" in capsys.readouterr().err
