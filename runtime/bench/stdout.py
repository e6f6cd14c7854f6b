"""What the bench process prints on its stdout, which :meth:`BenchClient.spawn` reads until the
address line: compile notes, then ``{"address": …}`` or ``{"error": …}``; nothing after."""

from __future__ import annotations

import json
import sys
import threading

#: set once the address line is out: nobody reads this process's stdout after it
ADDRESS_SENT = threading.Event()


def say_compiling(text: str, who: str = "bench") -> None:
    """A compile notice (:func:`brakebench.jit.compile_notice`; ``who``: the bench or
    its emulator, whose notices are passed on): on stderr; and before the address line also on
    stdout as ``{"note": text, "compiling": bool}``, for :meth:`BenchClient.spawn`, whose start
    timeout does not run while a compile does."""
    print(f"brakebench {who}: {text}", file=sys.stderr, flush=True)
    if not ADDRESS_SENT.is_set():
        print(json.dumps({"note": text, "compiling": text.startswith("compiling ")}),
              flush=True)


def say_address(address: list, pid: int, rt_cpu: int | None) -> None:
    print(json.dumps({"address": address, "pid": pid, "rt_cpu": rt_cpu}), flush=True)
    ADDRESS_SENT.set()


def say_error(exc: BaseException) -> None:
    print(json.dumps({"error": f"{type(exc).__name__}: {exc}"}), flush=True)
