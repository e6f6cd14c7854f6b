"""``brakebench serve``: the bench service and its page (uvicorn on 127.0.0.1 by default).

Prints the page URL (with the access token in its fragment, which browsers never send to a
server) and the token itself. Ctrl-C stops everything cleanly: the service's lifespan closes
the bench client, which releases the brakes, closes the logs and ends the child processes.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from brakebench.control.model.enums import EMULATOR_MODES, ENGINES
from brakebench.realtime.process import service_nice


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the bench service and the browser page",
                       description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; anything else exposes the rig)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (0 = any free port)")
    p.add_argument("--rig", default="emulator", help="emulator | modbus://HOST:PORT | profile (the "
                   "--profile's devices)")
    p.add_argument("--profile", default=None, help="rig profile JSON (limits of the real rig)")
    p.add_argument("--data-dir", default="data",
                   help="queue, history, logs, token (default ./data)")
    p.add_argument("--design", default="after", help="built-in design name or design JSON file")
    p.add_argument("--emulator-mode", default="realtime", choices=EMULATOR_MODES,
                   help="with --rig emulator: 'realtime' (default) runs the plant on the wall "
                        "clock like a rig, and a host too busy to run the loop on time faults "
                        "the link (WATCHDOG); 'lockstep' advances the plant one control period "
                        "per command, so the bench never faults for want of CPU: use it on a "
                        "shared or loaded computer, for demos and tests (the timing figures "
                        "then say nothing about a rig)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate (default 1000)")
    p.add_argument("--idle-rate-hz", type=float, default=None,
                   help="the loop's rate while nothing is armed (default 50 Hz; 50 .. rate): "
                        "higher keeps a wider margin on the rig's 50 ms watchdog, lower costs "
                        "less CPU")
    p.add_argument("--plant-engine", default="auto", choices=ENGINES,
                   help="with --rig emulator: the plant's rigid step; auto (default) runs it "
                        "compiled (numba) in realtime mode when the scene moves the handle, and "
                        "in Python in lockstep mode, whose logs are then bit-identical on "
                        "every machine")
    p.add_argument("--cycle-engine", default="auto", choices=ENGINES,
                   help="the control cycle's code; auto (default) runs it compiled (numba) in "
                        "realtime mode for the passive, approximation and coercive controllers "
                        "on walls, circles and polygons, and in Python in lockstep mode, whose "
                        "logs are then bit-identical on every machine (guides, smooth and "
                        "pathfollow always run in Python)")
    p.add_argument("--keep-awake", action="store_true",
                   help="keep every CPU from halting while the bench runs (a SCHED_IDLE busy "
                        "loop per CPU; for a dedicated rig computer: docs/control.md)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from brakebench.service.app import create_app, spawn_bench
    from brakebench.service.config import DataDirBusy, ServiceConfig, hold_data_dir, resolve_token
    from brakebench.service.connguard import (
        connection_cap,
        guarded_protocol,
        open_fds,
        raise_nofile_limit,
    )

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: must be in [0, 65535], got {args.port}")
    # a service out of descriptors cannot accept the e-stop (service/connguard.py)
    nofile, _ = raise_nofile_limit()
    data_dir = Path(args.data_dir).resolve()
    # the token, the database and the logs are one user's: 0700 directories, 0600 files
    os.umask(0o077)
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        # one service per data directory, locked before anything in it is touched: a second
        # one would mark the first one's running experiment interrupted
        hold_data_dir(data_dir)  # held until this process ends
        token = resolve_token(data_dir)
    except DataDirBusy as exc:
        print(f"brakebench: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        raise OSError(f"--data-dir {args.data_dir}: not usable ({exc.strerror or exc})") from None
    cfg = ServiceConfig(data_dir=data_dir, rig=args.rig, design=args.design, profile=args.profile,
                        emulator_mode=args.emulator_mode, rate_hz=args.rate_hz, token=token,
                        keep_awake=args.keep_awake, host=args.host,
                        plant_engine=args.plant_engine, idle_rate_hz=args.idle_rate_hz,
                        cycle_engine=args.cycle_engine)
    app_cfg = cfg
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    # Accepted sockets inherit this: without it Nagle + delayed ACK add ~40 ms to every
    # response on loopback (uvicorn's h11 protocol writes headers and body separately).
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    try:
        sock.bind((args.host, args.port))
    except OSError as exc:
        raise OSError(f"--port {args.port}: cannot bind {args.host} ({exc.strerror})") from None
    port = sock.getsockname()[1]
    host = f"[{args.host}]" if family == socket.AF_INET6 else args.host
    # Spawn the bench process before the server: a rig that cannot start is one clear line
    # and a non-zero exit, not a traceback from inside the server's startup.
    try:
        client = spawn_bench(cfg)
    except ValueError:
        sock.close()
        raise
    except Exception as exc:  # BenchError: the bench process did not start
        print(f"brakebench: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        sock.close()
        return 1
    # A bench that dies is replaced by a new one (service/supervisor.py), spawned on this
    # thread, started before the service lowers its priority: Linux keeps the nice value per
    # thread and a child takes its spawning thread's, so every bench runs at the first's.
    spawner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bench-spawner")
    spawner.submit(lambda: None).result()
    # The web service is not time-critical; the bench and the emulator (already spawned, so
    # they keep their own priority) are. On 2 cores under API load this is measurable.
    service_nice()  # brakebench.realtime.process
    first = [client]

    def factory(c: ServiceConfig):
        if first:  # the app's start: the bench spawned above
            return first.pop()
        return spawner.submit(spawn_bench, c).result()  # a restart: a new bench process

    try:
        app = create_app(app_cfg, factory)
    except BaseException:
        spawner.shutdown(wait=False)
        client.close()
        sock.close()
        raise

    class Server(uvicorn.Server):
        async def startup(self, sockets=None):
            await super().startup(sockets=sockets)
            if self.started:
                print(f"brakebench: serving http://{host}:{port}/ui/#token={token}", flush=True)
                from brakebench.service.config import token_source

                print(f"brakebench: access token {token} ({token_source(data_dir)})",
                      flush=True)
                print("brakebench: Ctrl-C stops the bench and the service", flush=True)

    # at most `cap` connections, a reserve of descriptors kept, partial headers dropped
    cap = connection_cap(nofile, open_fds())
    server = Server(uvicorn.Config(app, log_level="warning", lifespan="on", ws="websockets-sansio",
                                   http=guarded_protocol(cap)))
    try:
        server.run(sockets=[sock])
    finally:
        spawner.shutdown(wait=False, cancel_futures=True)
        client.close()  # idempotent; the lifespan has normally closed it already
    if not server.started:
        print("brakebench: error: the service did not start (see the messages above)",
              file=sys.stderr)
        return 1
    return 0
