"""The emulator's ready line (:class:`brakebench.emulator.ready.EmulatorReady`): what it prints
once it listens, and what its parent reads back, or refuses naming what is wrong."""

from __future__ import annotations

import json

import pytest
from brakebench.emulator.ready import PREFIX, EmulatorReady
from hypothesis import given
from hypothesis import strategies as st

BASE = dict(host="127.0.0.1", port=5020, mode="lockstep", fidelity="rigid",
            plant_engine="python", event_loop="uvloop", design="after", priority="normal")


def _line(**changes) -> str:
    doc = {**BASE, **changes}
    return PREFIX + json.dumps({k: v for k, v in doc.items() if v is not ...})


def test_a_native_emulators_line_round_trips():
    r = EmulatorReady(**BASE, refused="SCHED_FIFO: [Errno 1] Operation not permitted")
    line = r.to_line()
    assert line.startswith(PREFIX) and "\n" not in line
    assert EmulatorReady.from_line(line + "\n") == r
    assert EmulatorReady.from_line(line).plant_engine == "python"


def test_a_profiles_line_round_trips_with_its_devices():
    r = EmulatorReady(**BASE, profile="vendor-split",
                      devices={"encoders": ("127.0.0.1", 40001), "amp1": ("127.0.0.1", 40002)})
    back = EmulatorReady.from_line(r.to_line())
    assert back == r
    assert back.devices == {"encoders": ("127.0.0.1", 40001), "amp1": ("127.0.0.1", 40002)}
    assert "profile vendor-split, 2 devices" in back.banner()


@given(port=st.integers(1, 65535), mode=st.sampled_from(["realtime", "lockstep"]),
       engine=st.sampled_from(["python", "compiled"]),
       design=st.text(min_size=1, max_size=20),
       refused=st.none() | st.text(min_size=1, max_size=40))
def test_any_valid_ready_round_trips(port, mode, engine, design, refused):
    r = EmulatorReady(**{**BASE, "port": port, "mode": mode, "plant_engine": engine,
                         "design": design, "refused": refused})
    assert EmulatorReady.from_line(r.to_line()) == r


def test_the_banner_says_it_in_words():
    b = EmulatorReady(**{**BASE, "plant_engine": "compiled", "priority": "fifo"},
                      refused="no budget").banner()
    assert b.startswith("brakebench emulator: listening on 127.0.0.1:5020 (mode lockstep, ")
    assert "plant engine compiled" in b and "priority fifo, refused: no budget)" in b


@pytest.mark.parametrize("line, says", [
    ("brakebench emulator: listening on 127.0.0.1:5020 (mode lockstep)", "prefix"),
    ("", "prefix"),
    (PREFIX + "{not json", "not JSON"),
    (PREFIX + "[1, 2]", "JSON object"),
    (_line(plant_engine=...), "plant_engine: missing"),
    (_line(speed=3), "speed: unknown"),
    (_line(plant_engine="auto"), "plant_engine: must be one of ['python', 'compiled']"),
    (_line(port=0), "port: must be an integer in [1, 65535]"),
    (_line(port="5020"), "port: must be an integer"),
    (_line(port=True), "port: must be an integer"),
    (_line(host=""), "host: must be a non-empty string"),
    (_line(mode="fast"), "mode: must be one of"),
    (_line(fidelity="soft"), "fidelity: must be one of"),
    (_line(event_loop="auto"), "event_loop: must be one of"),
    (_line(priority="rt"), "priority: must be one of"),
    (_line(devices={"amp1": ["127.0.0.1", 1]}), "devices: only with a profile"),
    (_line(profile="p", devices={"amp1": ["127.0.0.1"]}), "devices.amp1: must be [host, port]"),
    (_line(profile="p", devices={"amp1": ["127.0.0.1", 70000]}), "devices.amp1 port"),
    (_line(profile="p", devices=[]), "devices: must be an object"),
])
def test_a_line_that_is_not_a_ready_line_is_refused_naming_what_is_wrong(line, says):
    with pytest.raises(ValueError) as err:
        EmulatorReady.from_line(line)
    assert says in str(err.value)


def test_it_cannot_be_built_wrong_either():
    with pytest.raises(ValueError, match="plant_engine"):
        EmulatorReady(**{**BASE, "plant_engine": "auto"})
    r = EmulatorReady(**BASE)
    with pytest.raises(AttributeError):
        r.port = 1  # frozen
