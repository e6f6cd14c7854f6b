"""The bench's wall stiffness limit holds on every way in, and a profile's handle force limit
releases the brakes.

The limit is the design's ``limits.wall_stiffness_max_n_per_m``, lowered by a device profile's
``wall_stiffness_max_n_per_m``; the control loop refuses a stiffer wall or shape wherever a
command enters it (set_walls, set_shapes, set_scene, start), so ``brakebench run``, a
``BenchClient`` and the service meet the same check: a ``ValueError`` naming the field and the
allowed range, one line and a non-zero exit on the command line, 422 from the service. All on
the real stack: the bench process, the emulator over Modbus TCP on loopback, the service on
the real bench process.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from brakebench.runtime.client import BenchClient
from support.service import controller, running_service

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"
AFTER = {"l_m": [0.300, 0.200, 0.124, 0.291, 0.300], "k": [1.0, 1.0, 0.781, 0.100]}
STIFF = {"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e7}
SOFT = {**STIFF, "stiffness_n_per_m": 1000.0}  # at the limit: taken
CIRCLE = {"kind": "circle", "center_m": [0.3, 0.12], "radius_m": 0.01, "side": "outside",
          "stiffness_n_per_m": 1e7}


def _design(tmp_path: Path) -> Path:
    p = tmp_path / "soft.json"
    p.write_text(json.dumps({"name": "soft", **AFTER,
                             "limits": {"wall_stiffness_max_n_per_m": 1000}}))
    return p


def _profile(tmp_path: Path) -> Path:
    p = tmp_path / "rig.json"
    p.write_text(json.dumps({"name": "soft-rig", "wall_stiffness_max_n_per_m": 1000}))
    return p


def test_cli_run_with_a_design_limit_refuses_the_stiff_wall(tmp_path, capsys):
    # the repro: the example's 1e7 N/m wall under a design whose limit is 1000 N/m
    rc = main(["run", str(EXAMPLE), "--design", str(_design(tmp_path)),
               "--data-dir", str(tmp_path / "data"), "--summary-json"])
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert rc != 0 and cap.out.strip() == "", cap.out
    assert len(err) == 1, err
    assert "walls[0].stiffness_n_per_m: must be in [0, 1000] N/m" in err[0], err
    assert "design 'soft'" in err[0] and "got 1e+07" in err[0], err
    assert not list((tmp_path / "data").glob("logs/*/meta.json"))  # nothing ran


@pytest.mark.parametrize("transport,scene", [("modbus", "walls"), ("inprocess", "walls"),
                                             ("inprocess", "shapes")])
def test_cli_run_with_a_profile_limit_refuses_the_stiff_scene(tmp_path, capsys, transport,
                                                               scene):
    # the profile's 1000 N/m under the design's 1e8: the loop of either transport refuses
    doc = json.loads(EXAMPLE.read_text())
    if scene == "shapes":
        doc["walls"], doc["shapes"] = [], [CIRCLE]
    p = tmp_path / "exp.json"
    p.write_text(json.dumps(doc))
    rc = main(["run", str(p), "--profile", str(_profile(tmp_path)), "--transport", transport,
               "--data-dir", str(tmp_path / "data"), "--summary-json"])
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert rc != 0 and cap.out.strip() == "", cap.out
    assert len(err) == 1, err
    assert (f"{scene}[0].stiffness_n_per_m: must be in [0, 1000] N/m (wall_stiffness_max_n_per_m "
            "of profile 'soft-rig'), got 1e+07") in err[0], err
    assert not list((tmp_path / "data").glob("logs/*/meta.json"))  # nothing ran


def test_bench_client_refuses_above_the_design_limit_on_every_way_in(tmp_path):
    doc = json.loads(EXAMPLE.read_text())
    doc["design"] = str(_design(tmp_path))
    with BenchClient.spawn(rig="emulator", design=str(_design(tmp_path)),
                           emulator_mode="lockstep", data_dir=tmp_path / "data",
                           start_timeout_s=120) as c:
        with pytest.raises(ValueError, match=r"^walls\[0\]\.stiffness_n_per_m: must be in "
                                             r"\[0, 1000\] N/m .*design 'soft'.*got 1e\+07"):
            c.set_walls([STIFF])
        with pytest.raises(ValueError, match=r"^shapes\[0\]\.stiffness_n_per_m: .*1000\]"):
            c.set_shapes([CIRCLE])
        with pytest.raises(ValueError, match=r"^walls\[1\]\.stiffness_n_per_m: .*1000\]"):
            c.set_scene([SOFT, STIFF], [])
        assert c.status()["walls"] == []  # none of them was applied
        with pytest.raises(ValueError, match=r"^walls\[0\]\.stiffness_n_per_m: .*1000\]"):
            c.start_experiment("stiff-1", doc)
        assert c.status()["state"] in ("idle", "faulted")
        c.set_walls([SOFT])  # at the limit
        assert [w["stiffness_n_per_m"] for w in c.status()["walls"]] == [1000.0]


def test_bench_client_refuses_above_the_profile_limit(tmp_path):
    with BenchClient.spawn(rig="emulator", design="after", profile=str(_profile(tmp_path)),
                           emulator_mode="lockstep", data_dir=tmp_path / "data",
                           start_timeout_s=120) as c:
        with pytest.raises(ValueError, match=r"^walls\[0\]\.stiffness_n_per_m: must be in "
                                             r"\[0, 1000\] N/m \(wall_stiffness_max_n_per_m "
                                             r"of profile 'soft-rig'\), got 1e\+07"):
            c.set_walls([STIFF])
        assert c.status()["walls"] == []


def test_a_profile_may_only_lower_the_design_limit(tmp_path):
    p = tmp_path / "rig.json"
    p.write_text(json.dumps({"wall_stiffness_max_n_per_m": 2000}))
    with pytest.raises(ValueError, match=r"wall_stiffness_max_n_per_m: must be in \(0, 1000\]"):
        BenchClient.spawn(rig="emulator", design=str(_design(tmp_path)), profile=str(p),
                          emulator_mode="lockstep", data_dir=tmp_path / "data")


def test_service_refuses_above_the_profile_limit_with_422(tmp_path):
    # the profile key the service once read was refused by the bench, so no service started
    # with a profile limit; now it is the profile's own key, read by both
    from brakebench.service.app import spawn_bench

    with running_service(tmp_path / "svc", spawn_bench,
                         cfg_kw={"rig": "fake", "emulator_mode": "lockstep",
                                 "profile": str(_profile(tmp_path))}) as (base, _app):
        c = controller(base)
        info = c.get("/api/info").json()
        assert info["wall_stiffness_max_n_per_m"] == 1000.0
        # the page's copy: every range of control/model/limits.py, with the bench's limit
        assert info["limits"]["wall_stiffness_max_n_per_m"] == 1000.0
        assert "profile 'soft-rig'" in info["limits"]["wall_stiffness_source"]
        assert info["limits"]["duration_max_s"] == 86400.0
        r = c.post("/api/walls", json=STIFF)
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["field"] == "stiffness_n_per_m", body
        msg = body["detail"][0]["msg"]
        assert "must be in (0, 1000] N/m (wall_stiffness_max_n_per_m of profile 'soft-rig')" \
            in msg, msg
        r = c.post("/api/experiments", json={"name": "stiff", "duration_s": 0.2,
                                             "walls": [STIFF]})
        assert r.status_code == 422 and r.json()["field"] == "walls[0].stiffness_n_per_m", r.text
        assert c.post("/api/walls", json=SOFT).status_code == 201
        assert [w["stiffness_n_per_m"] for w in c.get("/api/bench").json()["walls"]] == [1000.0]


@pytest.mark.parametrize("bad", [0, -1, True, "100", 1e6])
def test_a_bad_force_limit_is_refused_naming_the_field(bad):
    from brakebench.device.profile import ProfileError, load_profile

    with pytest.raises(ProfileError, match=r"^force_max_n: must be in \(0, 100000\] N"):
        load_profile({"force_max_n": bad})


def test_a_handle_force_above_the_profiles_limit_releases_and_faults(tmp_path, capsys):
    """§8's hand presses about 3 N into the wall: a rig whose profile allows 2 N faults the run
    (brakes released, the reason names the limit); one that allows 100 N completes it."""
    def run(limit: float) -> tuple[int, dict]:
        prof = tmp_path / f"f{limit:g}.json"
        prof.write_text(json.dumps({"force_max_n": limit}))
        rc = main(["run", str(EXAMPLE), "--profile", str(prof), "--data-dir",
                   str(tmp_path / "data"), "--summary-json"])
        out = capsys.readouterr().out.strip().splitlines()
        return rc, json.loads(out[-1])

    rc, summary = run(2.0)
    assert rc == 1 and summary["status"] == "faulted", summary
    assert "above the profile's force_max_n 2 N" in summary["reason"], summary["reason"]
    rc, summary = run(100.0)
    assert rc == 0 and summary["status"] == "completed", summary
