"""The emulator as a Modbus TCP server, in-thread for tests or as its own process.

Use from tests and other layers::

    from brakebench.emulator.server import run_emulator_in_thread, spawn_emulator_process

    with run_emulator_in_thread(design="after", mode="lockstep", script="exp.json") as emu:
        emu.port                         # bound on 127.0.0.1, port chosen by the OS (port=0)
        emu.inject(estop=True)           # faults at run time (see EmulatedRig.inject)
        emu.call(lambda rig: rig.state)  # run a function on the emulator's thread, get result
    # stopped on exit (or emu.stop())

    with spawn_emulator_process(mode="realtime") as emu:   # a separate Python process
        emu.port; emu.inject(amplifier_fault=True)         # injection over Modbus (test unit)

Keyword arguments of both (all optional): ``design`` (built-in name, path or Design),
``mode`` ("realtime" | "lockstep"), ``fidelity`` ("kinematic" | "rigid" | dict | Fidelity;
default from the script's scene), ``script`` (path, dict, Scene or HandScript), ``seed``,
``plant_step_s``, ``lockstep_period_us`` (1000), ``watchdog_timeout_ms`` (50),
``lockstep_watchdog`` (False), ``integrator`` ("implicit" | "karnopp"), ``host``, ``port``,
``test_unit`` (False: the fault-injection unit 100 answers exception 0B over Modbus;
``inject`` in-thread works either way), ``master_key`` (16 hex digits: only connections that
write it command the rig; a child process gets it in its environment, ``BRAKEBENCH_RIG_KEY``,
not on its command line), ``max_connections`` (64), ``idle_timeout_s`` (30: strangers idle
that long are closed).
In-thread only: ``regmap`` (default DEFAULT_MAP; SPLIT_MAP serves units 1-3).

Realtime mode needs its own process to keep up (a plant sharing the GIL with a busy client
falls behind): use
``spawn_emulator_process`` for loop-timing work, ``run_emulator_in_thread`` for lockstep tests.
The register map and its semantics are in :mod:`brakebench.device.registers` /
``docs/registers.md``.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import importlib.util
import math
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from brakebench.control.design import Design, load_design
from brakebench.control.experiment import Fidelity, HandScript, check_fidelity, parse_fidelity
from brakebench.device import registers as R

from .modbus_tcp import (  # noqa: F401 - Arbiter: re-exported
    Arbiter,
    Fairness,
    ModbusServerProtocol,
    is_uvloop,
    key_words,
    timer_delay_s,
)
from .plant import INTEGRATORS, PlantConfig
from .priority import PRIORITIES, Scheduling
from .rig import MODES, EmulatedRig, RigOptions
from .scene import Scene, load_scene, scene_from_dict

PLANT_ENGINES = ("auto", "python", "compiled")
#: the environment variable that carries the master key to an emulator process (and to a
#: bench whose rig is ``modbus://``): not the command line, which every local user can read
KEY_ENV = "BRAKEBENCH_RIG_KEY"
#: the asyncio event loop the server runs on: auto (uvloop where installed), uvloop, asyncio
EVENT_LOOPS = ("auto", "uvloop", "asyncio")


def _scene(script: Any) -> Scene:
    if script is None:
        return Scene()
    if isinstance(script, Scene):
        return script
    if isinstance(script, HandScript):
        return Scene(hand=script, fidelity=Fidelity(level="kinematic"))
    if isinstance(script, dict):
        return scene_from_dict(script)
    return load_scene(script)


def build_rig(
    design: str | Path | Design | None = None,
    mode: str = "lockstep",
    fidelity: Any = None,
    script: Any = None,
    seed: int | None = None,
    plant_step_s: float | None = None,
    lockstep_period_us: int = 1000,
    watchdog_timeout_ms: int = 50,
    lockstep_watchdog: bool = False,
    integrator: str = "implicit",
    regmap: R.RegisterMap = R.DEFAULT_MAP,
    now_s: float | None = None,
    plant_engine: str = "auto",
    test_unit: bool = False,
) -> EmulatedRig:
    scene = _scene(script)
    if design is None:
        design = scene.design if scene.design is not None else "after"
    if isinstance(design, dict):
        from brakebench.control.design import design_from_dict

        design = design_from_dict(design)
    if not isinstance(design, Design):
        design = load_design(str(design))
    fid = (
        scene.fidelity
        if fidelity is None
        else (fidelity if isinstance(fidelity, Fidelity) else parse_fidelity(fidelity))
    )
    # an override may not drop below what the scene needs
    check_fidelity(fid, scene.walls + scene.shapes)
    if seed is not None:
        scene = Scene(scene.hand, fid, scene.walls, seed, scene.design, scene.control_rate_hz,
                      scene.shapes)
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator: must be one of {list(INTEGRATORS)}, got {integrator!r}")
    engine = resolve_engine(plant_engine, mode, scene.hand is not None and fid.level == "rigid")
    opts = RigOptions(
        mode=mode,
        plant_step_s=plant_step_s,
        lockstep_period_us=lockstep_period_us,
        watchdog_timeout_ms=watchdog_timeout_ms,
        lockstep_watchdog=lockstep_watchdog,
        regmap=regmap,
        test_unit=test_unit,
    )
    return EmulatedRig(
        design,
        scene,
        opts,
        PlantConfig(fidelity=fid, integrator=integrator, engine=engine),
        now_s=time.monotonic() if now_s is None else now_s,
    )


def _has_numba() -> bool:
    return importlib.util.find_spec("numba") is not None


def resolve_engine(plant_engine: str, mode: str, moves: bool = True) -> str:
    """``auto``: the compiled step for a realtime plant that moves (rigid, with a hand) where
    numba is installed, else the Python step.

    Lockstep keeps the Python step: its logs are bit-identical on every machine, and the
    compiled step agrees with it only to rounding (:mod:`brakebench.emulator.jitplant`). A
    plant with no hand never leaves rest, where the Python step costs ~1 us (``rest_step``),
    so it does not pay for loading numba (about a second at start-up)."""
    if plant_engine not in PLANT_ENGINES:
        raise ValueError(f"plant_engine: must be one of {list(PLANT_ENGINES)}, "
                         f"got {plant_engine!r}")
    if plant_engine == "auto":
        plant_engine = ("compiled" if mode == "realtime" and moves and _has_numba()
                        else "python")
    elif plant_engine == "compiled" and not _has_numba():
        raise ValueError("plant_engine: 'compiled' needs numba, which is not installed")
    if plant_engine == "compiled":
        from brakebench.jit import compile_notice, stderr_say

        from . import jitplant  # imports numba: only here

        with compile_notice("the plant step", (jitplant.advance, jitplant.catch_up), 4,
                            stderr_say("emulator")):
            jitplant.warm_up()  # compiled (or loaded from numba's cache) before the first request
    return plant_engine


def resolve_event_loop(event_loop: str = "auto") -> str:
    """The event loop ``event_loop`` names: ``auto`` is uvloop where it is installed (on Linux
    and macOS it is a dependency), else asyncio's own selector loop."""
    if event_loop not in EVENT_LOOPS:
        raise ValueError(f"event_loop: must be one of {list(EVENT_LOOPS)}, got {event_loop!r}")
    if event_loop == "asyncio":
        return "asyncio"
    have = importlib.util.find_spec("uvloop") is not None
    if event_loop == "uvloop" and not have:
        raise ValueError("event_loop uvloop: uvloop is not installed (pip install uvloop)")
    return "uvloop" if have else "asyncio"


