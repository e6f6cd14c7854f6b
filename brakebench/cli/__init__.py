"""The ``brakebench`` command line.

Each group of subcommands lives in its own module (``brakebench/cli/cmd_*.py``) exposing
``register(subparsers)``; every handler returns an exit code. Input errors (any ``ValueError``,
which all brakebench errors subclass, or ``OSError``) print one line to stderr and exit 2;
nothing prints a traceback for bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__

#: Modules that add subcommands. A module that is not present yet is skipped.
COMMAND_MODULES = (
    "brakebench.cli.cmd_analysis",  # fme, analyze, table1, optimize
    "brakebench.cli.cmd_emulator",  # emulator
    "brakebench.cli.cmd_run",  # run
    "brakebench.cli.cmd_timing",  # timing
    "brakebench.cli.cmd_serve",  # serve
    "brakebench.cli.cmd_sweep",  # sweep
    "brakebench.cli.cmd_logs",  # logs query
    "brakebench.cli.cmd_report",  # report
    "brakebench.cli.cmd_replay",  # replay
    "brakebench.cli.cmd_profile",  # profile check
    "brakebench.cli.cmd_probe",  # probe
)


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._deferred: list = []

    def error(self, message: str) -> None:  # one line, exit 2 (argparse's default code)
        self.exit(2, f"brakebench: error: {message}\n")

    def _add_deferred(self) -> None:
        while self._deferred:
            self._deferred.pop(0)(self)

    def parse_known_args(self, args=None, namespace=None):
        self._add_deferred()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self._add_deferred()
        return super().format_help()

    def format_usage(self) -> str:
        self._add_deferred()
        return super().format_usage()


def defer_arguments(parser: argparse.ArgumentParser, add) -> None:
    """Call ``add(parser)`` when ``parser`` first parses or prints help, not when the command
    line is built: a subcommand whose options come from a heavy module (the emulator's pull
    in numba and scipy) costs nothing to the other commands and ``brakebench --help``."""
    if isinstance(parser, _Parser):
        parser._deferred.append(add)
    else:
        add(parser)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="brakebench", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"brakebench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from brakebench.realtime.cpus import keep_off_rt_cpus

    keep_off_rt_cpus(all_threads=True)  # every command keeps off the CPUs benches' loops run on
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"brakebench: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
