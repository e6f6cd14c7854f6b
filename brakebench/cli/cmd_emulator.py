"""``brakebench emulator``: serve the plant emulator over Modbus TCP (see emulator.server)."""

from __future__ import annotations

import argparse


def _add_arguments(p: argparse.ArgumentParser) -> None:
    from brakebench.emulator.server import add_arguments  # numba, scipy: when it is parsed

    add_arguments(p)


def register(subparsers) -> None:
    from . import defer_arguments

    p = subparsers.add_parser(
        "emulator",
        help="run the plant emulator (Modbus TCP server)",
        description="Serve the emulated 5-bar brake rig over Modbus TCP; prints where it listens. "
        "Register map: docs/registers.md; with --profile FILE, that profile's devices instead, "
        "each on its own port (docs/emulator.md, 'Serving a profile').",
    )
    defer_arguments(p, _add_arguments)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from brakebench.emulator.server import run_from_args

    return run_from_args(args)
