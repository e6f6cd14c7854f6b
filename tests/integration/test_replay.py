"""Counterfactual replay: recorded hands in the experiment document and the plant, the target
inference, and real lockstep replays (bit-identical where the operator is known exactly, a
stated tolerance where it is inferred; the paper's Fig. 15 claim on `before` and `after`)."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from brakebench.control.experiment import ExperimentError, RecordedHand, parse_experiment
from brakebench.emulator.hand import RecordedTrajectory
from brakebench.runtime.replay import _document, infer_target
from hypothesis import given
from hypothesis import strategies as st
from support.report import EXAMPLE, run_doc, short_doc

from brakebench.cli import main

#: columns that are not the physics: the loop's global cycle counter and its timing
NOT_PHYSICS = {"cycle", "lateness_us", "compute_us", "io_us", "period_us"}


def _doc_with_hand(hand: dict, **over) -> dict:
    d = json.loads(EXAMPLE.read_text())
    d["hand"] = hand
    d.update(over)
    return d


def test_recorded_hands_parse_and_round_trip():
    hand = {"kind": "recorded_force", "start_m": [0.28, 0.12], "t_s": [0.001, 0.002, 0.003],
            "force_n": [[1, 0], [2, 0], [3, -1]], "motion_s": [[0.001, 0.002]]}
    exp = parse_experiment(_doc_with_hand(hand, duration_s=0.003))
    assert isinstance(exp.hand, RecordedHand) and exp.hand.values[2] == (3.0, -1.0)
    assert exp.hand.motion_intervals() == ((0.001, 0.002),)
    again = parse_experiment(_document(json.loads(json.dumps(exp.to_dict()))))  # as meta.json
    assert again.hand == exp.hand
    tgt = {"kind": "recorded_target", "start_m": [0.28, 0.12], "t_s": [0.0, 1.0],
           "target_m": [[0.28, 0.12], [0.3, 0.1]], "stiffness_n_per_m": 400.0}
    h = parse_experiment(_doc_with_hand(tgt)).hand
    assert h.stiffness_n_per_m == 400.0 and h.damping_ns_per_m == 0.0
    assert h.motion_intervals() == ((0.0, 1.0),)


@pytest.mark.parametrize("change,field", [
    ({"kind": "telepathy"}, "hand.kind"),
    ({"t_s": [0.0, 0.0]}, "hand.t_s"),          # not strictly increasing
    ({"t_s": [-1.0, 0.0]}, "hand.t_s"),
    ({"t_s": []}, "hand.t_s"),
    ({"force_n": [[1, 0]]}, "hand.force_n"),    # one pair for two times
    ({"force_n": [[1, 0], [1e9, 0]]}, "hand.force_n"),
    ({"force_n": [[1, 0], [float("nan"), 0]]}, "hand.force_n"),
    ({"target_m": [[0, 0], [0, 0]]}, "hand.target_m"),  # not a field of recorded_force
    ({"motion_s": [[1.0, 0.5]]}, "hand.motion_s"),
])
def test_recorded_hand_validation_names_the_field(change, field):
    hand = {"kind": "recorded_force", "start_m": [0.28, 0.12], "t_s": [0.001, 0.002],
            "force_n": [[1, 0], [2, 0]], **change}
    with pytest.raises(ExperimentError) as e:
        parse_experiment(_doc_with_hand(hand))
    assert e.value.field == field


def test_recorded_force_needs_the_rigid_plant():
    hand = {"kind": "recorded_force", "start_m": [0.28, 0.12], "t_s": [0.001],
            "force_n": [[1, 0]]}
    with pytest.raises(ExperimentError, match="rigid"):
        parse_experiment(_doc_with_hand(hand, walls=[], fidelity="kinematic"))


def test_recorded_trajectories_sample_as_documented():
    f = RecordedTrajectory(RecordedHand("recorded_force", (0.0, 0.0), (0.001, 0.002),
                                        ((1.0, 0.0), (2.0, 0.0))))
    assert f.stiffness_n_per_m == 0.0 and f.damping_ns_per_m == 0.0
    assert f.at(0.0005).press_n == (1.0, 0.0)
    assert f.at(0.001).press_n == (1.0, 0.0)   # the sample stamped at the step's end
    assert f.at(0.0011).press_n == (2.0, 0.0)
    assert f.at(0.0021).press_n == (0.0, 0.0)  # released after the recording
    g = RecordedTrajectory(RecordedHand("recorded_target", (0.0, 0.0), (0.0, 1.0, 2.0),
                                        ((0.0, 0.0), (1.0, 0.0), (1.0, 2.0)), 100.0, 1.0))
    a = g.at(1.0)  # at a sample: its value, the slope into it
    assert (a.x_m, a.y_m, a.vx_m_per_s, a.vy_m_per_s) == (1.0, 0.0, 1.0, 0.0)
    b = g.at(1.5)
    assert (b.x_m, b.y_m, b.vx_m_per_s, b.vy_m_per_s) == (1.0, 1.0, 0.0, 2.0)
    c = g.at(5.0)
    assert (c.x_m, c.y_m, c.vx_m_per_s) == (1.0, 2.0, 0.0)


@given(st.lists(st.floats(-20, 20), min_size=2, max_size=60),
       st.floats(50, 2000), st.floats(0, 50))
def test_infer_target_inverts_the_impedance(fs, k, b):
    """Forces made by a hand F = K e + B ė (backward differences) give back its target."""
    n = len(fs)
    t = np.arange(1, n + 1) * 1e-3
    x = np.column_stack([np.linspace(0.3, 0.31, n), np.linspace(0.1, 0.0, n)])
    e = np.column_stack([np.asarray(fs) / k, -np.asarray(fs) / (2 * k)])
    f = np.empty_like(e)
    f[0] = k * e[0]
    f[1:] = k * e[1:] + b * np.diff(e, axis=0) / 1e-3
    np.testing.assert_allclose(infer_target(t, x, f, k, b), x + e, rtol=0, atol=1e-12)


def test_infer_target_needs_a_stiffness():
    with pytest.raises(ValueError, match="stiffness"):
        infer_target(np.array([0.0, 1e-3]), np.zeros((2, 2)), np.zeros((2, 2)), 0.0, 10.0)


# -- real lockstep replays ------------------------------------------------------------------

@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A short emulated §8 run on `after` with the coercive controller."""
    tmp = tmp_path_factory.mktemp("replay")
    return Path(run_doc(short_doc(), tmp / "data")["log_path"]), tmp


