"""``brakebench fme | analyze | table1 | optimize``: JSON contracts and one-line errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from brakebench.cli import main

LABELS = ["R1+", "R1-", "R2+", "R2-", "R3+", "R3-", "R4+", "R4-"]


def run_json(capsys, *argv):
    assert main([*argv, "--json"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)


@pytest.fixture
def coarse(tmp_path):
    f = tmp_path / "coarse.json"
    f.write_text(
        json.dumps(
            {"kind": "polar", "r_m": [0.35, 0.5], "n_r": 6, "angle_deg": [-61, 61], "n_angle": 3}
        )
    )
    return str(f)


def test_fme_json_contract(capsys):
    doc = run_json(capsys, "fme", "--design", "before", "--at", "0.4", "0")
    for key in ("valid", "theta_rad", "labels", "reference_forces", "beta_deg", "P_a", "P_f"):
        assert key in doc
    assert doc["valid"] is True and doc["labels"] == LABELS
    assert len(doc["theta_rad"]) == 4 and len(doc["reference_forces"]) == 8
    assert all(math.isclose(math.hypot(*f), 1.0) for f in doc["reference_forces"])
    assert math.isclose(sum(doc["beta_deg"]), 360.0)
    starts = [r["start_deg"] for r in doc["regions"]]
    assert starts == sorted(starts)
    assert math.isclose(doc["P_f"], math.radians(max(doc["beta_deg"])))
    assert math.isclose(doc["P_a"], sum(math.radians(b) ** 2 for b in doc["beta_deg"]))


def test_fme_unreachable_is_reported_not_an_error(capsys):
    doc = run_json(capsys, "fme", "--design", "after", "--at", "0.9", "0")
    assert doc["valid"] is False and "unreachable_chain1" in doc["status"]
    assert doc["reference_forces"] is None and doc["P_a"] is None


def test_fme_text_output(capsys):
    assert main(["fme", "--design", "after", "--at", "0.42", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "R4-" in out and "P_a" in out and "β" in out


def test_analyze_json_contract_and_plots(capsys, tmp_path, coarse):
    doc = run_json(
        capsys,
        "analyze",
        "--design",
        "after",
        "--workspace",
        coarse,
        "--plots",
        str(tmp_path / "figs"),
    )
    for key in (
        "m",
        "invalid",
        "GP_a",
        "GP_f",
        "beta_min_deg",
        "beta_max_deg",
        "max_beta_histogram",
    ):
        assert key in doc
    assert doc["m"] == 18 and doc["invalid"] == 0
    assert sum(doc["max_beta_histogram"]["counts"]) == 18
    assert len(doc["max_beta_histogram"]["bin_edges_deg"]) == 19
    assert len(doc["plots"]) == 2
    for f in doc["plots"]:
        with open(f, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_table1_json(capsys):
    doc = run_json(capsys, "table1")
    rows = {r["design"]: r for r in doc["rows"]}
    assert set(rows) == {"before", "after"}
    b = rows["before"]
    assert b["m"] == 3813 and b["paper"]["GP_a"] == 7.509
    assert round(b["beta_min_deg"], 1) == 4.0 and round(b["beta_max_deg"], 1) == 112.9
    assert math.isclose(b["rel_diff"]["GP_a"], (b["GP_a"] - 7.509) / 7.509)


def test_optimize_writes_a_loadable_design(capsys, tmp_path, coarse):
    out = tmp_path / "opt.json"
    doc = run_json(
        capsys, "optimize", "--workspace", coarse, "--maxiter", "60", "--out", str(out), "--quiet"
    )
    from brakebench.control.design import load_design

    d = load_design(out)
    assert list(d.l_m) == doc["l_m"] and d.l_m[4] == 0.3
    assert doc["GP_a"] < doc["start_GP_a"]
    assert doc["x_labels"] == ["l1/l5", "l2/l5", "l3/l5", "l4/l5", "k3", "k4"]


def test_optimize_progress_goes_to_stderr(capsys, tmp_path, coarse):
    assert (
        main(
            [
                "optimize",
                "--workspace",
                coarse,
                "--maxiter",
                "20",
                "--progress-every",
                "5",
                "--out",
                str(tmp_path / "o.json"),
            ]
        )
        == 0
    )
    cap = capsys.readouterr()
    assert "[stage 1/3 it    5" in cap.err and "wrote" in cap.out


def _bad_files(tmp_path):
    neg = tmp_path / "neg.json"
    neg.write_text(json.dumps({"l_m": [0.3, 0.3, -0.3, 0.3, 0.3]}))
    nan = tmp_path / "nan.json"
    nan.write_text('{"l_m": [0.3, NaN, 0.3, 0.3, 0.3]}')
    vol = tmp_path / "vol.json"
    vol.write_text('{"kind": "polar", "r_m": [0.35]}')
    junk = tmp_path / "junk.json"
    junk.write_text("{{{")
    nanvol = tmp_path / "nanvol.txt"
    nanvol.write_text("0.4 nan\n")
    return neg, nan, vol, junk, nanvol


BAD = [
    (["fme", "--design", "nope", "--at", "0.4", "0"], "design 'nope'"),
    (["fme", "--at", "nan", "0"], "finite"),
    (["fme", "--at", "0.4", "inf"], "finite"),
    (["fme", "--at", "0.4"], "expected 2"),
    (["fme", "--design", "{neg}", "--at", "0.4", "0"], "l3"),
    (["fme", "--design", "{nan}", "--at", "0.4", "0"], "finite"),
    (["analyze", "--workspace", "{vol}"], "r_m"),
    (["analyze", "--workspace", "{junk}"], "malformed JSON"),
    (["analyze", "--workspace", "{nanvol}"], "finite"),
    (["analyze", "--workspace", "nowhere"], "no such file"),
    (["analyze", "--design", "{neg}"], "l3"),
    (["table1", "--workspace", "{vol}"], "r_m"),
    (["optimize", "--weights", "1"], "--weights"),
    (["optimize", "--weights", "1,nan"], "--weights"),
    (["optimize", "--weights", "0,0", "--workspace", "{vol}"], "r_m"),
    (["optimize", "--bounds", "0.3,0.1,0.1,1.0"], "bounds.l_m"),
    (["optimize", "--l5", "-1"], "--l5"),
    (["optimize", "--maxiter", "0"], "--maxiter"),
    (["optimize", "--start", "{neg}"], "l3"),
]


def _exit_code(argv):
    try:
        return main(argv)
    except SystemExit as exc:  # argparse rejects the argument itself
        return exc.code


@pytest.mark.parametrize("argv, needle", BAD)
def test_bad_input_one_line_nonzero_exit(capsys, tmp_path, argv, needle):
    neg, nan, vol, junk, nanvol = _bad_files(tmp_path)
    argv = [a.format(neg=neg, nan=nan, vol=vol, junk=junk, nanvol=nanvol) for a in argv]
    assert _exit_code(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("brakebench: error:") and needle in lines[0]
    assert "Traceback" not in err


def test_console_script_error_has_no_traceback(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "brakebench", "fme", "--design", "nope", "--at", "0.4", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr


def test_table1_text_side_by_side(capsys):
    assert main(["table1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "Table I on workspace table1 (m = 3813)"
    paper = [line for line in out if "paper" in line]
    assert len(paper) == 2 and "7.509" in paper[0] and "112.9" in paper[0]
    ours = [line.split() for line in out if line.split()[:1] == ["ours"]]
    assert ours[0][1:5] == ["7.284", "1.586", "4.0", "112.9"]


def test_plots_with_invalid_points_do_not_warn(capsys, tmp_path):
    vol = tmp_path / "mixed.txt"
    vol.write_text("0.4 0\n2 0\n0.45 0.1\n")
    only_bad = tmp_path / "bad.txt"
    only_bad.write_text("5 0\n")
    for w in (vol, only_bad):
        assert main(["analyze", "--workspace", str(w), "--plots", str(tmp_path / w.stem)]) == 0
        assert len(list((tmp_path / w.stem).glob("*.png"))) == 2
    assert "invalid = 1" in capsys.readouterr().out


def test_fig10_legend_beside_the_sector_and_its_own_colour_scale(tmp_path, monkeypatch):
    """Fig. 10: the legend lies outside the axes (it covered the sector), and the colour bar
    spans this design's own range of max β (a shared 45–180° scale made `after` one colour)."""
    import numpy as np
    from brakebench.control.design import load_design
    from brakebench.control.workspace import load_workspace

    from brakebench.cli import plots

    figs = []
    close = plots.plt.close
    monkeypatch.setattr(plots.plt, "close", lambda fig: figs.append(fig))
    _, pts = load_workspace("table1")
    plots.plot_reference_force_map(load_design("after"), pts, tmp_path / "f.png", n_arrows=20)
    fig = figs[-1]
    try:
        fig.canvas.draw()
        ax = fig.axes[0]
        assert not fig.legends[0].get_window_extent().overlaps(ax.get_window_extent())
        sc = ax.collections[0]
        pf = np.asarray(sc.get_array(), dtype=float)
        pf = pf[np.isfinite(pf)]
        assert (sc.norm.vmin, sc.norm.vmax) == tuple(np.percentile(pf, [2, 98]))
    finally:
        close(fig)
