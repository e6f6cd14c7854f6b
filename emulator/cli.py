"""``brakebench emulator`` / ``python -m brakebench.emulator``: the command line."""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import signal
import sys

from brakebench.control.model.enums import FIDELITY_LEVELS
from brakebench.device import registers as R

from brakebench.realtime.process import freeze_heap
from brakebench.realtime.scheduling import PRIORITIES, Scheduling

from .build import PLANT_ENGINES, build_rig
from .plant import INTEGRATORS
from .process import KEY_ENV
from .ready import EmulatorReady
from .rig import MODES
from .serving import EVENT_LOOPS, event_loop_name, new_event_loop, resolve_event_loop, start_server
from .sharing import key_words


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
        choices=FIDELITY_LEVELS,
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
                        "budget of 80 ms of every 100 ms); see brakebench/realtime/scheduling.py")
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
    p.add_argument("--ready-json", action="store_true",
                   help="for programs: say where it listens and what it runs as one JSON "
                        "line first (brakebench.emulator.ready), not the human banner")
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
    # of the collector's view, a full collection does not hold a reply for tens of milliseconds.
    freeze_heap()

    async def _main() -> None:
        if profile is not None:
            from .profileserver import serve_profile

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
        if getattr(args, "ready_json", False):
            print(EmulatorReady(
                host=srv.host, port=srv.port, mode=rig.options.mode, fidelity=fid.level,
                plant_engine=rig.plant.engine, event_loop=event_loop_name(loop),
                design=rig.plant.design.name, priority=sched.priority,
                refused=sched.refused).to_line(), flush=True)
        else:
            print(
                f"brakebench emulator: listening on {srv.host}:{srv.port} "
                f"(mode {rig.options.mode}, "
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