def _replay(log: Path, out: Path, *argv: str) -> dict:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["replay", str(log), "--out", str(out), "--summary-json", *argv])
    assert rc == 0, buf.getvalue()
    return json.loads(buf.getvalue().strip().splitlines()[-1])


def _table(log) -> dict[str, np.ndarray]:
    t = pq.read_table(Path(log) / "telemetry.parquet")
    return {c: t.column(c).to_numpy() for c in t.column_names}


@pytest.mark.parametrize("mode,operator", [("intent", "script"), ("force", "recorded")])
def test_replay_under_its_own_design_is_bit_identical(source, mode, operator):
    """Emulated, its operator known exactly (the script; the recorded force): the replay's log
    is the source's, bit for bit, in every column but the loop's cycle counter and timing."""
    log, tmp = source
    s = _replay(log, tmp / f"same-{mode}", "--mode", mode)
    assert s["status"] == "completed"
    assert s["replay"]["mode"] == mode and s["replay"]["operator"] == operator
    assert s["replay"]["of"] == log.name and s["replay"]["design"] == "after"
    a, b = _table(log), _table(s["log_path"])
    assert a.keys() == b.keys() and len(a["t_s"]) == len(b["t_s"])
    for col in sorted(a.keys() - NOT_PHYSICS):
        assert np.array_equal(a[col], b[col], equal_nan=True), col
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    assert meta["replay"]["of"] == log.name and meta["replay"]["mode"] == mode
    saved = json.loads((Path(s["log_path"]) / "summary.json").read_text())
    assert saved["replay"]["operator"] == operator
    assert [Path(p).name for p in s["compare"]][0] == "compare-path.png"
    assert all(Path(p).stat().st_size > 0 for p in s["compare"])


def test_replay_with_an_inferred_intent_within_tolerance(source):
    """The target inferred from the log (as for a real rig) reproduces F_h at the recorded
    states only up to K × the encoder quantum (the log's x is quantised); stick–slip then
    amplifies the difference. Stated tolerance: F_h within 0.1 N while the hand holds still
    (first 0.2 s), the path within 3 mm, max γ within 3°, the stuck time while the hand moves
    within 0.03 s, the distance along the wall within 5 mm."""
    log, tmp = source
    s = _replay(log, tmp / "inferred", "--mode", "intent", "--intent-from", "log", "--csv")
    assert s["replay"]["operator"] == "inferred"
    csv_rows = (Path(s["log_path"]) / "telemetry.csv").read_text().count("\n") - 1  # --csv
    assert csv_rows == pq.read_metadata(Path(s["log_path"]) / "telemetry.parquet").num_rows
    src = json.loads((log / "summary.json").read_text())
    a, b = _table(log), _table(s["log_path"])
    hold = a["t_s"] < 0.2
    assert np.abs(a["fhx_n"][hold] - b["fhx_n"][hold]).max() < 0.1
    assert np.abs(a["fhy_n"][hold] - b["fhy_n"][hold]).max() < 0.1
    assert np.hypot(a["x_m"] - b["x_m"], a["y_m"] - b["y_m"]).max() < 3e-3
    assert abs(s["max_gamma_deg"] - src["max_gamma_deg"]) < 3.0
    assert abs(s["stuck_moving_s"] - src["stuck_moving_s"]) < 0.03
    assert abs(s["distance_along_wall_m"] - src["distance_along_wall_m"]) < 5e-3
    # ... and it is not the script: the logs differ
    assert not np.array_equal(a["x_m"], b["x_m"])


