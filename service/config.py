"""Service configuration and the access token.

The token is read from (first that applies) the ``token`` argument, the environment variable
``BRAKEBENCH_TOKEN``, or ``<data_dir>/token``; if none exists a new one is generated and
written there with mode 0600.

One service per data directory: :func:`hold_data_dir` takes an exclusive ``flock`` on
``<data_dir>/service.lock`` (which then holds the owner's pid) for the service's life.
"""

from __future__ import annotations

import fcntl
import os
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from brakebench.control.model.enums import EMULATOR_MODES, ENGINES

TOKEN_ENV = "BRAKEBENCH_TOKEN"
TOKEN_FILE = "token"
LOCK_FILE = "service.lock"


@dataclass(frozen=True, slots=True)
class ServiceConfig:
    data_dir: Path
    #: "emulator", "modbus://HOST:PORT", "profile" (a profile's devices) or "fake" (tests)
    rig: str = "emulator"
    design: str = "after"
    profile: str | None = None
    emulator_mode: str = "realtime"
    rate_hz: float = 1000.0
    token: str | None = None  #: None: environment or token file (generated on first start)
    telemetry_poll_s: float = 0.05  #: how often the service pulls decimated frames from the bench
    ring_frames: int = 2000  #: frames kept in memory for viewers that connect late
    web_dir: Path | None = None  #: static page; None = the installed ``web`` package
    #: keep the CPUs from halting while the bench runs (``brakebench.realtime.keepawake``; off by
    #default)
    keep_awake: bool = False
    #: the address the service is bound to: its name is accepted in Host headers besides
    #: 127.0.0.1, localhost and ::1 (see service/hostcheck.py)
    host: str = "127.0.0.1"
    #: the emulator's rigid plant step: auto, python or compiled (``--plant-engine``)
    plant_engine: str = "auto"
    #: the loop's rate while idle or faulted (None: the loop's default)
    idle_rate_hz: float | None = None
    #: the control cycle's code: auto, python or compiled (``--cycle-engine``)
    cycle_engine: str = "auto"
    #: a control lease lapses this long after its last use [s] (service/auth.py LEASE_TTL_S)
    lease_ttl_s: float = 90.0

    def __post_init__(self) -> None:
        if self.plant_engine not in ENGINES:
            raise ValueError("plant_engine: must be auto, python or compiled, "
                             f"got {self.plant_engine!r}")
        if self.cycle_engine not in ENGINES:
            raise ValueError("cycle_engine: must be auto, python or compiled, "
                             f"got {self.cycle_engine!r}")
        if self.rig not in ("emulator", "fake", "profile") and not self.rig.startswith("modbus://"):
            raise ValueError(f"rig: must be 'emulator', 'profile' or 'modbus://HOST:PORT', got "
                             f"{self.rig!r}")
        if self.emulator_mode not in EMULATOR_MODES:
            raise ValueError("emulator_mode: must be realtime or lockstep, "
                             f"got {self.emulator_mode!r}")


def resolve_token(data_dir: Path, token: str | None = None) -> str:
    """The access token (see module docstring). Creates ``data_dir`` if needed."""
    if token:
        return _checked(token, "token")
    env = os.environ.get(TOKEN_ENV)
    if env:
        return _checked(env, TOKEN_ENV)
    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / TOKEN_FILE
    if path.exists():
        return _checked(path.read_text().strip(), str(path))
    new = secrets.token_urlsafe(24)
    # O_EXCL + mode 0600 at creation: the token is never readable by others, not even briefly.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(new + "\n")
    return new


def token_source(data_dir: Path, token: str | None = None) -> str:
    """Where :func:`resolve_token` found the token, in words (for ``serve``'s banner)."""
    if token:
        return "given on start"
    if os.environ.get(TOKEN_ENV):
        return f"from the environment variable {TOKEN_ENV}; no token file is written"
    return f"also in {data_dir / TOKEN_FILE}"


def _checked(token: str, where: str) -> str:
    token = token.strip()
    if len(token) < 8 or not token.isprintable() or " " in token:
        raise ValueError(f"{where}: the access token must be at least 8 printable characters")
    return token


class DataDirBusy(RuntimeError):
    """Another process holds the data directory's lock."""

    def __init__(self, data_dir: str, pid: int | None):
        self.data_dir, self.pid = data_dir, pid
        who = f"pid {pid}" if pid else "another process"
        super().__init__(f"--data-dir {data_dir} is in use by another brakebench service "
                         f"({who}); stop it or choose another directory")


_held: dict[str, list[int]] = {}  # real path -> [lock fd, holders in this process]
_held_lock = threading.Lock()


def hold_data_dir(data_dir: Path) -> Callable[[], None]:
    """Take the data directory's lock (it must exist) before anything in it is touched; returns
    the function that lets it go. :class:`DataDirBusy` names the holder if another process has
    it. Within one process the lock is shared (``brakebench serve`` takes it before the app's
    lifespan takes it again); the lock goes with the last holder, or with the process."""
    key = os.path.realpath(data_dir)
    with _held_lock:
        entry = _held.get(key)
        if entry is None:
            # O_CLOEXEC (Python's default): the bench process and the emulator never hold it
            fd = os.open(os.path.join(key, LOCK_FILE), os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = _lock_holder(fd)
                os.close(fd)
                raise DataDirBusy(key, pid) from None
            except BaseException:
                os.close(fd)
                raise
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            entry = _held[key] = [fd, 0]
        entry[1] += 1
    released = False

    def release() -> None:
        nonlocal released
        with _held_lock:
            if released:
                return
            released = True
            entry[1] -= 1
            if entry[1] == 0:
                del _held[key]
                os.close(entry[0])  # closing the descriptor lets the lock go

    return release


def _lock_holder(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
