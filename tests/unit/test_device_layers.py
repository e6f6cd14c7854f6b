"""The register-map modules import strictly downwards: signals <- codec <- spancodec <- regmap
<- registers. A module imports none above it, not even lazily inside a function."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LAYERS = ("signals", "codec", "spancodec", "regmap", "registers")
#: What each module may import of the register-map modules (itself and those below it).
BELOW = {m: set(LAYERS[: i + 1]) for i, m in enumerate(LAYERS)}

LOADED = """
import importlib, json, sys
importlib.import_module(sys.argv[1])
print(json.dumps(sorted(m.rsplit(".", 1)[1] for m in sys.modules
                        if m.startswith("brakebench.device."))))
"""

SPANCODEC_FIRST = """
import json, sys
import brakebench.device.spancodec as sc
before = "brakebench.device.registers" in sys.modules
from brakebench.device import registers as R
m = R.DEFAULT_MAP
cmd = R.Command(enable=True, heartbeat=7, current_a=(0.5, 0.0, 1.25, 2.0))
(sp,) = m.input_spans()
codec = m.span_codec(sp, "input")
words = codec.encode([i + 1 for i in range(len(codec.names))])
blocks = {sp.unit_id: (sp.address, words)}
print(json.dumps({
    "before": before,
    "is_span_codec": isinstance(codec, sc.SpanCodec),
    "packed": [[u, a, list(w)] for u, (a, w) in R.pack_command(cmd, m).items()],
    "generic": [[u, a, list(w)] for u, (a, w) in R.pack_command_generic(cmd, m).items()],
    "inputs_ok": R.unpack_inputs(blocks, m) == R.unpack_inputs_generic(blocks, m),
}))
"""


def _run(code: str, *args: str, cwd: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, env=env,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    return run.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("module", LAYERS)
def test_a_fresh_import_loads_only_the_layers_below(module, tmp_path) -> None:
    loaded = set(json.loads(_run(LOADED, f"brakebench.device.{module}", cwd=tmp_path)))
    assert module in loaded
    assert loaded & set(LAYERS) <= BELOW[module], sorted(loaded - BELOW[module])


def test_spancodec_imported_first_works_without_registers(tmp_path) -> None:
    out = json.loads(_run(SPANCODEC_FIRST, cwd=tmp_path))
    assert out["before"] is False  # spancodec alone does not pull in registers
    assert out["is_span_codec"]
    assert out["packed"] == out["generic"]
    assert [(u, a, len(w)) for u, a, w in out["packed"]] == [(1, 0, 6)]
    assert out["inputs_ok"]


def _imports(tree: ast.Module) -> set[str]:
    """Register-map modules named by any import of the tree, at module level or inside a
    function; imports under ``if TYPE_CHECKING:`` (hints only) do not count."""
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
            and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"
            for n in ast.walk(node)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom):
            pkg = "brakebench.device" if node.level == 1 else ""
            mod = ".".join(p for p in (pkg, node.module) if p)
            names = [mod, *(f"{mod}.{a.name}" for a in node.names)]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n.split(".")[2] for n in names if n.startswith("brakebench.device.")}
    return out & set(LAYERS)


@pytest.mark.parametrize("module", LAYERS)
def test_no_import_points_upwards(module) -> None:
    tree = ast.parse((ROOT / "device" / f"{module}.py").read_text())
    assert _imports(tree) <= BELOW[module], sorted(_imports(tree) - BELOW[module])


def test_the_import_scanner_sees_lazy_imports() -> None:
    tree = ast.parse("def f():\n    from .registers import X\n"
                     "if TYPE_CHECKING:\n    from .regmap import RegisterMap\n")
    assert _imports(tree) == {"registers"}
    tree = ast.parse("from brakebench.device import codec\nimport brakebench.device.regmap\n"
                     "from . import signals\nfrom .spancodec import SpanCodec\n")
    assert _imports(tree) == {"codec", "regmap", "signals", "spancodec"}
