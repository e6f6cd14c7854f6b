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

This module is the emulator's public face; the work is done below it: :mod:`.build` (the rig
from the options), :mod:`.serving` (the TCP server and its event loop), :mod:`.threaded` (a
server on a thread of this process), :mod:`.process` (a child process), :mod:`.cli` (the
command line).
"""

from __future__ import annotations

from .build import PLANT_ENGINES, build_rig, resolve_engine
from .cli import add_arguments, main, reserve_descriptors, run_from_args
from .modbus_tcp import ModbusServerProtocol, is_uvloop, timer_delay_s
from .process import KEY_ENV, EmulatorProcess, spawn_emulator_process
from .serving import (
    EVENT_LOOPS,
    EmulatorServer,
    event_loop_name,
    new_event_loop,
    resolve_event_loop,
    start_server,
)
from .sharing import Arbiter, Fairness, key_words
from .threaded import EmulatorHandle, ServerThread, run_emulator_in_thread

__all__ = ["EVENT_LOOPS", "KEY_ENV", "PLANT_ENGINES", "Arbiter", "EmulatorHandle",
           "EmulatorProcess", "EmulatorServer", "Fairness", "ModbusServerProtocol",
           "ServerThread", "add_arguments", "build_rig",
           "event_loop_name", "is_uvloop", "key_words", "main", "new_event_loop",
           "reserve_descriptors", "resolve_engine", "resolve_event_loop", "run_emulator_in_thread",
           "run_from_args", "spawn_emulator_process", "start_server", "timer_delay_s"]
