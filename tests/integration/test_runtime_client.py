"""BenchClient ↔ bench process over the real channel (motionless fake rig: no plant needed)."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest
from brakebench.runtime.client import BenchClient, BenchError
from brakebench.runtime.logwriter import read_log

WALL = {"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e7}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    c = BenchClient.spawn(rig="fake", emulator_mode="lockstep", realtime=False,
                          data_dir=tmp_path_factory.mktemp("bench"))
    yield c
    c.close()
    assert not c.alive()


def test_status_shape(client):
    s = client.status()
    assert s["state"] == "idle" and s["fault"] is None
    for key in ("achieved_hz", "lateness_us", "overruns", "cycles"):
        assert key in s["loop"]
    assert set(s["loop"]["lateness_us"]) == {"p50", "p99", "p999"}
    assert "sched_fifo" in s["realtime"]


def test_bad_input_is_value_error_naming_the_field(client):
    with pytest.raises(ValueError, match=r"walls\[0\]\.stiffness_n_per_m"):
        client.set_walls([{**WALL, "stiffness_n_per_m": -1}])
    with pytest.raises(ValueError, match="experiment_id"):
        client.start_experiment("../evil", {"duration_s": 1.0})
    with pytest.raises(ValueError, match="controller"):
        client.start_experiment("bad-controller", {"controller": "magic", "duration_s": 1.0})
    with pytest.raises(ValueError, match="rig"):
        BenchClient.spawn(rig="tcp://x", data_dir="unused")


def test_state_refusals_are_bench_errors(client):
    with pytest.raises(BenchError, match="reset"):
        client.reset_fault()
    with pytest.raises(BenchError, match="stop"):
        client.stop_experiment()
    client.arm()
    with pytest.raises(BenchError):
        client.arm()
    client.estop()
    assert client.status()["state"] == "faulted"
    with pytest.raises(BenchError, match="not allowed"):
        client.arm()
    client.reset_fault()
    assert client.status()["state"] == "idle"


def test_experiment_logs_and_summary(client):
    client.set_walls([WALL])
    assert client.status()["walls"][0]["stiffness_n_per_m"] == 1e7
    client.start_experiment("fake-1", {"controller": "approximation", "duration_s": 0.2,
                                       "walls": [WALL]})
    s = client.wait_experiment(timeout_s=20)
    assert s is not None and s["status"] == "completed"
    for key in ("reason", "started_at", "ended_at", "duration_s", "max_gamma_deg", "stuck_s",
                "max_penetration_m", "distance_along_wall_m", "achieved_rate_hz", "overruns",
                "log_path"):
        assert key in s
    files = client.log_files("fake-1")
    table = read_log(files["dir"])
    assert table.num_rows == pq.read_table(files["parquet"]).num_rows >= 200
    assert "fdx_n" in table.column_names
    frames = client.telemetry(0)
    assert frames and {"seq", "t_s", "p_m", "theta_rad", "F_h", "F_d", "F_disp", "gamma_deg",
                       "active", "pfc", "state"} <= set(frames[-1])
    with pytest.raises(ValueError, match="already has a log"):
        client.start_experiment("fake-1", {"duration_s": 0.2})


def test_estop_does_not_wait_behind_a_call_in_progress(client):
    """E-stop goes out of band: it must latch even while another caller holds the channel
    (e.g. a start_experiment that is restarting the emulator)."""
    import threading

    if client.status()["state"] == "faulted":
        client.reset_fault()
    client.arm()
    holding, release = threading.Event(), threading.Event()

    def busy_caller():
        with client._lock:  # what a long request in progress does
            holding.set()
            release.wait(30)

    busy = threading.Thread(target=busy_caller)
    busy.start()
    assert holding.wait(10)
    stopper = threading.Thread(target=client.estop)
    stopper.start()
    stopper.join(10)
    returned_while_busy = not stopper.is_alive()
    release.set()
    busy.join(10)
    stopper.join(10)
    assert returned_while_busy, "estop() blocked behind the call in progress"
    import time

    t_end = time.monotonic() + 10  # out of band: latched within a period of the signal arriving
    while client.status()["state"] != "faulted" and time.monotonic() < t_end:
        time.sleep(0.01)
    s = client.status()
    assert s["state"] == "faulted" and "e-stop" in s["fault"]
    client.reset_fault()
    assert client.status()["state"] == "idle"


def test_set_shapes_beside_walls(client):
    circle = {"kind": "circle", "center_m": [0.32, 0.05], "radius_m": 0.02, "side": "outside",
              "stiffness_n_per_m": 1e5}
    client.set_walls([WALL])
    client.set_shapes([circle])
    s = client.status()
    assert s["shapes"] == [{**circle, "damping_ns_per_m": 0.0}] and len(s["walls"]) == 1
    with pytest.raises(ValueError, match=r"shapes\[0\]\.radius_m"):
        client.set_shapes([{**circle, "radius_m": -1}])
    with pytest.raises(ValueError, match="16 primitives"):
        client.set_shapes([circle] * 16)  # 16 shapes + 1 wall
    with pytest.raises(ValueError, match="16 primitives"):
        client.set_walls([WALL] * 16)  # 16 walls + 1 shape
    assert client.status()["shapes"][0]["radius_m"] == 0.02  # refused: the scene is unchanged
    client.set_shapes([])
    client.set_walls([])
    assert client.status()["shapes"] == []


def test_set_scene_replaces_walls_and_shapes_at_once(client):
    circle = {"kind": "circle", "center_m": [0.32, 0.05], "radius_m": 0.02, "side": "inside",
              "stiffness_n_per_m": 1e5}
    client.set_scene([], [circle] * 10)
    with pytest.raises(ValueError, match="16 primitives"):
        client.set_walls([WALL] * 12)  # beside the 10 shapes: 22
    client.set_scene([WALL] * 12, [])  # the whole scene at once: 12
    s = client.status()
    assert len(s["walls"]) == 12 and s["shapes"] == []
    with pytest.raises(ValueError, match=r"shapes\[2\]\.side"):
        client.set_scene([], [circle, circle, {**circle, "side": "left"}])
    with pytest.raises(ValueError, match="16 primitives"):
        client.set_scene([WALL] * 8, [circle] * 9)
    assert len(client.status()["walls"]) == 12  # refused: unchanged
    client.set_scene([], [])


def test_reads_answer_while_a_start_holds_the_command_channel(tmp_path):
    """Status, telemetry and timing go on the read channel: a start that starts the
    experiment's emulator and waits for its link (held here for 4 s by the test hook) does not
    hold them. Without it, the page froze for the seconds an experiment start takes."""
    import json
    import threading
    from pathlib import Path

    from brakebench.control.loop.requests import Arm
    from brakebench.runtime.bench.config import TestHooks

    doc = json.loads((Path(__file__).resolve().parents[2] / "examples" /
                      "wall_following.json").read_text())
    doc["hand"]["segments"][2]["duration_s"] = 0.1
    with BenchClient.spawn(rig="emulator", emulator_mode="lockstep", realtime=False,
                           data_dir=tmp_path, test_hooks=TestHooks(link_delay_s=4)) as c:
        import time

        t_end = time.monotonic() + 60
        while not c.status()["rig"]["link_ok"]:  # the first link, delayed too
            assert time.monotonic() < t_end, "no link to the first emulator"
            time.sleep(0.05)
        pid0 = c.status()["rig"]["emulator_pid"]
        result: list = []
        starter = threading.Thread(
            target=lambda: result.append(c.start_experiment("held-start", doc) or "started"))
        starter.start()
        # the experiment's emulator is up (its pid in the status) while the start still waits
        # for its delayed link: answered on the read channel during the start
        while c.status()["rig"]["emulator_pid"] == pid0:
            assert starter.is_alive(), f"the start ended before a status showed it: {result}"
            time.sleep(0.01)
        assert starter.is_alive(), "the status waited for the start"
        assert isinstance(c.telemetry(0), list) and "rate_hz" in c.timing()
        assert starter.is_alive()
        with pytest.raises(BenchError, match="read channel serves only"):
            c._rconn.send(Arm())
            kind, payload = c._rconn.recv()
            raise BenchError(payload)
        starter.join(60)
        assert result == ["started"]
        assert c.wait_experiment(60)["status"] == "completed"
