"""control.model: the one place of the enums, limits and field validators, and the wall's one
document form; the document modules around it import each other in one direction only."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest
from brakebench.control.design import Limits, design_from_dict
from brakebench.control.experiment import parse_experiment
from brakebench.control.model import enums, limits
from brakebench.control.model.scene import Wall, parse_wall
from brakebench.control.model.validators import ExperimentError, num
from hypothesis import given
from hypothesis import strategies as st

CONTROL = Path(__file__).resolve().parents[2] / "control"


def test_the_enum_tuples_are_their_members_values():
    assert enums.ENGINES == ("auto", "python", "compiled")
    assert enums.RESOLVED_ENGINES == ("python", "compiled")
    assert enums.Engine.AUTO == "auto" and "compiled" in enums.ENGINES
    for cls, values in ((enums.Integrator, enums.INTEGRATORS),
                        (enums.FidelityLevel, enums.FIDELITY_LEVELS),
                        (enums.EmulatorMode, enums.EMULATOR_MODES),
                        (enums.Transport, enums.TRANSPORTS),
                        (enums.Controller, enums.CONTROLLERS),
                        (enums.Priority, enums.PRIORITIES)):
        assert values == tuple(m.value for m in cls)
        assert all(type(v) is str for v in values)  # plain strings in messages and choices


@pytest.mark.parametrize("mode,default", [("realtime", 2.5e-4), ("lockstep", 1e-3)])
def test_plant_step_defaults_per_mode_and_checks_its_range(mode, default):
    assert limits.plant_step_s(None, mode) == limits.default_plant_step_s(mode) == default
    assert limits.plant_step_s(1e-4, mode) == 1e-4
    for bad in (0.0, 1e-8, 0.02, math.nan, True, "1e-4"):
        with pytest.raises(ValueError, match=r"^plant_step_s: must be in \[1e-07, 0.01\] s"):
            limits.plant_step_s(bad, mode)


def test_the_experiment_parser_takes_the_limits_ranges():
    lo, hi = limits.PLANT_STEP_RANGE_S
    assert parse_experiment({"duration_s": 1, "plant_step_s": hi}).plant_step_s == hi
    with pytest.raises(ExperimentError, match=r"^plant_step_s: must be a number in \[1e-07, "
                                              r"0.01\] s"):
        parse_experiment({"duration_s": 1, "plant_step_s": hi * 2})
    with pytest.raises(ExperimentError, match=r"^duration_s: must be a number in \(0, 86400\]"):
        parse_experiment({"duration_s": limits.DURATION_MAX_S * 2})
    k = limits.WALL_STIFFNESS_MAX_N_PER_M
    wall = {"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": k}
    assert parse_wall(wall).stiffness_n_per_m == k
    with pytest.raises(ExperimentError, match=r"^wall\.stiffness_n_per_m: must be a number in "
                                              r"\[0, 1e\+08\] N/m"):
        parse_wall({**wall, "stiffness_n_per_m": 2 * k})


def test_a_design_limit_may_only_lower_the_systems():
    assert Limits().wall_stiffness_max_n_per_m == limits.WALL_STIFFNESS_MAX_N_PER_M
    assert Limits().brake_current_max_a == (limits.BRAKE_CURRENT_MAX_DEFAULT_A,) * 4
    doc = {"l_m": [0.3, 0.2, 0.124, 0.291, 0.3]}
    with pytest.raises(ValueError, match=r"wall_stiffness_max_n_per_m: must be in \(0, 1e\+08\]"):
        design_from_dict({**doc, "limits": {"wall_stiffness_max_n_per_m": 2e8}})


def test_limits_doc_is_numbers_and_ranges():
    doc = limits.limits_doc()
    assert doc["wall_stiffness_max_n_per_m"] == limits.WALL_STIFFNESS_MAX_N_PER_M
    assert doc["control_rate_range_hz"] == list(limits.CONTROL_RATE_RANGE_HZ)
    for key, v in doc.items():
        assert key.count("_") >= 1
        if isinstance(v, list):
            assert len(v) == 2 and v[0] <= v[1], key
        else:
            assert isinstance(v, int | float) and not isinstance(v, bool), key


def test_num_names_the_field_and_the_range():
    with pytest.raises(ExperimentError) as e:
        num({"k": -1}, "k", "walls[2].", 0.0, 10.0, "N/m")
    assert e.value.field == "walls[2].k"
    assert str(e.value) == "walls[2].k: must be a number in [0, 10] N/m, got -1"
    assert num({}, "k", "", 0.0, 1.0, default=0.5) == 0.5


finite = st.floats(-2.0, 2.0, allow_nan=False)


@given(x=finite, y=finite, a=st.floats(-math.pi, math.pi), k=st.floats(0, 1e8),
       c=st.floats(0, 1e5))
def test_a_walls_document_form_reads_back_as_the_same_wall(x, y, a, k, c):
    w = parse_wall({"point_m": [x, y], "normal": [math.cos(a), math.sin(a)],
                    "stiffness_n_per_m": k, "damping_ns_per_m": c})
    doc = w.to_doc("w-1")
    assert doc.pop("id") == "w-1"
    back = parse_wall(doc)
    assert back.point_m == w.point_m and back.stiffness_n_per_m == k
    assert back.damping_ns_per_m == c
    assert all(math.isclose(p, q, abs_tol=1e-15) for p, q in zip(back.normal, w.normal,
                                                                    strict=True))
    assert isinstance(w, Wall) and all(isinstance(v, list) for v in (doc["point_m"],
                                                                     doc["normal"]))


def _imports(path: Path) -> set[str]:
    """The control modules ``path`` imports, at module level or inside a function."""
    pkg = path.parent.relative_to(CONTROL.parent).parts  # ("control",) or ("control", "model")
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = list(pkg[:len(pkg) - node.level + 1])
            mod = ".".join(base + ([node.module] if node.module else []))
            out.add(mod)
    return out


def test_the_document_modules_import_in_one_direction():
    """experiment → controller_settings, shapes, model.* → guide, errors: no module of these
    imports one that imports it back, at module level or inside a function."""
    files = [CONTROL / f"{m}.py" for m in ("experiment", "controller_settings", "shapes",
                                           "guide", "design", "errors")]
    files += sorted((CONTROL / "model").glob("*.py"))
    names = {".".join(f.relative_to(CONTROL.parent).with_suffix("").parts).removesuffix(
        ".__init__"): f for f in files}
    graph = {n: {m for m in _imports(f) if m in names} for n, f in names.items()}

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for m in graph[todo.pop()]:
                if m not in seen:
                    seen.add(m)
                    todo.append(m)
        return seen

    circles = sorted(n for n in graph if n in reach(n))
    assert circles == [], {n: sorted(graph[n]) for n in circles}
    assert "control.experiment" not in set().union(*graph.values())  # nothing imports it back