def new_event_loop(event_loop: str = "auto") -> asyncio.AbstractEventLoop:
    """The emulator's event loop (:func:`resolve_event_loop`).

    uvloop (libuv) serves a request for about a third of the CPU of asyncio's selector loop
    (``bench/bench_device_fc23.py`` prints both), and the emulator answers one request per
    control cycle. asyncio's loop uses the platform's default selector (epoll on Linux, no
    descriptor limit). Nothing in the emulator runs on a timer except the comms watchdog and
    injected reply delays: the plant is integrated on demand, when a request arrives."""
    if resolve_event_loop(event_loop) == "uvloop":
        import uvloop

        return uvloop.new_event_loop()
    return asyncio.SelectorEventLoop(selectors.DefaultSelector())


def event_loop_name(loop: asyncio.AbstractEventLoop) -> str:
    """``uvloop`` or ``asyncio``: the kind of a running loop."""
    return "uvloop" if is_uvloop(loop) else "asyncio"


class EmulatorServer:
    """A running server on an asyncio loop (create with :func:`start_server`).

    Nothing runs between requests but the comms watchdog: one timer, due when the watchdog
    would trip, that checks again when it fires (commands keep moving the due time) and lets
    the rig catch up to the trip when it is real, so the brakes release on time even when no
    client asks.
    """

    def __init__(self, rig: EmulatedRig, max_connections: int = 64, single_master: bool = True,
                 sched: Scheduling | None = None, master_key: str | bytes | None = None,
                 idle_timeout_s: float = 30.0):
        if not 2 <= max_connections <= 10000:
            raise ValueError(f"max_connections: must be in [2, 10000], got {max_connections}")
        if not (math.isfinite(idle_timeout_s) and 0.1 <= idle_timeout_s <= 86400):
            raise ValueError(f"idle_timeout_s: must be in [0.1, 86400] s, got {idle_timeout_s}")
        self.rig = rig
        self.max_connections = max_connections
        self.idle_timeout_s = idle_timeout_s
        self.arbiter = Arbiter(rig, single_master, master_key)
        self.fair = Fairness()
        self.sched = sched
        self.connections: set[ModbusServerProtocol] = set()
        self.server: asyncio.base_events.Server | None = None
        self._watchdog: asyncio.TimerHandle | None = None
        self._sweep: asyncio.TimerHandle | None = None
        self.idle_closed = 0  #: strangers closed for being idle
        self.host = ""
        self.port = 0

    def _sweep_idle(self) -> None:
        """Close the strangers idle past ``idle_timeout_s`` (a master is never closed)."""
        now = time.monotonic()
        for c in list(self.connections):
            if now - c.last_active > self.idle_timeout_s and not c._protected():
                c.closed_for = "idle"
                c.abort()
                self.idle_closed += 1
        self._sweep = asyncio.get_running_loop().call_later(
            min(1.0, self.idle_timeout_s / 4), self._sweep_idle)

    def _after_request(self) -> None:
        if self.rig.drop_requested:
            self.rig.drop_requested = False
            for c in list(self.connections):
                c.close()
        if self._watchdog is None:
            self._arm_watchdog()

    def _arm_watchdog(self) -> None:
        due = self.rig.amp.watchdog_due_s()  # on time.monotonic
        if math.isfinite(due):
            loop = asyncio.get_running_loop()
            self._watchdog = loop.call_later(
                timer_delay_s(loop, due + 1e-4 - time.monotonic()), self._watchdog_fire)

    def _watchdog_fire(self) -> None:
        self._watchdog = None
        now = time.monotonic()
        if now > self.rig.amp.watchdog_due_s():
            self.rig.tick(now)  # trips it; a realtime plant is integrated up to now
        self._arm_watchdog()

    async def start(self, host: str, port: int) -> None:
        loop = asyncio.get_running_loop()
        self.server = await loop.create_server(
            lambda: ModbusServerProtocol(
                self.rig, self.connections, time.monotonic, self._after_request,
                self.arbiter, self.max_connections,
                self.sched.charge if self.sched is not None and self.sched.priority == "fifo"
                else None,
                self.fair,
            ),
            host,
            port,
            reuse_address=True,
            backlog=128,
        )
        self.host, self.port = self.server.sockets[0].getsockname()[:2]
        self._sweep = loop.call_later(min(1.0, self.idle_timeout_s / 4), self._sweep_idle)

    async def close(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
        if self._sweep is not None:
            self._sweep.cancel()
        self.fair.close()
        for c in list(self.connections):
            c.close()
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()


async def start_server(rig: EmulatedRig, host: str = "127.0.0.1", port: int = 0,
                       max_connections: int = 64, single_master: bool = True,
                       sched: Scheduling | None = None, master_key: str | bytes | None = None,
                       idle_timeout_s: float = 30.0) -> EmulatorServer:
    srv = EmulatorServer(rig, max_connections, single_master, sched, master_key,
                         idle_timeout_s)
    await srv.start(host, port)
    return srv


class EmulatorHandle:
    """An emulator served from a daemon thread of this process."""

    def __init__(self, rig: EmulatedRig, host: str, port: int, event_loop: str = "auto",
                 **server_kw):
        self.rig = rig
        self._server_kw = server_kw
        self._loop = new_event_loop(event_loop)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._server: EmulatorServer | None = None
        self._thread = threading.Thread(
            target=self._run, args=(host, port), daemon=True, name="brakebench-emulator"
        )
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error
        self.host, self.port = self._server.host, self._server.port

    def _run(self, host: str, port: int) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._server = self._loop.run_until_complete(
                start_server(self.rig, host, port, **self._server_kw))
        except BaseException as exc:  # reported to the constructor
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()
        self._loop.run_until_complete(self._server.close())
        self._loop.close()

    def call(self, fn: Callable[[EmulatedRig], Any], timeout_s: float = 10.0) -> Any:
        """Run ``fn(rig)`` on the emulator thread and return its result."""

        async def _do():
            return fn(self.rig)

        return asyncio.run_coroutine_threadsafe(_do(), self._loop).result(timeout_s)

    def inject(self, **faults) -> None:
        self.call(lambda rig: rig.inject(**faults))

    @property
    def arbiter(self) -> Arbiter:
        """Who commands the rig; ``refused`` counts other connections' writes."""
        return self._server.arbiter

    @property
    def server(self) -> EmulatorServer:
        return self._server

    def stop(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)

    def __enter__(self) -> EmulatorHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def run_emulator_in_thread(host: str = "127.0.0.1", port: int = 0,
                           max_connections: int = 64, single_master: bool = True,
                           event_loop: str = "auto", master_key: str | None = None,
                           idle_timeout_s: float = 30.0, **kw) -> EmulatorHandle:
    return EmulatorHandle(build_rig(**kw), host, port, event_loop,
                          max_connections=max_connections, single_master=single_master,
                          master_key=master_key, idle_timeout_s=idle_timeout_s)


# -- separate process -------------------------------------------------------------------------


def _cli_args(kw: dict[str, Any]) -> list[str]:
    args: list[str] = []
    for key, val in kw.items():
        if val is None:
            continue
        if key == "lockstep_watchdog":
            if val:
                args.append("--lockstep-watchdog")
            continue
        if key == "single_master":
            if not val:
                args.append("--allow-multiple-masters")
            continue
        if key in ("test_unit", "free_ports"):
            if val:
                args.append(f"--{key.replace('_', '-')}")
            continue
        if key == "master_key":
            raise ValueError("master_key: goes in the environment (BRAKEBENCH_RIG_KEY)")
        if key == "script" and isinstance(val, dict):
            raise ValueError("script: pass a file path to spawn_emulator_process")
        if key == "fidelity" and not isinstance(val, str):
            raise ValueError("fidelity: pass a level name to spawn_emulator_process")
        args += [f"--{key.replace('_', '-')}", str(val)]
    return args


class EmulatorProcess:
    """An emulator in a child process (``python -m brakebench.emulator``)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, master_key: str | None = None,
                 **kw):
        cmd = [sys.executable, "-m", "brakebench.emulator", "--host", host, "--port", str(port),
               *_cli_args(kw)]
        env = dict(os.environ)  # with it, a BRAKEBENCH_RIG_KEY the devices here also take
        if master_key is not None:
            key_words(master_key)  # validates
            env[KEY_ENV] = master_key
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env)
        line = self.proc.stdout.readline()
        #: with ``profile``: {device name: (host, port)} from the lines before "listening on"
        self.devices: dict[str, tuple[str, int]] = {}
        if kw.get("profile"):
            from .profilerig import parse_device_line

            while (dev := parse_device_line(line)) is not None:
                self.devices[dev[0]] = (dev[2], dev[3])
                line = self.proc.stdout.readline()
        if "listening on" not in line:
            err = self.proc.stderr.read() if self.proc.poll() is not None else ""
            self.stop()
            raise RuntimeError(f"emulator process did not start: {line.strip()} {err.strip()}")
        addr = line.split("listening on", 1)[1].split()[0]
        self.host, port_s = addr.rsplit(":", 1)
        self.port = int(port_s)
        self.pid = self.proc.pid

    def inject(self, **faults) -> None:
        """Fault injection through the test unit's registers (a plain pymodbus client)."""
        from pymodbus.client import ModbusTcpClient

        from .rig import injection_values

        words = R.DEFAULT_MAP.encode(injection_values(faults))
        client = ModbusTcpClient(self.host, port=self.port, timeout=2, retries=0)
        try:
            client.connect()
            for (unit, addr), w in sorted(words.items()):
                rr = client.write_register(addr, w, device_id=unit)
                if rr.isError():
                    raise RuntimeError(f"inject: unit {unit} address {addr}: {rr}")
        finally:
            client.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def spawn_emulator_process(host: str = "127.0.0.1", port: int = 0, **kw) -> EmulatorProcess:
    return EmulatorProcess(host, port, **kw)


# -- command line -----------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument(
        "--port", type=int, default=5020, help="TCP port (0: any free port; default 5020)"
    )
    p.add_argument(
        "--design", default=None, help="built-in design name or design file (default after)"
    )
    p.add_argument("--mode", choices=MODES, default="realtime")
    p.add_argument(
        "--fidelity",
        choices=("kinematic", "rigid"),
        default=None,
        help="plant fidelity (default: the script's, else chosen from the scene)",
    )
    p.add_argument("--script", default=None, help="experiment document or hand script (JSON)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument(
        "--plant-step-s",
        type=float,
        default=None,
        help="internal plant step (default 0.25 ms realtime, 1 ms lockstep)",
    )
    p.add_argument("--lockstep-period-us", type=int, default=1000)
    p.add_argument("--watchdog-timeout-ms", type=int, default=50)
    p.add_argument(
        "--lockstep-watchdog",
        action="store_true",
        help="run the comms watchdog in lockstep mode too (wall clock)",
    )
    p.add_argument("--integrator", choices=INTEGRATORS, default="implicit")
    p.add_argument("--plant-engine", choices=PLANT_ENGINES, default="auto",
                   help="rigid plant step: python, compiled (numba), or auto (default: compiled "
                        "in realtime where numba is installed, python in lockstep)")
    p.add_argument("--event-loop", choices=EVENT_LOOPS, default="auto",
                   help="the server's event loop: uvloop, asyncio, or auto (default: uvloop "
                        "where installed, about a third of asyncio's CPU per request)")
    p.add_argument("--cpu", type=int, default=None,
                   help="run on this CPU only (the bench puts it on its loop thread's CPU)")
    p.add_argument("--priority", choices=PRIORITIES, default="normal",
                   help="scheduling: normal, high (nice -10) or fifo (SCHED_FIFO 40 within a CPU "
                        "budget of 80 ms of every 100 ms); see emulator/priority.py")
    p.add_argument("--max-connections", type=int, default=64,
                   help="open connections served at once (default 64); one more closes the "
                        "stranger idle the longest, never a master")
    p.add_argument("--idle-timeout-s", type=float, default=30.0,
                   help="close connections that are not a master after this long without a "
                        "request (default 30)")
    p.add_argument("--test-unit", action="store_true",
                   help=f"serve the fault-injection unit {R.TEST_UNIT_ID} (any Modbus client "
                        "can then drop connections, fake faults, ...); off by default")
    p.add_argument("--allow-multiple-masters", action="store_true",
                   help="accept writes from every connection (default: one commanding master; "
                        "others get exception 06)")
    p.add_argument("--profile", default=None, metavar="FILE",
                   help="serve the devices of this rig profile (its devices and signals: "
                        "ports, units, tables, types, orders) instead of the native map; "
                        "see docs/emulator.md, 'Serving a profile'")
    p.add_argument("--free-ports", action="store_true",
                   help="with --profile: bind free ports instead of the profile's (one line "
                        "per device says which)")
    p.add_argument("--lockstep-hold-ms", type=float, default=None,
                   help="with --profile in lockstep: how long a read waits for the cycle's "
                        "commands (default 1000; before the plant's first step half the "
                        "device's timeout_s)")


