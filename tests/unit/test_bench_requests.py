"""The bench process's typed seams: its configuration (BenchConfig, TestHooks) and its requests,
one type each, dispatched by type (runtime/bench/requests.py, api.py); no process started."""

from __future__ import annotations

import dataclasses
import json
import threading

import pytest
from brakebench.control.loop.requests import REQUEST_TYPES, SwapDevice
from brakebench.runtime.bench.api import HANDLERS, handle
from brakebench.runtime.bench.config import BenchConfig, TestHooks
from brakebench.runtime.bench.requests import (
    LOOP_COMMANDS,
    READ_REQUESTS,
    Close,
    Refused,
    request_name,
)
from brakebench.runtime.client import BenchClient


class _Channel:
    """Stands in for one of BenchClient's connections: keeps what is sent, answers ok."""

    def __init__(self, answer=None):
        self.sent: list = []
        self.answer = answer

    def send(self, obj) -> None:
        self.sent.append(obj)

    def recv(self):
        return ("ok", self.answer)


def _client() -> tuple[BenchClient, _Channel, _Channel]:
    c = BenchClient.__new__(BenchClient)  # no process: the channels are stand-ins
    c._conn, c._rconn = _Channel(), _Channel(answer={"status": "completed"})
    c._lock, c._rlock = threading.RLock(), threading.Lock()
    c._closed, c.info = False, {}
    return c, c._conn, c._rconn


CALLS = [  # (method, arguments, read channel?)
    ("status", (), True), ("arm", (), False), ("disarm", (), False),
    ("reset_fault", (), False), ("set_walls", ([{"x": 1}],), False),
    ("set_scene", ([], []), False), ("set_shapes", ([],), False),
    ("start_experiment", ("e-1", {}), False), ("stop_experiment", (), False),
    ("wait_experiment", (0.0,), True), ("telemetry", (3,), True), ("log_files", ("e-1",), True),
    ("timing", (100,), True), ("set_controller", ("coercive",), False),
]


@pytest.mark.parametrize("method,args,read", CALLS, ids=[c[0] for c in CALLS])
def test_every_client_call_sends_a_request_the_bench_has_a_handler_for(method, args, read):
    c, owner, reads = _client()
    getattr(c, method)(*args)
    sent = (reads if read else owner).sent
    assert len(sent) == 1 and not (owner.sent if read else reads.sent)
    request = sent[0]
    assert type(request) in HANDLERS, request
    assert (type(request) in READ_REQUESTS) == read
    assert dataclasses.is_dataclass(request)


def test_the_read_requests_are_the_types_marked_read():
    marked = {t for t in HANDLERS if getattr(t, "read", False)}
    assert marked == READ_REQUESTS
    assert Close not in HANDLERS  # a channel's end, answered by the channel itself


def test_only_the_loop_commands_that_need_no_bench_check_pass_as_they_are():
    loop_types = {t for t in HANDLERS if t in REQUEST_TYPES.values()}
    assert loop_types == set(LOOP_COMMANDS)
    assert SwapDevice not in HANDLERS  # the bench's own, never a client's


@pytest.mark.parametrize("request_", [("status", (), {}), "arm", SwapDevice(None)])
def test_an_unknown_request_is_refused_naming_it_and_what_is_served(request_):
    with pytest.raises(Refused) as e:
        handle(None, request_)
    msg = str(e.value)
    assert msg.startswith(f"unknown request {request_name(request_)!r}")
    assert "status" in msg and "start_experiment" in msg


def test_the_configuration_goes_as_one_json_line_and_comes_back_equal():
    cfg = BenchConfig(data_dir="/tmp/d", authkey="ab" * 16, rig="fake", design={"name": "x"},
                      scene={"hand": None}, cpus=[0, 1], knob_sources={"integrator": "cli"},
                      test_hooks=TestHooks(link_delay_s=1.5, start_request_timeout_s=0.5))
    line = cfg.to_json()
    assert "\n" not in line
    assert BenchConfig.from_json(line) == cfg
    assert cfg.public()["authkey"] is None and json.loads(line)["authkey"] == "ab" * 16


def test_a_configuration_key_the_bench_does_not_know_is_refused_by_name():
    d = json.loads(BenchConfig(data_dir="/tmp/d", authkey="00").to_json())
    d["reconnect_every_s"] = 1.0
    with pytest.raises(TypeError, match="unknown key 'reconnect_every_s'"):
        BenchConfig.from_dict(d)
    with pytest.raises(TypeError):
        BenchConfig.from_dict({"authkey": "00"})  # data_dir missing


@pytest.mark.parametrize("field,value", [("link_delay_s", -1.0), ("start_delay_s", "2"),
                                         ("start_request_timeout_s", True),
                                         ("link_delay_s", float("nan"))])
def test_test_hooks_take_numbers_of_seconds_only(field, value):
    with pytest.raises(ValueError, match=f"test_hooks.{field}"):
        TestHooks(**{field: value})


def test_the_hooks_are_off_by_default():
    h = BenchConfig(data_dir="/tmp/d", authkey="00").test_hooks
    assert h == TestHooks() and h.start_delay_s == h.link_delay_s == 0.0
    assert h.start_request_timeout_s is None
