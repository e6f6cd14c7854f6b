"""A stand-in for ``brakebench.runtime.client.BenchClient`` for the service's unit tests only.

It implements the bench-process contract in memory: the state machine (idle → armed →
running → armed, faulted on e-stop while running), ~100 Hz decimated telemetry while a thread
"runs" the experiment, an Arrow IPC stream log and Parquet/CSV at completion. The service's
integration tests use the real client (see ``test_service_real.py``).
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from brakebench.control.design import load_design
from brakebench.control.kinematics import inverse_kinematics

try:
    from brakebench.runtime.client import BenchError
except ImportError:  # the real client is not there yet
    from brakebench.service.bench import BenchRefused as BenchError

DESIGN = load_design("after")
FRAME_S = 0.01  #: simulated time per frame and log row (the bench's ~100 Hz telemetry)


class FakeBench:
    def __init__(self, data_dir: Path, speed: float = 1.0):
        self.data_dir = Path(data_dir)
        self.speed = speed  # simulated seconds per wall second
        self.state = "idle"
        self.fault: str | None = None
        self.walls: list[dict] = []
        self.shapes: list[dict] = []
        self.frames: list[dict] = []
        self.seq = 0
        self.summaries: dict[str, dict] = {}
        self.pending: dict | None = None
        self.exp: dict | None = None
        self.calls: list[str] = []
        self.closed = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    # -- contract ------------------------------------------------------------------------------
    def status(self) -> dict:
        exp = None
        if self.exp is not None:
            exp = {"id": self.exp["id"], "progress": self.exp["progress"], "t_s": self.exp["t_s"]}
        return {"state": self.state, "fault": self.fault,
                "rig": {"kind": "fake", "connected": True},
                "loop": {"achieved_hz": 1000.0, "lateness_us": {"p50": 10, "p99": 50, "p999": 90},
                         "overruns": 0, "cycles": self.seq * 10},
                "experiment": exp, "walls": self.walls, "shapes": self.shapes,
                "realtime": {}}

    def arm(self) -> None:
        self.calls.append("arm")
        if self.state == "faulted":
            raise BenchError("cannot arm while faulted; reset the fault first")
        if self.state == "idle":
            self.state = "armed"

    def disarm(self) -> None:
        self.calls.append("disarm")
        if self.state == "running":
            raise BenchError("cannot disarm while running; stop the experiment first")
        if self.state == "armed":
            self.state = "idle"

    def reset_fault(self) -> None:
        self.calls.append("reset_fault")
        if self.state == "faulted":
            self.state, self.fault = "idle", None

    def estop(self) -> None:
        self.calls.append("estop")
        self._end("faulted", "e-stop")
        self.state, self.fault = "faulted", "e-stop"

    def set_walls(self, walls: list[dict]) -> None:
        self.calls.append("set_walls")
        for w in walls:
            if not math.isfinite(w["stiffness_n_per_m"]):
                raise ValueError("walls[0].stiffness_n_per_m: must be finite")
        self.walls = [dict(w) for w in walls]

    def set_scene(self, walls: list[dict], shapes: list[dict]) -> None:
        self.set_walls(walls)
        self.calls.append("set_scene")
        from brakebench.control.experiment import parse_shapes

        parse_shapes(shapes, len(walls))  # the bench process's checks
        self.shapes = [dict(s) for s in shapes]

    def start_experiment(self, experiment_id: str, doc: dict) -> None:
        self.calls.append("start_experiment")
        if self.state not in ("idle", "armed"):
            raise BenchError(f"start_experiment: not allowed in state {self.state}")
        if (self.data_dir / "logs" / experiment_id).exists():
            raise ValueError(f"experiment_id: {experiment_id!r} already has a log")
        self.state = "running"
        self.exp = {"id": experiment_id, "doc": doc, "progress": 0.0, "t_s": 0.0, "rows": []}
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop_experiment(self) -> None:
        self.calls.append("stop_experiment")
        self._stop.set()

    def wait_experiment(self, timeout_s: float) -> dict | None:
        t_end = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if self.pending is not None:
                    s, self.pending = self.pending, None
                    return s
            if time.monotonic() >= t_end:
                return None
            time.sleep(0.005)

    def telemetry(self, since_seq: int) -> list[dict]:
        with self._lock:
            return [f for f in self.frames[-500:] if f["seq"] > since_seq]

    def log_files(self, experiment_id: str) -> dict:
        d = self.data_dir / "logs" / experiment_id
        return {"arrow": str(d / "telemetry.arrows"), "parquet": str(d / "telemetry.parquet"),
                "csv": str(d / "telemetry.csv"), "meta": str(d / "meta.json")}

    def close(self) -> None:
        self.calls.append("close")
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        self.state = "idle"
        self.closed = True

    # -- the "loop" ----------------------------------------------------------------------------
    def _run(self) -> None:
        exp = self.exp
        dur = float(exp["doc"].get("duration_s", 1.0))
        d = self.data_dir / "logs" / exp["id"]
        d.mkdir(parents=True)
        schema = pa.schema([("t_s", pa.float64()), ("x_m", pa.float64()), ("y_m", pa.float64()),
                            ("gamma_deg", pa.float64())])
        sink = pa.OSFile(str(d / "telemetry.arrows"), "wb")
        writer = pa.ipc.new_stream(sink, schema)
        status, reason = "completed", "duration reached"
        # Simulated time advances by one frame per step, whatever the host's load: a run of
        # duration_s always makes duration_s / FRAME_S rows and frames (a busy host only makes
        # it take longer in wall time). ``speed`` paces the steps, it does not size them.
        step = 0
        while True:
            t = step * FRAME_S
            step += 1
            if self._stop.is_set():
                status, reason = "stopped", "stop requested"
                break
            if t >= dur:
                break
            p = (0.3 + 0.02 * math.sin(t), 0.1 - 0.05 * t)
            frame = {"seq": self.seq, "t_s": t, "p_m": list(p),
                     "theta_rad": inverse_kinematics(DESIGN, np.array([p])).theta[0].tolist(),
                     "F_h": [5.0, -1.0], "F_d": [-3.0, 0.0],
                     "F_disp": [-2.5, 0.3], "gamma_deg": 10.0 * math.sin(3 * t),
                     "active": "R1+", "pfc": False, "state": "running"}
            with self._lock:
                self.seq += 1
                self.frames.append(frame)
                del self.frames[:-2000]
            writer.write_batch(pa.record_batch(
                [[t], [p[0]], [p[1]], [frame["gamma_deg"]]], schema=schema))
            exp["t_s"], exp["progress"] = t, min(1.0, t / dur) if dur else 1.0
            self._stop.wait(FRAME_S / self.speed)
        writer.close()
        sink.close()
        if self.state == "faulted":
            return
        table = pa.ipc.open_stream(pa.OSFile(str(d / "telemetry.arrows"))).read_all()
        pq.write_table(table, d / "telemetry.parquet")  # as the bench: the Parquet alone
        (d / "telemetry.arrows").unlink()
        (d / "meta.json").write_text(json.dumps({"document": exp["doc"]}))
        self._end(status, reason)
        self.state = "armed"

    def _end(self, status: str, reason: str) -> None:
        with self._lock:
            if self.exp is None:
                return
            exp, self.exp = self.exp, None
            self._stop.set()
            self.pending = {"status": status, "reason": reason, "started_at": 0.0, "ended_at": 0.0,
                            "duration_s": exp["t_s"], "max_gamma_deg": 10.0, "stuck_s": 0.0,
                            "max_penetration_m": 0.0, "distance_along_wall_m": 0.0,
                            "achieved_rate_hz": 1000.0, "overruns": 0,
                            "log_path": str(self.data_dir / "logs" / exp["id"])}
