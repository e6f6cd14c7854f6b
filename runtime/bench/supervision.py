"""The bench process's emulator child and its supervision.

*The child* (:class:`EmulatorChild`): one ``python -m brakebench.emulator`` per scene.

The emulated hand script is part of the plant, so an experiment that brings its own ``hand``
gets a fresh emulator started with that document as its script (written under
``data_dir/emulator/``). The child is started through the emulator's command line
(``python -m brakebench.emulator … --port 0 --ready-json``, which first prints one
:class:`brakebench.emulator.ready.EmulatorReady` line, kept in ``ready``: where it listens, the
plant engine it runs; with the options ``profile`` and ``free_ports`` it serves that profile's
devices, and the line says where each listens, kept in ``devices``) with
``PR_SET_PDEATHSIG``, so it dies with the bench process even if that is killed outright
(:func:`brakebench.realtime.process.ordinary_child`).

*Supervision* (:func:`supervise`): an emulator process that died is restarted, with bounds.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from brakebench.emulator.process import KEY_ENV
from brakebench.emulator.ready import EmulatorReady

from brakebench.realtime.process import make_ordinary, ordinary_child

from .numerics import lockstep_period_us

_counter = itertools.count()


#: the emulator's stderr lines that :meth:`EmulatorChild.start` passes on (its compile
#: notices: brakebench.jit.compile_notice)
NOTE_PREFIX = "brakebench emulator: compil"


def _banner(proc: subprocess.Popen, log_path: Path, on_note) -> str:
    """The child's first stdout line (its ready line, or "" if it died). Meanwhile, its
    compile notices (stderr, in its log) go to ``on_note`` as they come: a first start on a
    cold numba cache compiles the plant for seconds before it listens."""
    if on_note is None:
        return proc.stdout.readline()
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.append(proc.stdout.readline()), daemon=True)
    reader.start()
    seen = 0
    while True:
        reader.join(0.1)
        try:
            text = log_path.read_text(errors="replace")
        except OSError:
            text = ""
        done = not reader.is_alive()
        lines = text.splitlines(keepends=True)
        complete = [ln for ln in lines if ln.endswith("\n")]  # a line being written: later
        for ln in complete[seen:]:
            if ln.startswith(NOTE_PREFIX):
                on_note(ln[len("brakebench emulator: "):].strip())
        seen = len(complete)
        if done:
            return out[0] if out else ""


class EmulatorChild:
    """The bench's emulator process (:meth:`start`); :meth:`stop` ends it."""

    def __init__(self, proc: subprocess.Popen, ready: EmulatorReady):
        self.proc = proc
        self.ready = ready  #: what the emulator said of itself once it listened
        self.host = ready.host
        self.port = ready.port
        self.pid = proc.pid
        self.banner = ready.banner()  #: that, in words
        #: serving a profile (option ``profile``): {device name: (host, port)} it bound
        self.devices: dict[str, tuple[str, int]] = dict(ready.devices)

    @classmethod
    def start(cls, design: str | dict, scene_doc: dict | None, mode: str, rate_hz: float,
              data_dir: Path, options: dict | None = None,
              master_key: str | None = None, *,
              on_note: Callable[[str], None] | None = None) -> EmulatorChild:
        """``master_key`` (16 hex digits): the emulator takes commands only from connections
        that present it (``brakebench.emulator.modbus_tcp``); it goes to the child in its
        environment, which only its own user can read, not on its command line.
        ``on_note``: called with each compile notice the child prints before it listens."""
        d = Path(data_dir) / "emulator"
        d.mkdir(parents=True, exist_ok=True)
        n = next(_counter)
        if isinstance(design, dict):
            p = d / f"design-{n}.json"
            p.write_text(json.dumps(design))
            design = str(p)
        cmd = [sys.executable, "-m", "brakebench.emulator", "--host", "127.0.0.1", "--port", "0",
               "--design", str(design), "--mode", mode,
               "--lockstep-period-us", str(lockstep_period_us(rate_hz)), "--ready-json"]
        if scene_doc is not None:
            p = d / f"scene-{n}.json"
            p.write_text(json.dumps(scene_doc))
            cmd += ["--script", str(p)]
        for key, val in (options or {}).items():
            if val is None or val is False:
                continue
            flag = f"--{key.replace('_', '-')}"
            cmd += [flag] if val is True else [flag, str(val)]  # True: a switch
        log = open(d / f"emulator-{n}.log", "w")  # noqa: SIM115 - closed with the process
        # Its own session: a signal to the bench's process group (a terminal's Ctrl-C, a
        # `kill -- -PGID` of `serve`) is the bench's to handle, which stops the emulator
        # itself; the emulator ending first would look like a crash to the supervisor. It
        # still ends with the bench (PR_SET_PDEATHSIG, below).
        env = {k: v for k, v in os.environ.items() if k != KEY_ENV}
        if master_key is not None:
            env[KEY_ENV] = master_key
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True,
                                preexec_fn=ordinary_child, start_new_session=True, env=env)
        log.close()
        assert proc.stdout is not None
        line = _banner(proc, d / f"emulator-{n}.log", on_note)
        try:
            ready = EmulatorReady.from_line(line)
        except ValueError as exc:
            proc.kill()
            proc.wait(5)
            err = (d / f"emulator-{n}.log").read_text().strip().splitlines()
            why = exc if line.strip() else (err[-1] if err else "?")
            raise OSError(f"emulator did not start: {why}") from None
        return cls(proc, ready)

    def stop(self) -> None:
        p = self.proc
        if p.poll() is None:
            # Its shutdown (interpreter teardown: tens to hundreds of ms of CPU) must not run
            # at SCHED_FIFO 40 on the loop's CPU, where the emulator that replaces it answers
            # the loop: an ordinary process, on any CPU, from now on.
            make_ordinary(p.pid)
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        if p.stdout is not None:
            p.stdout.close()


