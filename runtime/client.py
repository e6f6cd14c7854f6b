"""``BenchClient``: the only way the service and the CLI talk to the bench process.

    client = BenchClient.spawn(rig="emulator", design="after", emulator_mode="lockstep",
                               data_dir="data")
    client.start_experiment("wf-1", json.load(open("examples/wall_following.json")))
    summary = client.wait_experiment(timeout_s=60)
    client.close()

The bench process (``python -m brakebench.runtime.benchproc``) runs the device, the loop thread
and the log writer; this object holds one authenticated ``multiprocessing.connection`` channel to it
(127.0.0.1, port chosen by the OS) and is safe to share between threads (calls are
serialised). Errors: ``ValueError`` for bad input (the message starts with the field name),
:class:`BenchError` when the state does not allow a request or the process is gone.

The contract (``docs/control.md``, "The bench process") is kept stable; additions are marked.
"""

from __future__ import annotations

import json
import math
import os
import queue
import secrets
import signal
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Client
from pathlib import Path
from typing import Any

from brakebench.control.loop.requests import Arm, Disarm, EStop, Reset, SetController, Stop
from brakebench.control.model.enums import EMULATOR_MODES, PRIORITIES
from brakebench.control.model.limits import CONTROL_RATE_RANGE_HZ

from brakebench.realtime.cpus import home_cpus, keep_off_rt_cpus

from .bench.config import BenchConfig, TestHooks, check_profile_rig, layout_of, validate_rig
from .bench.requests import (
    Close,
    ExperimentSummary,
    LogFiles,
    SetSceneDocs,
    SetShapeDocs,
    SetWallDocs,
    StartExperiment,
    Status,
    Telemetry,
    Timing,
)


class BenchError(RuntimeError):
    """The bench refused a request (state, latched fault) or its process is gone."""


