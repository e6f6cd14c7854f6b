"""Whether numba's on-disk cache holds the compiled calls, and a notice around a compile.

The compiled calls (:mod:`brakebench.device.jitcodec`, :mod:`brakebench.emulator.jitplant`,
:mod:`brakebench.emulator.jitreply`, :mod:`brakebench.control.jitcycle`) use ``cache=True``:
numba writes them to ``NUMBA_CACHE_DIR`` when that is set, else to ``__pycache__`` beside each
source file, and ``make install`` fills that cache. Without it (a wheel install, or an edit to
a compiled module, whose entries are then stale) the first start compiles them, which takes
seconds; :func:`compile_notice` says so, and how long it took, so that a slow first start is
not taken for a hang. This module never imports numba itself.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager


def cached(fns: Iterable) -> bool:
    """Whether numba's cache holds a fresh entry for each compiled function in ``fns`` (a plain
    Python function, numba being absent, needs none); False where it cannot tell."""
    for fn in fns:
        cache = getattr(fn, "_cache", None)
        if cache is None:
            continue
        try:  # the index numba itself reads: empty when missing, of another version or stale
            if not cache._cache_file._load_index():
                return False
        except Exception:  # noqa: BLE001 - numba's internals moved: assume a compile
            return False
    return True


@contextmanager
def compile_notice(what: str, fns: Iterable, estimate_s: float,
                   say: Callable[[str], None]) -> Iterator[None]:
    """Around the warm-up of ``fns``: unless numba's cache holds them, ``say`` (one line each)
    that ``what`` is being compiled, once, and about how long that takes on the project's
    2-vCPU host when idle (``estimate_s``), and afterwards how long it took."""
    if cached(fns):
        yield
        return
    say(f"compiling {what} with numba, once (~{estimate_s:.0f} s on an idle core, longer on "
        "a busy host; later starts load it from numba's cache)")
    t = time.perf_counter()
    yield
    say(f"compiled {what} in {time.perf_counter() - t:.1f} s")


def stderr_say(who: str) -> Callable[[str], None]:
    """A ``say`` for :func:`compile_notice`: one line on stderr, "brakebench WHO: …"."""
    return lambda text: print(f"brakebench {who}: {text}", file=sys.stderr, flush=True)
