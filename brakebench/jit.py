"""The one owner of numba in brakebench: kernels written once, run compiled or interpreted.

A *kernel module* is plain, numba-compatible Python (floats, tuples, ``math``, numpy arrays)
whose per-cycle functions carry :func:`kernel`. It is listed in :data:`KERNEL_MODULES` and
exists once. The same file runs two ways:

* **compiled** — ``import`` it as usual: :func:`kernel` hands each function to
  ``numba.njit`` (``cache=True``, ``error_model="numpy"``);
* **interpreted** — :func:`interpreted` executes the same source file a second time, as a
  module of its own (``<name>.__interpreted__``) in which :func:`kernel` returns each function
  unchanged. A kernel that calls another kernel module reaches it through :func:`link`, which
  gives the callee in the caller's own mode.

``BRAKEBENCH_JIT=0`` in the environment (or numba missing) makes the ordinary import
interpreted too, for the whole process.

numba keys its on-disk cache to the file of the function it compiled and would not see an edit
of a callee in another kernel module. The cache here is therefore a directory named by a hash
of the sources of every kernel module (and of numba's version): ``NUMBA_CACHE_DIR`` or
``~/.cache/brakebench/numba``, then ``<hash>/``. :func:`warm_up` fills it (``make install``
runs ``python -m brakebench.jit``); :func:`compile_notice` says so when a start has to compile.

Where interpreted and compiled code could differ, a kernel is written so that both compute
the same thing: ``math.hypot`` is reached through ``control.kernels.kin.hypot``, which is
CPython's own algorithm written out where numba would call the C library's (the two round
differently), and no division can meet a zero divisor (numba's numpy error model gives inf/nan
where Python raises).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

#: Every kernel module, in dependency order (a callee before its callers). Their sources key
#: the compiled cache; :func:`warm_up` compiles them in this order.
KERNEL_MODULES: tuple[str, ...] = (
    "brakebench.device.kernels.codec",
    "brakebench.control.kernels.kin",
    "brakebench.control.kernels.scene",
    "brakebench.control.kernels.control",
    "brakebench.control.kernels.estimator",
    "brakebench.control.kernels.cycle",
    "brakebench.control.kernels.account",
    "brakebench.emulator.kernels.friction",
    "brakebench.emulator.kernels.hand",
    "brakebench.emulator.kernels.plantkin",
    "brakebench.emulator.kernels.plant",
    "brakebench.emulator.kernels.amplifier",
    "brakebench.emulator.kernels.sensors",
    "brakebench.emulator.kernels.reply",
    "brakebench.runtime.kernels.lockstep",
)

#: The version of the kernels' numerics, recorded in every run's ``numerics``: 1 (no key) the
#: twin Python and numba sources, whose compiled results differed from the interpreted ones in
#: the last bits; 2 one source, the compiled engines computing the interpreted ones' floats.
NUMERICS_VERSION = 2

ENV_JIT = "BRAKEBENCH_JIT"  #: "0": every kernel runs interpreted in this process
_FLAG = "__brakebench_interpreted__"
_SUFFIX = ".__interpreted__"

_numba: ModuleType | None = None
_numba_tried = False


def _load_numba() -> ModuleType | None:
    """numba, imported once, its cache pointed at :func:`cache_dir`; None without it or with
    ``BRAKEBENCH_JIT=0``."""
    global _numba, _numba_tried
    if not _numba_tried:
        _numba_tried = True
        if os.environ.get(ENV_JIT, "1") != "0":
            try:
                import numba
            except ImportError:  # pragma: no cover - exercised on hosts without numba
                numba = None
            if numba is not None:
                numba.config.CACHE_DIR = str(cache_dir())
            _numba = numba
    return _numba


def available() -> bool:
    """Whether kernels imported the ordinary way are compiled (numba present, not disabled)."""
    return _load_numba() is not None


def is_interpreted(namespace: dict) -> bool:
    """Whether the kernel module whose globals are ``namespace`` runs interpreted."""
    return bool(namespace.get(_FLAG)) or not available()


def kernel(fn: Callable | None = None, *, nogil: bool = False):
    """Decorator of a kernel function: compiled by numba in the ordinary import, unchanged in
    the interpreted one. ``nogil=True`` releases the GIL inside the call; the default keeps it
    (released for a call of microseconds it would let another thread take it mid-cycle, and
    taking it back can wait out that thread's switch interval, 5 ms)."""

    def wrap(f: Callable) -> Callable:
        if is_interpreted(f.__globals__):
            return f
        return _load_numba().njit(cache=True, nogil=nogil, error_model="numpy")(f)

    return wrap if fn is None else wrap(fn)


def interpreted(module: str | ModuleType) -> ModuleType:
    """The kernel module ``module`` loaded from the same file without the JIT (once per
    process; later calls return the same module)."""
    name = module if isinstance(module, str) else module.__name__
    name = name.removesuffix(_SUFFIX)
    key = name + _SUFFIX
    mod = sys.modules.get(key)
    if mod is not None:
        return mod
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise ImportError(f"no kernel module {name}")
    twin = importlib.util.spec_from_file_location(key, spec.origin)
    mod = importlib.util.module_from_spec(twin)
    mod.__dict__[_FLAG] = True
    mod.__package__ = name.rpartition(".")[0]
    sys.modules[key] = mod
    try:
        twin.loader.exec_module(mod)
    except BaseException:
        del sys.modules[key]
        raise
    return mod


def compiled(module: str | ModuleType) -> ModuleType:
    """The kernel module ``module`` as ordinarily imported (compiled where numba is)."""
    name = module if isinstance(module, str) else module.__name__
    return importlib.import_module(name.removesuffix(_SUFFIX))


def link(name: str, namespace: dict) -> ModuleType:
    """For a kernel module calling another: the module ``name`` in the mode of the caller
    whose globals are ``namespace`` (pass ``globals()``)."""
    return interpreted(name) if namespace.get(_FLAG) else compiled(name)


def engine(module: str | ModuleType, name: str) -> ModuleType:
    """The kernel module for engine ``name``: "compiled" (needs numba) or "python"."""
    if name == "python":
        return interpreted(module)
    if name == "compiled":
        if not available():
            raise RuntimeError("the compiled engine needs numba (pip install numba)")
        return compiled(module)
    raise ValueError(f"engine must be 'python' or 'compiled', got {name!r}")


def entry_point(fn: Callable, args: tuple) -> Callable:
    """What to call for the kernel ``fn`` on ``args``: its compiled overload's own entry point
    where one matches their types exactly, else ``fn``. numba's dispatcher looks the overload
    up from the argument types on every call (~0.2 µs an argument); arrays that keep their
    types need it once. The entry point checks nothing about an array's type, hence the exact
    match."""
    overloads = getattr(fn, "overloads", None)
    if overloads is None:  # interpreted
        return fn
    ov = overloads.get(tuple(_load_numba().typeof(a) for a in args))
    return ov.entry_point if ov is not None else fn


def source_hash() -> str:
    """A hash of the sources of every kernel module and of numba's version (12 hex digits)."""
    h = hashlib.sha256()
    for name in KERNEL_MODULES:
        spec = importlib.util.find_spec(name)
        h.update(name.encode())
        if spec is not None and spec.origin:
            h.update(Path(spec.origin).read_bytes())
    try:
        from importlib.metadata import version

        h.update(version("numba").encode())
    except Exception:  # noqa: BLE001 - not installed: nothing is compiled anyway
        pass
    return h.hexdigest()[:12]


def cache_dir() -> Path:
    """Where numba keeps the compiled kernels: ``$NUMBA_CACHE_DIR`` (else
    ``~/.cache/brakebench/numba``, else a temporary directory where that is not writable),
    then the :func:`source_hash` of today's kernels."""
    base = os.environ.get("NUMBA_CACHE_DIR") or str(Path.home() / ".cache" / "brakebench"
                                                    / "numba")
    path = Path(base) / source_hash()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        path = Path(tempfile.gettempdir()) / f"brakebench-numba-{os.getuid()}" / path.name
        path.mkdir(parents=True, exist_ok=True)
    return path


def dispatchers(modules: Iterable[str] = ()) -> list:
    """The compiled functions of the kernel modules ``modules`` (all of them by default)."""
    out = []
    for name in modules or KERNEL_MODULES:
        mod = compiled(name)
        out += [v for v in vars(mod).values() if hasattr(v, "py_func") and hasattr(v, "_cache")]
    return out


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
    fns = list(fns)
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


def warm_up(modules: Iterable[str] = ()) -> list[str]:
    """Compile (or load from the cache) every kernel of ``modules`` (all by default): each
    kernel module's own ``warm_up()`` calls its entry points on example arguments. Returns the
    modules warmed."""
    done = []
    if not available():
        return done
    for name in modules or KERNEL_MODULES:
        fn = getattr(compiled(name), "warm_up", None)
        if fn is not None:
            fn()
            done.append(name)
    return done


def prune_cache() -> list[Path]:
    """Remove the cache directories of earlier kernel sources beside today's; returns them."""
    here = cache_dir()
    gone = []
    for p in here.parent.iterdir():
        if p.is_dir() and p != here and len(p.name) == 12:
            import shutil

            shutil.rmtree(p, ignore_errors=True)
            gone.append(p)
    return gone


def main() -> int:
    """``python -m brakebench.jit``: compile every kernel into the cache, drop stale ones."""
    t = time.perf_counter()
    done = warm_up()
    prune_cache()
    state = f"compiled {len(done)} kernel modules" if available() else "numba not available"
    print(f"brakebench.jit: {state} in {time.perf_counter() - t:.1f} s, cache {cache_dir()}")
    return 0


if __name__ == "__main__":  # pragma: no cover - make install
    sys.exit(main())