class BenchClient:
    #: reads have their own channel: they do not wait behind a command (the service's gateway
    #: sends them beside one)
    concurrent_reads = True

    def __init__(self, proc: subprocess.Popen, address: tuple[str, int], authkey: bytes,
                 info: dict[str, Any]):
        self._proc = proc
        self._lock = threading.RLock()
        self._conn = Client(tuple(address), authkey=authkey)
        # the read channel: status, telemetry and the other reads go on a second connection,
        # so a command that takes seconds (a start that starts an emulator) does not hold them
        self._rlock = threading.Lock()
        self._rconn = Client(tuple(address), authkey=authkey)
        self.info = info
        self._closed = False

    @classmethod
    def spawn(cls, *, rig: str = "emulator", design: str | dict = "after",
              profile: str | None = None, emulator_mode: str = "realtime",
              data_dir: str | Path, rate_hz: float = 1000.0, controller: str = "coercive",
              realtime: bool = True, start_timeout_s: float = 30.0,
              emulator_options: dict | None = None,
              emulator_priority: str = "normal", scene: dict | None = None,
              keep_awake: bool = False, velocity_filter: str | None = None,
              idle_rate_hz: float | None = None,
              cycle_engine: str = "auto", spin_quantile: float | None = None,
              keep_off: bool = True, knob_sources: dict | None = None,
              test_hooks: TestHooks | None = None) -> BenchClient:
        """Start the bench process (and, for ``rig="emulator"``, its emulator process).

        ``controller``, ``realtime`` (ask for SCHED_FIFO/cpu_dma_latency) and
        ``emulator_options`` (extra keyword arguments of
        ``brakebench.emulator.server.spawn_emulator_process``, e.g. ``{"plant_step_s": 0.001}``)
        are additions to the contract with defaults, as is ``emulator_priority`` (a realtime
        emulator's scheduling: ``normal``, ``high`` = nice -10, ``fifo`` = SCHED_FIFO 40 within a
        CPU budget; see ``brakebench.realtime.scheduling``). ``rig="fake"`` is a motionless
        stand-in rig. ``scene`` (an experiment document) starts the emulator with that
        experiment's hand script; in lockstep its plant stays frozen while the bench is idle,
        so ``start_experiment`` with the same document needs no emulator restart.
        ``velocity_filter`` (``diff``, ``window:N``, ``lowpass:HZ``) is the loop's velocity
        estimator (default ``lowpass:150``); an experiment's own ``velocity_filter`` wins for
        its run. ``keep_awake`` (realtime only) keeps every CPU from halting with a SCHED_IDLE
        busy loop per CPU for the bench's lifetime (``brakebench.realtime.keepawake``; off by
        default). ``idle_rate_hz`` is the loop's rate while idle or faulted (None: the loop's
        default, ``LoopConfig.idle_rate_hz``). ``cycle_engine`` (``auto``, ``python``,
        ``compiled``) is the loop's ``LoopConfig.cycle_engine``, ``spin_quantile`` its
        ``LoopConfig.spin_quantile`` (None: the default). ``keep_off``: once the bench is up,
        move every thread of this process off the CPU of its loop and of any other bench's
        (``brakebench.realtime.cpus``); the bench itself may use every CPU this process
        started with. ``test_hooks`` (:class:`TestHooks`) are for tests only: a slow host.
        """
        validate_rig(rig)
        if emulator_priority not in PRIORITIES:
            raise ValueError(f"emulator_priority: must be normal, high or fifo, "
                             f"got {emulator_priority!r}")
        if emulator_mode not in EMULATOR_MODES:
            raise ValueError(f"emulator_mode: must be one of {list(EMULATOR_MODES)}, "
                             f"got {emulator_mode!r}")
        lo, hi = CONTROL_RATE_RANGE_HZ
        if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float) or not (
                lo <= rate_hz <= hi):
            raise ValueError(f"rate_hz: must be in [{lo:g}, {hi:g}] Hz, got {rate_hz!r}")
        if idle_rate_hz is not None or spin_quantile is not None:
            from brakebench.control.loop import LoopConfig

            LoopConfig(rate_hz=float(rate_hz),  # validates
                       **({"idle_rate_hz": idle_rate_hz} if idle_rate_hz is not None else {}),
                       **({"spin_quantile": spin_quantile} if spin_quantile is not None else {}))
        from brakebench.control.cycle import resolve_cycle_engine

        resolve_cycle_engine(cycle_engine, emulator_mode)  # validates
        # fail early, in the caller's process, on a bad design or profile
        from brakebench.control.design import design_from_dict, load_design
        from brakebench.device.profile import load_profile

        d = design_from_dict(design) if isinstance(design, dict) else load_design(design)
        prof = load_profile(profile, d.limits)
        check_profile_rig(rig, layout_of(prof) is not None, prof.name)
        if velocity_filter is not None:
            from brakebench.control.estimator import parse_velocity_filter

            velocity_filter = parse_velocity_filter(velocity_filter).spec
        if isinstance(start_timeout_s, bool) or not isinstance(start_timeout_s, int | float) \
                or not (math.isfinite(start_timeout_s) and start_timeout_s > 0):
            raise ValueError(f"start_timeout_s: must be a number > 0 s, got {start_timeout_s!r}")
        authkey = secrets.token_bytes(16)
        cfg = BenchConfig(
            rig=rig, design=design, profile=profile, emulator_mode=emulator_mode,
            data_dir=str(Path(data_dir).resolve()), rate_hz=float(rate_hz),
            controller=controller, realtime=bool(realtime), authkey=authkey.hex(),
            emulator_options=dict(emulator_options or {}),
            emulator_priority=emulator_priority, scene=scene, keep_awake=bool(keep_awake),
            velocity_filter=velocity_filter, idle_rate_hz=idle_rate_hz,
            cycle_engine=cycle_engine, spin_quantile=spin_quantile, cpus=sorted(home_cpus()),
            knob_sources=dict(knob_sources or {}), ready_timeout_s=float(start_timeout_s),
            test_hooks=test_hooks or TestHooks())
        proc = subprocess.Popen([sys.executable, "-m", "brakebench.runtime.benchproc"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(cfg.to_json() + "\n")
        proc.stdin.flush()
        line, timed_out = _readline_with_timeout(proc, start_timeout_s)
        if not line:
            if timed_out:
                proc.kill()
                proc.wait()
                _close_pipes(proc)
                raise BenchError(f"timed out after {start_timeout_s:g} s waiting for the bench "
                                 "process to start (raise the start timeout on a slow host)")
            rc = proc.wait()
            _close_pipes(proc)
            raise BenchError(f"the bench process did not start (exit code {rc})")
        msg = json.loads(line)
        if "error" in msg:
            proc.wait(5)
            raise BenchError(f"the bench process failed to start: {msg['error']}")
        # this process (the service, a CLI command, a notebook) keeps off the loop's CPU, and
        # off any other bench's (brakebench/realtime/cpus.py: on a kernel without full
        # preemption a process in a system call there delays the loop's wake-up)
        if keep_off:
            keep_off_rt_cpus(msg.get("rt_cpu"), all_threads=True)
        return cls(proc, tuple(msg["address"]), authkey, {"pid": msg["pid"], **cfg.public()})

    # ------------------------------------------------------------------ channel
    def _call(self, request: Any) -> Any:
        """A command (a request of :mod:`brakebench.runtime.bench.requests`) on the owner's
        channel."""
        return self._ask(self._conn, self._lock, request)

    def _read(self, request: Any) -> Any:
        """A read (:class:`Status`, :class:`Telemetry`, …) on the read channel."""
        return self._ask(self._rconn, self._rlock, request)

    def _ask(self, conn: Any, lock: Any, request: Any) -> Any:
        with lock:
            if self._closed:
                raise BenchError("the bench client is closed")
            try:
                conn.send(request)
                kind, payload = conn.recv()
            except (EOFError, OSError, BrokenPipeError) as exc:
                raise BenchError(f"the bench process is gone ({type(exc).__name__})") from None
        if kind == "ok":
            return payload
        if kind == "value_error":
            raise ValueError(payload)
        raise BenchError(payload)

    @property
    def pid(self) -> int:
        return self._proc.pid

    def alive(self) -> bool:
        return self._proc.poll() is None

    # ------------------------------------------------------------------ the contract
    def status(self) -> dict:
        return self._read(Status())

    def arm(self) -> None:
        self._call(Arm())

    def disarm(self) -> None:
        self._call(Disarm())

    def reset_fault(self) -> None:
        self._call(Reset())

    def estop(self) -> None:
        """Release the brakes at once, from any state, even while another call is in progress.

        The request goes out of band (SIGUSR1 to the bench process, see
        ``brakebench.runtime.benchproc``); when the channel is free it is also confirmed in band,
        returning once the loop latched it.
        """
        if self._closed or self._proc.poll() is not None:
            raise BenchError("the bench process is gone")
        os.kill(self._proc.pid, signal.SIGUSR1)
        if self._lock.acquire(blocking=False):
            try:
                self._call(EStop())
            finally:
                self._lock.release()

    def set_walls(self, walls: list[dict]) -> None:
        self._call(SetWallDocs(list(walls)))

    def set_scene(self, walls: list[dict], shapes: list[dict]) -> None:
        """Walls and shapes at once: the scene is replaced whole (at most 16 in all)."""
        self._call(SetSceneDocs(list(walls), list(shapes)))

    def set_shapes(self, shapes: list[dict]) -> None:
        """Circles, polygons and guides of the live scene (the experiment document's form)."""
        self._call(SetShapeDocs(list(shapes)))

    def start_experiment(self, experiment_id: str, doc: dict) -> None:
        self._call(StartExperiment(experiment_id, doc))

    def stop_experiment(self) -> None:
        self._call(Stop())

    def wait_experiment(self, timeout_s: float) -> dict | None:
        """The summary of the most recently started experiment once it has ended (its log
        files written), or None if that does not happen within ``timeout_s``."""
        t_end = time.monotonic() + max(0.0, timeout_s)
        while True:
            s = self._read(ExperimentSummary())
            if s is not None or time.monotonic() >= t_end:
                return s
            time.sleep(0.02)

    def run_to_end(self, experiment_id: str, doc: dict, duration_s: float,
                   what: str = "the experiment") -> dict:
        """Start ``doc`` and wait for its summary (lockstep runs as fast as the CPU allows:
        generously, for a shared machine); past that, stop it and return what it says."""
        self.start_experiment(experiment_id, doc)
        summary = self.wait_experiment(timeout_s=max(60.0, 30.0 * duration_s))
        if summary is None:
            self.stop_experiment()
            summary = self.wait_experiment(timeout_s=30.0) or {
                "status": "cancelled", "reason": f"timed out waiting for {what}"}
        return summary

    def telemetry(self, since_seq: int) -> list[dict]:
        return self._read(Telemetry(int(since_seq)))

    def log_files(self, experiment_id: str) -> dict:
        return self._read(LogFiles(experiment_id))

    # additions (not in the original contract)
    def timing(self, window: int | None = None) -> dict:
        """Timing statistics of the loop over its last ``window`` cycles (all kept cycles by
        default, up to 2**17) — ``brakebench timing``."""
        return self._read(Timing(window))

    def set_controller(self, name: str) -> None:
        """Controller used while armed (an experiment sets its own)."""
        self._call(SetController(name))

    def close(self) -> None:
        """Brakes released, logs closed, child processes gone. Idempotent."""
        with self._lock:
            if self._closed:
                return
            try:
                self._conn.send(Close())
                self._conn.recv()
            except (EOFError, OSError):
                pass
            self._closed = True
            for conn in (self._conn, self._rconn):
                try:
                    conn.close()
                except OSError:
                    pass
        try:
            self._proc.wait(15)
        except subprocess.TimeoutExpired:
            self._proc.terminate()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for f in (self._proc.stdin, self._proc.stdout):
            if f is not None:
                f.close()

    def __enter__(self) -> BenchClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: how long one compile the bench reports may take before the start wait gives up anyway
COMPILE_WAIT_S = 900.0


def _readline_with_timeout(proc: subprocess.Popen, timeout_s: float) -> tuple[str, bool]:
    """The process's first stdout line other than a compile note, and whether the wait timed
    out (line "" then).

    The bench reports a compile (numba's cache missed: ``brakebench.jit``) as
    ``{"note": …, "compiling": true}`` before its address line, and its end as ``"compiling":
    false``: the ``timeout_s`` does not run while a compile does (up to
    :data:`COMPILE_WAIT_S`), and starts afresh after it. On a timeout the reader thread is
    still blocked in readline: the caller kills the process, which ends that read with EOF,
    and :func:`_close_pipes` joins the thread.
    """
    lines: queue.Queue[str] = queue.Queue()

    def reader() -> None:
        assert proc.stdout is not None
        while True:
            line = proc.stdout.readline()
            lines.put(line)
            if _note(line) is None:
                return  # the address line, an error or EOF: the pipe is read no further

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    proc._brakebench_reader = t  # type: ignore[attr-defined]  # joined by _close_pipes
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            return "", True
        compiling = _note(line)
        if compiling is None:
            return line, False
        deadline = time.monotonic() + (COMPILE_WAIT_S if compiling else timeout_s)


def _note(line: str) -> bool | None:
    """A compile note's ``compiling`` flag, or None for any other line."""
    if not line.startswith('{"note"'):
        return None
    try:
        return bool(json.loads(line).get("compiling"))
    except (ValueError, AttributeError):
        return None


def _close_pipes(proc: subprocess.Popen) -> None:
    """Close a dead process's pipes once the reader thread has seen their end."""
    t = getattr(proc, "_brakebench_reader", None)
    if t is not None:
        t.join(5)
    for f in (proc.stdin, proc.stdout):
        if f is not None:
            try:
                f.close()
            except OSError:
                pass
