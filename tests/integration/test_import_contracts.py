"""The import contracts of pyproject.toml's [tool.importlinter]: the layers, and no circle.

brakebench maps its top-level folders onto one namespace (``control/`` is
``brakebench.control``), which import-linter cannot walk in the source tree; the test copies
the sources into the installed layout (``brakebench/control/...``) and lints that copy.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _installed_layout(dest: Path) -> Path:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for package, folder in sorted(cfg["package-dir"].items()):
        target = dest.joinpath(*package.split("."))
        if package == "brakebench":
            shutil.copytree(ROOT / folder, target, ignore=ignore)
        else:
            shutil.copytree(ROOT / folder, target, ignore=ignore, dirs_exist_ok=True)
    return dest


def test_the_layers_hold_and_no_module_imports_in_a_circle(tmp_path):
    tree = _installed_layout(tmp_path / "site")
    lint = Path(sys.executable).with_name("lint-imports")
    run = subprocess.run([str(lint), "--no-cache", str(ROOT / "pyproject.toml")],
                         cwd=tree, env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "0 broken" in run.stdout
