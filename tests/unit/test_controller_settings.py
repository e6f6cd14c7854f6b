"""The ``smooth`` and ``pathfollow`` settings (control/controller_settings.py): validated in the
experiment document, carried to the loop, logged with the document, set from ``brakebench run``
in degrees and milliseconds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from brakebench.control.controller_settings import SETTINGS, apply_settings, edge_value_to_doc
from brakebench.control.experiment import ExperimentError, parse_experiment
from brakebench.control.passive import ControlParams

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"
#: columns that time the loop on the wall clock rather than describe the physics
NOT_PHYSICS = {"cycle", "lateness_us", "compute_us", "io_us", "period_us"}
KEYS = [s.key for s in SETTINGS]


def test_defaults_are_the_controllers_defaults_and_round_trip():
    exp = parse_experiment({"duration_s": 1.0})
    d = ControlParams()
    assert (exp.smooth_hysteresis_rad, exp.smooth_fade_s, exp.pathfollow_deadband_rad,
            exp.pathfollow_converge_m) == (d.hysteresis_rad, d.blend_s, d.deadband_rad,
                                           d.converge_m)
    assert apply_settings(d, exp) == d
    doc = {"duration_s": 1.0, "smooth_hysteresis_rad": 0.1, "smooth_fade_s": 0.0,
           "pathfollow_deadband_rad": 1.0, "pathfollow_converge_m": 0.003}
    exp = parse_experiment(doc)
    p = apply_settings(ControlParams(tau_max_nm=(1.0, 2.0, 3.0, 4.0)), exp)
    assert (p.hysteresis_rad, p.blend_s, p.deadband_rad, p.converge_m) == (0.1, 0.0, 1.0, 0.003)
    assert p.tau_max_nm == (1.0, 2.0, 3.0, 4.0)  # the rest of the parameters untouched
    # what the log records reads back to the same experiment (replay parses meta.json's copy)
    logged = {k: v for k, v in exp.to_dict().items() if k != "fidelity_source"}
    back = parse_experiment(json.loads(json.dumps(logged)))
    assert [getattr(back, k) for k in KEYS] == [getattr(exp, k) for k in KEYS]
    # an experiment without them sets all four back to the defaults
    assert apply_settings(p, parse_experiment({"duration_s": 1.0})) == replace_tau(p)


def replace_tau(p: ControlParams) -> ControlParams:
    return ControlParams(tau_max_nm=p.tau_max_nm)


BAD = [(k, v) for k in KEYS for v in (-1e-9, -1.0, 1.5 if k != "smooth_hysteresis_rad" else 0.6,
                                      math.nan, math.inf, True, "0.1", None, [0.1])]


@pytest.mark.parametrize("key,value", BAD)
def test_bad_settings_are_refused_naming_the_field_and_range(key, value):
    s = next(s for s in SETTINGS if s.key == key)
    with pytest.raises(ExperimentError) as ei:
        parse_experiment({"duration_s": 1.0, key: value})
    assert ei.value.field == key
    assert f"[{s.lo:g}, {s.hi:g}] {s.unit}" in str(ei.value)


@pytest.mark.parametrize("key", KEYS)
def test_settings_at_the_ends_of_their_range_are_taken(key):
    s = next(s for s in SETTINGS if s.key == key)
    for v in (s.lo, s.hi, 0, 1e-12):
        assert getattr(parse_experiment({"duration_s": 1.0, key: v}), key) == float(v)


def test_edge_units_convert_and_refuse_out_of_range():
    h = SETTINGS[0]
    assert h.flag == "--smooth-hysteresis-deg"
    assert math.isclose(edge_value_to_doc(h, 2.0), math.radians(2.0), rel_tol=1e-15)
    assert edge_value_to_doc(h, h.hi * h.edge_per_si) == h.hi  # no rounding past the range
    fade = SETTINGS[1]
    assert fade.flag == "--smooth-fade-ms" and edge_value_to_doc(fade, 25.0) == 0.025
    for bad in (-0.001, 1000.001, math.nan, math.inf):
        with pytest.raises(ValueError, match=r"--smooth-fade-ms: must be a number in \[0, 1000\]"
                                             r" ms"):
            edge_value_to_doc(fade, bad)


def _short(tmp_path, **over) -> Path:
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.4  # a short follow keeps the test fast
    doc.update(over)
    p = tmp_path / f"exp{len(list(tmp_path.glob('exp*.json')))}.json"
    p.write_text(json.dumps(doc))
    return p


def _run(tmp_path, capsys, doc: Path, *argv: str):
    rc = main(["run", str(doc), "--transport", "inprocess", "--data-dir",
               str(tmp_path / "data"), "--summary-json", *argv])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out)
    t = pq.read_table(Path(s["log_path"]) / "telemetry.parquet")
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    return s, {c: t[c].to_numpy(zero_copy_only=False) for c in t.column_names
               if c not in NOT_PHYSICS}, meta


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        len(a[c]) == len(b[c]) and np.array_equal(a[c], b[c], equal_nan=a[c].dtype.kind == "f")
        for c in a)


def test_a_setting_changes_the_run_and_is_logged(tmp_path, capsys):
    """``smooth`` with no hysteresis and no fade is ``coercive`` cycle for cycle
    (tests/unit/test_smooth_pathfollow.py), so the run with both set to 0 from the command line
    logs what ``coercive`` logs, and the default ``smooth`` does not: the settings reach the
    loop. The document's own fields do the same as the flags, and the flags win."""
    doc = _short(tmp_path)
    _, coercive, _ = _run(tmp_path, capsys, doc, "--controller", "coercive")
    s0, smooth0, meta0 = _run(tmp_path, capsys, doc, "--controller", "smooth",
                              "--smooth-hysteresis-deg", "0", "--smooth-fade-ms", "0")
    _, smooth, meta = _run(tmp_path, capsys, doc, "--controller", "smooth")
    assert s0["status"] == "completed" and s0["controller"] == "smooth"
    assert _same(smooth0, coercive)
    assert not _same(smooth, coercive)
    assert meta0["experiment"]["smooth_hysteresis_rad"] == 0.0
    assert meta0["experiment"]["smooth_fade_s"] == 0.0
    assert meta["experiment"]["smooth_hysteresis_rad"] == ControlParams().hysteresis_rad
    assert meta["experiment"]["smooth_fade_s"] == ControlParams().blend_s
    in_doc = _short(tmp_path, controller="smooth", smooth_hysteresis_rad=0.0, smooth_fade_s=0.0)
    _, from_doc, _ = _run(tmp_path, capsys, in_doc)
    assert _same(from_doc, coercive)
    _, flag_wins, meta = _run(tmp_path, capsys, in_doc, "--smooth-fade-ms", "10",
                              "--smooth-hysteresis-deg", "2")
    assert meta["experiment"]["smooth_fade_s"] == 0.01
    assert math.isclose(meta["experiment"]["smooth_hysteresis_rad"], math.radians(2))
    assert not _same(flag_wins, coercive)