#: emulator supervision: poll interval, failed restarts in a row before giving up, first
#: back-off (doubled per failure)
SUPERVISE_POLL_S = 0.1
SUPERVISE_RETRIES = 5
SUPERVISE_BACKOFF_S = 0.25


class Supervised(Protocol):
    """What :func:`supervise` uses of the bench (:class:`brakebench.runtime.bench.bench.Bench`)."""

    emulator: EmulatorChild | None
    closing: threading.Event
    rig_lock: Any
    scene_doc: dict | None
    supervisor: dict

    def note(self, text: str) -> None: ...
    def wait_released(self, timeout_s: float = 5.0) -> None: ...
    def swap_rig_locked(self, scene_doc: dict | None) -> None: ...


def supervise(bench: Supervised) -> None:
    """Restart an emulator process that died (``kill -9``, a crash); runs in its own thread
    until the bench closes. The loop has already lost its link (a fault when the brakes could
    be on; the emulator's currents died with it); a new emulator with the same scene is started
    and handed to the loop, so a fault reset can clear. Bounded: at most
    :data:`SUPERVISE_RETRIES` failed restarts in a row, with a doubling back-off; an emulator
    that stayed up a minute resets the count."""
    failures = 0
    up_since = time.monotonic()
    while not bench.closing.wait(SUPERVISE_POLL_S):
        emu = bench.emulator
        if emu is None or emu.proc.poll() is None:
            if failures and time.monotonic() - up_since > 60.0:
                failures = 0
            continue
        code = emu.proc.returncode
        if emu is not bench.emulator:  # a retired one (a scene swap stopped it): not a death
            continue
        if failures >= SUPERVISE_RETRIES:
            if not bench.supervisor["gave_up"]:
                bench.supervisor["gave_up"] = True
                bench.note(f"emulator process exited (code {code}); gave up after "
                           f"{failures} failed restarts: restart the bench")
            continue
        wait = SUPERVISE_BACKOFF_S * 2 ** failures
        bench.note(f"emulator process exited (code {code}); restarting in {wait:g} s "
                   f"(attempt {failures + 1} of {SUPERVISE_RETRIES})")
        if bench.closing.wait(wait):
            return
        try:
            bench.wait_released()
            with bench.rig_lock:
                if bench.emulator is not emu:
                    continue  # replaced meanwhile (a new scene)
                bench.swap_rig_locked(bench.scene_doc)
        except Exception as exc:  # noqa: BLE001 - count it and back off
            failures += 1
            bench.note(f"emulator restart failed: {type(exc).__name__}: {exc}")
            continue
        failures = 0
        up_since = time.monotonic()
        bench.supervisor["emulator_restarts"] += 1
        bench.note(f"emulator restarted (pid {bench.emulator.pid}); "
                   "reset the fault to continue")