def reserve_descriptors(n: int) -> int:
    """Grow this process's descriptor table to ``n`` entries now (at most the soft limit);
    returns the size asked for.

    The kernel grows the table on demand, doubling it, and in a process with threads each
    growth waits for an RCU grace period inside the ``accept(2)`` that needed it: measured
    (``bench/bench_strangers.py``, a stack sample of the emulator in ``D`` state:
    ``synchronize_rcu_normal`` < ``expand_files`` < ``alloc_fd`` < ``accept4``), more than the
    10 ms reply timeout when a 65th connection came while the bench was armed. The table
    never shrinks, so growing it once before serving keeps that wait out of every request."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    top = min(n, soft) - 1
    if top < 3:
        return 0
    fd = os.open(os.devnull, os.O_RDONLY)
    try:
        os.dup2(fd, top)
        os.close(top)
    except OSError:
        return 0
    finally:
        os.close(fd)
    return top + 1


def run_from_args(args: argparse.Namespace) -> int:
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: must be in [0, 65535], got {args.port}")
    profile = getattr(args, "profile", None)
    if profile is None and (getattr(args, "free_ports", False)
                            or getattr(args, "lockstep_hold_ms", None) is not None):
        raise ValueError("--free-ports and --lockstep-hold-ms go with --profile")
    if profile is not None:
        if args.test_unit:
            raise ValueError("--test-unit: not served with --profile (inject in-thread)")
        hold = args.lockstep_hold_ms
        if hold is not None and not (math.isfinite(hold) and 0.1 <= hold <= 10000):
            raise ValueError(f"--lockstep-hold-ms: must be in [0.1, 10000] ms, got {hold}")
        from .profilerig import build_profile_rig

        prig = build_profile_rig(
            profile, lockstep_hold_s=None if hold is None else hold / 1000.0,
            design=args.design, mode=args.mode, fidelity=args.fidelity, script=args.script,
            seed=args.seed, plant_step_s=args.plant_step_s,
            lockstep_period_us=args.lockstep_period_us,
            watchdog_timeout_ms=args.watchdog_timeout_ms,
            lockstep_watchdog=args.lockstep_watchdog, integrator=args.integrator,
            plant_engine=args.plant_engine)
    rig = prig.rig if profile is not None else build_rig(
        design=args.design,
        mode=args.mode,
        fidelity=args.fidelity,
        script=args.script,
        seed=args.seed,
        plant_step_s=args.plant_step_s,
        lockstep_period_us=args.lockstep_period_us,
        watchdog_timeout_ms=args.watchdog_timeout_ms,
        lockstep_watchdog=args.lockstep_watchdog,
        integrator=args.integrator,
        plant_engine=args.plant_engine,
        test_unit=args.test_unit,
    )
    key = os.environ.get(KEY_ENV) or None
    try:
        key_words(key)
    except ValueError as exc:
        raise ValueError(f"{KEY_ENV}: {exc}") from None

    try:
        sched = Scheduling(args.priority, cpu=args.cpu)
    except OSError as exc:
        raise ValueError(f"--cpu: cannot run on CPU {args.cpu}: {exc}") from None

    # room for every connection (served, over the cap, closing) before the first request
    reserve_descriptors(2 * args.max_connections + 64)
    # Everything allocated so far (modules, numpy, the rig) lives as long as the process: out
    # of the collector's view, a full collection scans only what was allocated since and does
    # not hold a reply for tens of milliseconds.
    gc.collect()
    gc.freeze()

    async def _main() -> None:
        if profile is not None:
            from .profilerig import serve_profile

            await serve_profile(prig, args, sched, event_loop_name)
            return
        srv = await start_server(rig, args.host, args.port, args.max_connections,
                                 not args.allow_multiple_masters, sched, key,
                                 args.idle_timeout_s)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        fid = rig.plant.config.fidelity
        print(
            f"brakebench emulator: listening on {srv.host}:{srv.port} (mode {rig.options.mode}, "
            f"fidelity {fid.level}, plant engine {rig.plant.engine}, "
            f"event loop {event_loop_name(loop)}, "
            f"design {rig.plant.design.name}, unit {R.RIG_UNIT_ID}, "
            f"test unit {R.TEST_UNIT_ID if args.test_unit else 'off'}, "
            f"master key {'on' if key else 'off'}, "
            f"map docs/registers.md, priority {sched.priority}"
            + (f", refused: {sched.refused}" if sched.refused else "") + ")",
            flush=True,
        )
        await stop.wait()
        sched.release()  # shut down as an ordinary process: no real-time CPU for the teardown
        await srv.close()

    kind = resolve_event_loop(args.event_loop)
    with asyncio.Runner(loop_factory=lambda: new_event_loop(kind)) as runner:
        runner.run(_main())
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m brakebench.emulator",
                                description="brakebench plant emulator")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run_from_args(args)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