def test_pathfollow_settings_change_a_guide_run(tmp_path, capsys):
    from support.controllers import arc_doc

    doc = arc_doc(tmp_path)
    _, a, _ = _run(tmp_path, capsys, doc, "--controller", "pathfollow")
    _, b, meta = _run(tmp_path, capsys, doc, "--controller", "pathfollow",
                      "--pathfollow-deadband-deg", "20", "--pathfollow-converge-mm", "50")
    assert not _same(a, b)
    assert math.isclose(meta["experiment"]["pathfollow_deadband_rad"], math.radians(20))
    assert meta["experiment"]["pathfollow_converge_m"] == 0.05


@pytest.mark.parametrize("argv,words", [
    (["--smooth-hysteresis-deg", "-1"], "--smooth-hysteresis-deg: must be a number in [0, 28.6"),
    (["--smooth-fade-ms", "nan"], "--smooth-fade-ms: must be a number in [0, 1000] ms"),
    (["--pathfollow-deadband-deg", "90"], "--pathfollow-deadband-deg: must be a number in [0, 57"),
    (["--pathfollow-converge-mm", "inf"], "--pathfollow-converge-mm: must be a number in [0, 1000]"
                                          " mm"),
])
def test_cli_refuses_a_bad_setting_in_one_line(tmp_path, capsys, argv, words):
    assert main(["run", str(_short(tmp_path)), "--data-dir", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not (tmp_path / "logs").exists()  # refused before anything ran


def test_cli_refuses_a_bad_document_setting_naming_the_field(tmp_path, capsys):
    bad = _short(tmp_path, pathfollow_converge_m=-0.01)
    assert main(["run", str(bad), "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pathfollow_converge_m: must be a number in [0, 1] m" in err[0]
    with pytest.raises(SystemExit) as e:  # not a number at all: argparse's one line
        main(["run", str(bad), "--smooth-fade-ms", "ten"])
    assert e.value.code == 2 and "--smooth-fade-ms" in capsys.readouterr().err


def test_a_sweep_sets_a_setting_on_a_document_that_gives_none():
    from brakebench.runtime.sweepspec import expand, parse_sweep

    doc = json.loads(EXAMPLE.read_text())
    assert "smooth_fade_s" not in doc
    pts = expand(parse_sweep({"experiment": doc, "parameters": {"smooth_fade_s": [0.0, 0.02]}}))
    assert [parse_experiment(p.doc).smooth_fade_s for p in pts] == [0.0, 0.02]