def test_replay_cli_errors_one_line(source, tmp_path, capsys):
    log, _ = source
    assert main(["replay", str(tmp_path / "nope"), "--mode", "force", "--out",
                 str(tmp_path)]) == 2
    assert "no such log" in capsys.readouterr().err
    bare = tmp_path / "bare.parquet"
    bare.write_bytes((log / "telemetry.parquet").read_bytes())
    assert main(["replay", str(bare), "--mode", "force", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no experiment document" in err[0]
    with pytest.raises(SystemExit):
        main(["replay", str(log), "--mode", "telepathy", "--out", str(tmp_path)])


def _retarding_n(log) -> float:
    """Mean hand force against the motion along the wall (−F_hy) while following it."""
    t = _table(log)
    m = (t["t_s"] > 0.42) & (t["t_s"] < 4.42)
    return float(-t["fhy_n"][m].mean())


def test_fig15_before_and_after(tmp_path):
    """§8 on `after`, replayed on `before` with the same operator (paper §8.2, Fig. 15: the
    optimisation decreases the maximum approximation angle; the unoptimised mechanism gets
    F_h in its pseudo friction cone where the optimised one does not, and needs a larger
    hand force to move along the surface).

    * force (the same F_h, as the paper's Fig. 15 computes with the same v and F_h): on
      `before` max γ is larger, the handle is stuck far longer while the hand moves and gets
      less far along the wall — the claim, reproduced;
    * intent (the same script, the operator reacting): max γ is larger and the hand pushes
      harder along the wall (−F_hy) on `before` — reproduced; the stuck time while the hand
      moves is NOT larger on `before` (within 0.03 s of `after`'s): that part of the claim is
      not reproduced under this reading.
    """
    src = run_doc(json.loads(EXAMPLE.read_text()), tmp_path / "data")
    log = Path(src["log_path"])
    force = _replay(log, tmp_path / "f", "--mode", "force", "--design", "before")
    intent = _replay(log, tmp_path / "i", "--mode", "intent", "--design", "before")
    assert force["replay"]["design"] == intent["replay"]["design"] == "before"
    assert force["max_gamma_deg"] > src["max_gamma_deg"] + 10
    assert force["stuck_moving_s"] > 5 * src["stuck_moving_s"]
    assert force["distance_along_wall_m"] < 0.5 * src["distance_along_wall_m"]
    assert intent["max_gamma_deg"] > src["max_gamma_deg"]
    assert _retarding_n(intent["log_path"]) > _retarding_n(log)
    assert abs(intent["stuck_moving_s"] - src["stuck_moving_s"]) < 0.03


def test_a_source_without_a_script_is_inferred_with_the_default_impedance(source):
    """A run of a person at a real rig has no hand script: intent is inferred (K, B the
    document defaults), start at the log's first position; asking for the script refuses."""
    from brakebench.runtime.replay import replay_document

    from brakebench.report.source import read_meta, read_table

    log, _ = source
    meta, table = read_meta(log), read_table(log)
    meta = {**meta, "experiment": {k: v for k, v in meta["experiment"].items() if k != "hand"}}
    doc, rec = replay_document(meta, table, "intent", design="before")
    assert rec["operator"] == "inferred" and "K = 400 N/m, B = 10 N·s/m" in rec["operator_text"]
    hand = doc["hand"]
    assert hand["kind"] == "recorded_target" and "motion_s" not in hand
    assert hand["start_m"] == [table["x_m"][0].as_py(), table["y_m"][0].as_py()]
    assert len(hand["target_m"]) == table.num_rows and doc["design"] == "before"
    parse_experiment(doc)
    with pytest.raises(ValueError, match="no hand script"):
        replay_document(meta, table, "intent", intent_from="script")
    doc, rec = replay_document(meta, table, "force", walls=[])
    assert doc["walls"] == [] and rec["scene"] == "replaced"
