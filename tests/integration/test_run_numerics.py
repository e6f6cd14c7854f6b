"""``brakebench run``: every speed-accuracy knob reaches the run and is recorded; fidelity rules;
a slow start (the bench process or its first link delayed) is waited for or reported."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from brakebench.control.experiment import ACCURACY_PRESETS
from support.slowhost import slow_bench

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def _short(tmp_path, **over) -> Path:
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.2  # a short follow keeps the test fast
    doc.update(over)
    for k in [k for k, v in over.items() if v is None]:
        doc.pop(k)
    p = tmp_path / "exp.json"
    p.write_text(json.dumps(doc))
    return p


def _run(tmp_path, capsys, *argv) -> tuple[int, dict | None, str]:
    rc = main(["run", str(_short(tmp_path)), "--data-dir", str(tmp_path / "data"),
               "--summary-json", *argv])
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if cap.out.strip() else None), cap.err


def test_knobs_from_the_command_line_reach_the_metadata_and_summary(tmp_path, capsys):
    rc, s, _ = _run(tmp_path, capsys, "--plant-step-s", "1e-4", "--integrator", "implicit",
                    "--velocity-filter", "lowpass:150")
    assert rc == 0 and s["status"] == "completed"
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    for rec in (meta["numerics"], s["numerics"]):
        assert rec["plant_step_s"] == 1e-4 and rec["plant_step_source"] == "command line"
        assert rec["plant_step_effective_s"] == pytest.approx(1e-4)
        assert rec["integrator"] == "implicit" and rec["integrator_source"] == "command line"
        assert rec["velocity_filter"] == "lowpass:150"
        assert rec["velocity_filter_source"] == "command line"
        assert rec["fidelity"]["level"] == "rigid" and rec["control_rate_hz"] == 1000.0
    assert meta["experiment"]["plant_step_s"] == 1e-4


def test_defaults_are_recorded_with_their_source(tmp_path, capsys):
    rc, s, _ = _run(tmp_path, capsys, "--velocity-filter", "window:4")
    assert rc == 0
    n = s["numerics"]
    assert n["plant_step_s"] == 1e-3 and n["plant_step_source"] == "default"
    assert n["integrator"] == "implicit" and n["integrator_source"] == "default"
    assert n["velocity_filter"] == "window:4" and n["velocity_filter_source"] == "command line"
    assert n["control_rate_hz"] == 1000.0 and n["control_rate_hz_source"] == "experiment"
    assert n["plant_engine"] == "python" and n["plant_engine_requested"] == "auto"
    assert "stuck_moving_s" in s


def test_accuracy_preset_says_what_it_picked_and_explicit_options_win(tmp_path, capsys):
    rc, s, err = _run(tmp_path, capsys, "--accuracy", "reference", "--integrator", "karnopp")
    assert rc == 0
    assert "accuracy reference" in err and "karnopp" in err
    assert s["numerics"]["integrator"] == "karnopp"
    assert s["numerics"]["integrator_source"] == "command line"
    assert s["numerics"]["accuracy_source"] == "command line"
    assert s["numerics"]["plant_step_s"] == 1e-4
    assert s["numerics"]["plant_step_source"] == "preset reference"
    assert s["numerics"]["velocity_filter_source"] == "preset reference"
    assert s["numerics"]["accuracy"] == "reference"
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    assert meta["experiment"]["accuracy"] == "reference"


def test_each_accuracy_preset_runs_its_own_plant_step_in_lockstep(tmp_path, capsys):
    # two presets that run the same plant step are one setting under two names (the removed
    # ``fast`` was ``default`` in lockstep at 1 kHz): every preset's effective step differs
    steps = {}
    for name in ACCURACY_PRESETS:
        (tmp_path / name).mkdir()
        rc, s, _ = _run(tmp_path / name, capsys, "--accuracy", name)
        assert rc == 0 and s["status"] == "completed"
        steps[name] = s["numerics"]["plant_step_effective_s"]
    assert steps == {"default": pytest.approx(1e-3), "reference": pytest.approx(1e-4)}


def test_a_removed_accuracy_preset_is_one_line_naming_the_allowed_ones(tmp_path, capsys):
    p = _short(tmp_path, accuracy="fast")
    rc = main(["run", str(p), "--data-dir", str(tmp_path / "data")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "accuracy" in err[0] and "['default', 'reference']" in err[0] and "fast" in err[0]
    assert not (tmp_path / "data" / "logs").exists()


def test_accuracy_default_prints_the_plant_step_it_takes(tmp_path, capsys):
    rc, s, err = _run(tmp_path, capsys, "--accuracy", "default")
    assert rc == 0
    line = next(x for x in err.splitlines() if "accuracy default" in x)
    assert "emulator default s" not in line
    assert "plant step 0.001 s (the emulator's lockstep default)" in line
    assert s["numerics"]["plant_step_s"] == 1e-3
    assert s["numerics"]["plant_step_source"] == "default"


def test_document_knobs_are_experiment_and_command_line_knobs_command_line(tmp_path, capsys):
    p = _short(tmp_path, control_rate_hz=1000, integrator="implicit", plant_step_s=5e-4)
    for argv, src in (([], "experiment"), (["--control-rate-hz", "1000", "--integrator",
                                            "implicit", "--plant-step-s", "5e-4"],
                                           "command line")):
        assert main(["run", str(p), "--data-dir", str(tmp_path / "d"), "--summary-json",
                     *argv]) == 0
        s = json.loads(capsys.readouterr().out)
        meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
        for n in (s["numerics"], meta["numerics"]):
            assert n["control_rate_hz_source"] == src
            assert n["integrator_source"] == src and n["plant_step_source"] == src


def test_inprocess_records_command_line_sources_too(tmp_path, capsys):
    rc, s, _ = _run(tmp_path, capsys, "--transport", "inprocess", "--plant-step-s", "5e-4",
                    "--control-rate-hz", "1000")
    assert rc == 0
    n = s["numerics"]
    assert n["plant_step_source"] == "command line"
    assert n["control_rate_hz_source"] == "command line"
    assert n["plant_engine_requested"] == "auto"
    # without the rate in the document or on the command line, the run takes the bench's
    p = _short(tmp_path, control_rate_hz=None)
    assert main(["run", str(p), "--data-dir", str(tmp_path / "d"), "--summary-json",
                 "--transport", "inprocess"]) == 0
    assert json.loads(capsys.readouterr().out)["numerics"]["control_rate_hz_source"] == "bench"


def test_automatic_fidelity_is_recorded(tmp_path, capsys):
    rc, s, _ = _run(tmp_path, capsys)  # the example names rigid itself
    assert s["numerics"]["fidelity_source"] == "experiment"
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.2
    del doc["fidelity"]
    p = tmp_path / "auto.json"
    p.write_text(json.dumps(doc))
    assert main(["run", str(p), "--data-dir", str(tmp_path / "d2"), "--summary-json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["numerics"]["fidelity"]["level"] == "rigid"
    assert s["numerics"]["fidelity_source"] == "automatic"


def test_kinematic_with_walls_is_refused_before_anything_starts(tmp_path, capsys):
    rc = main(["run", str(_short(tmp_path)), "--fidelity", "kinematic",
               "--data-dir", str(tmp_path / "data")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "fidelity.level" in err[0] and "kinematic cannot display walls" in err[0]
    assert not (tmp_path / "data" / "logs").exists()


@pytest.mark.parametrize("argv,field", [
    (["--velocity-filter", "median:3"], "velocity_filter"),
    (["--velocity-filter", "lowpass:abc"], "velocity_filter"),
    (["--plant-step-s", "0.5"], "plant_step_s"),
])
def test_bad_knobs_one_line_exit_2(tmp_path, capsys, argv, field):
    rc = main(["run", str(_short(tmp_path)), "--data-dir", str(tmp_path), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and field in err[0]


def test_start_waits_for_a_slow_first_link(tmp_path, capsys, monkeypatch):
    # the loop's first connect to the fresh-scene emulator takes 1.5 s: without the wait the
    # start is refused with "no link to the rig"
    slow_bench(monkeypatch, link_delay_s=1.5)
    rc, s, err = _run(tmp_path, capsys)
    assert rc == 0, err
    assert s["status"] == "completed"


def test_slow_bench_start_is_reported_as_a_timeout(tmp_path, capsys, monkeypatch):
    slow_bench(monkeypatch, start_delay_s=20)
    rc, s, err = _run(tmp_path, capsys, "--start-timeout-s", "2")
    assert rc == 1 and s is None
    assert "timed out after 2 s waiting for the bench process" in err


def test_realtime_run_records_the_plant_engine_the_emulator_runs(tmp_path, capsys):
    # `auto` is resolved by the emulator (compiled for a moving rigid plant where numba is
    # installed); the run records what it ran and what was asked. Only the start matters here:
    # a realtime run on a loaded test host may fault on timing, and still records its numerics.
    pytest.importorskip("numba")
    rc, s, err = _run(tmp_path, capsys, "--realtime")
    assert s is not None, err
    n = s["numerics"]
    assert n["plant_engine"] == "compiled" and n["plant_engine_requested"] == "auto"
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    assert meta["numerics"]["plant_engine"] == "compiled"
