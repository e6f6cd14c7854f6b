"""One import namespace: the wheel installs the single top-level package ``brakebench`` (the
project's folders control/, device/, emulator/, runtime/, service/ and web/ are its subpackages),
so brakebench installs beside python-control, whose import name is ``control``.

The wheel is built from a copy of the sources (no network, no build isolation) and unpacked; the
service then serves the page from the unpacked wheel alone."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from brakebench import web

ROOT = Path(__file__).resolve().parents[2]
META = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: names that would collide with other distributions if they were top-level packages
GENERIC = ("control", "device", "emulator", "runtime", "service", "web", "cli")

SERVE = r"""
import json, sys
from pathlib import Path
site = Path(sys.argv[1]).resolve()
from brakebench import service, web
from brakebench.service.app import WEB_DIR, create_app
from brakebench.service.config import ServiceConfig
from fastapi.testclient import TestClient

def no_bench(cfg):
    raise AssertionError("the static files need no bench")

app = create_app(ServiceConfig(data_dir=Path(sys.argv[2]), token="t" * 24), no_bench)
c = TestClient(app, base_url="http://localhost")  # no lifespan: the static mount alone
out = {"service": service.__file__, "web": web.__file__, "web_dir": str(WEB_DIR),
       "in_site": all(Path(p).resolve().is_relative_to(site)
                      for p in (service.__file__, web.__file__, WEB_DIR))}
for name in web.FILES:
    r = c.get("/ui/" + name)
    out[name] = [r.status_code, r.content.decode()]
r = c.get("/ui/")
out["/ui/"] = [r.status_code, r.content.decode()]
print(json.dumps(out))
"""

# Imports every module of brakebench, then reports what python-control and sys.modules hold.
# Imports every module of every package pyproject.toml lists (pkgutil cannot walk into the
# mapped folders of an editable install), then reports what python-control and sys.modules hold.
IMPORT_ALL = r"""
import importlib, json, pkgutil, sys
mods = []
for pkg in PACKAGES:
    mod = importlib.import_module(pkg)
    mods.append(pkg)
    for m in pkgutil.iter_modules(mod.__path__, pkg + "."):
        if not m.ispkg and not m.name.endswith("__main__"):
            importlib.import_module(m.name)
            mods.append(m.name)
import control
print(json.dumps({
    "modules": mods,
    "control_file": control.__file__,
    "has_tf": hasattr(control, "tf"),
    "generic_loaded": sorted(n for n in sys.modules if n.split(".")[0] in GENERIC
                             and not n.startswith("control")),
    "bb_control": sys.modules["brakebench.control"].__file__,
}))
""".replace("GENERIC", repr(GENERIC))
IMPORT_ALL = IMPORT_ALL.replace("PACKAGES", repr(META["tool"]["setuptools"]["packages"]))


def _neutral_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return env


def _copy_sources(dst: Path) -> None:
    """pyproject.toml, its readme and license files and the folders its package-dir maps, without
    caches or build output."""
    folders = sorted(set(META["tool"]["setuptools"]["package-dir"].values()))
    assert "web" in folders and "control" in folders
    dst.mkdir()
    project = META["project"]
    for f in ["pyproject.toml", project["readme"], *project.get("license-files", [])]:
        shutil.copy2(ROOT / f, dst / f)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for t in folders:
        shutil.copytree(ROOT / t, dst / t, ignore=skip)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    src, dist = tmp / "src", tmp / "dist"
    _copy_sources(src)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "--no-index", "-q", str(src), "-w", str(dist)],
                   check=True, capture_output=True, timeout=180)
    (whl,) = dist.glob("brakebench-*.whl")
    return whl


def test_wheel_has_one_top_level_package(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        (top_level,) = [n for n in names if n.endswith(".dist-info/top_level.txt")]
        assert z.read(top_level).decode().split() == ["brakebench"]
        (record,) = [n for n in names if n.endswith(".dist-info/RECORD")]
        rows = z.read(record).decode().splitlines()
    tops = {row.split(",")[0].split("/")[0] for row in rows if row}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"brakebench"}
    for sub in ("control", "device", "emulator", "runtime", "service", "web", "cli"):
        assert f"brakebench/{sub}/__init__.py" in names, sub
    assert "brakebench/control/designs/after.json" in names


def test_wheel_carries_the_page_and_the_service_serves_it(wheel, tmp_path):
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for name in web.FILES:
            assert f"brakebench/web/{name}" in names, sorted(n for n in names if "/web/" in n)
            assert z.read(f"brakebench/web/{name}") == (web.directory() / name).read_bytes()
        z.extractall(site)

    env = _neutral_env()
    env["PYTHONPATH"] = str(site)  # the unpacked wheel, not the source tree
    run = subprocess.run([sys.executable, "-c", SERVE, str(site), str(tmp_path / "data")],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["in_site"], out
    web_site = site / "brakebench" / "web"
    for name in web.FILES:
        status, body = out[name]
        assert status == 200, name
        assert body == (web_site / name).read_text(), name
    assert out["/ui/"] == [200, (web_site / "index.html").read_text()]


def test_python_control_and_brakebench_coexist(tmp_path):
    """With python-control installed (a test dependency), every brakebench module imports and
    ``import control`` is still python-control; no generic top-level name is created."""
    run = subprocess.run([sys.executable, "-c", IMPORT_ALL], cwd=tmp_path, env=_neutral_env(),
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert "brakebench.control.kinematics" in out["modules"]
    assert "brakebench.service.app" in out["modules"]
    assert out["has_tf"], out  # python-control's transfer-function constructor
    assert Path(out["control_file"]).parent.name == "control"
    assert Path(out["control_file"]).resolve().parent != ROOT / "control", out["control_file"]
    assert "site-packages" in Path(out["control_file"]).parts, out["control_file"]
    assert Path(out["bb_control"]).resolve().parent == ROOT / "control"
    assert out["generic_loaded"] == []


@pytest.mark.parametrize("argv", [
    [sys.executable, "-m", "brakebench", "--version"],
    [sys.executable, "-m", "brakebench.emulator", "--help"],
    [sys.executable, "-m", "brakebench.device.registers"],
    [str(Path(sys.executable).parent / "brakebench"), "--help"],
])
def test_entry_points_start(argv, tmp_path):
    run = subprocess.run(argv, cwd=tmp_path, env=_neutral_env(), capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip()


def test_bench_process_starts(tmp_path, monkeypatch):
    """``python -m brakebench.runtime.benchproc``, as the service spawns it, from a neutral cwd."""
    from brakebench.runtime.client import BenchClient

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("PYTHONPATH", raising=False)
    c = BenchClient.spawn(rig="fake", data_dir=tmp_path / "data", realtime=False)
    try:
        assert c.status()["state"] == "idle"
    finally:
        c.close()


def test_emulator_process_starts(tmp_path, monkeypatch):
    """``spawn_emulator_process`` runs ``python -m brakebench.emulator`` (from a neutral cwd, so a
    source folder named ``emulator`` cannot stand in for the package)."""
    from brakebench.emulator.server import spawn_emulator_process

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("PYTHONPATH", raising=False)
    with spawn_emulator_process(mode="lockstep") as emu:
        assert emu.port > 0
