"""The page ships in the wheel: build one from a copy of the sources (no network, no build
isolation), check that web/'s files are inside and unchanged, then serve from the unpacked wheel
alone and check that the service hands out exactly those files."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import web

ROOT = Path(__file__).resolve().parent.parent

SERVE = r"""
import json, sys
from pathlib import Path
site = Path(sys.argv[1]).resolve()
import service, web
from service.app import WEB_DIR, create_app
from service.config import ServiceConfig
from fastapi.testclient import TestClient

def no_bench(cfg):
    raise AssertionError("the static files need no bench")

app = create_app(ServiceConfig(data_dir=Path(sys.argv[2]), token="t" * 24), no_bench)
c = TestClient(app)  # no lifespan: the static mount alone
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


def _copy_sources(dst: Path) -> None:
    """pyproject.toml, its readme and license files and the packages it lists, without caches
    or build output."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    include = meta["tool"]["setuptools"]["packages"]["find"]["include"]
    tops = sorted({p.rstrip("*").split(".")[0] for p in include})
    assert "web" in tops
    dst.mkdir()
    project = meta["project"]
    for f in ["pyproject.toml", project["readme"], *project.get("license-files", [])]:
        shutil.copy2(ROOT / f, dst / f)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for t in tops:
        shutil.copytree(ROOT / t, dst / t, ignore=skip)


def test_wheel_carries_the_page_and_the_service_serves_it(tmp_path):
    src, dist, site = tmp_path / "src", tmp_path / "dist", tmp_path / "site"
    _copy_sources(src)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "--no-index", "-q", str(src), "-w", str(dist)],
                   check=True, capture_output=True, timeout=180)
    (whl,) = dist.glob("brakebench-*.whl")
    with zipfile.ZipFile(whl) as z:
        names = set(z.namelist())
        for name in web.FILES:
            assert f"web/{name}" in names, sorted(n for n in names if n.startswith("web/"))
            assert z.read(f"web/{name}") == (web.directory() / name).read_bytes()
        assert "web/__init__.py" in names
        z.extractall(site)

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(site)  # the unpacked wheel, not the source tree
    run = subprocess.run([sys.executable, "-c", SERVE, str(site), str(tmp_path / "data")],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["in_site"], out
    for name in web.FILES:
        status, body = out[name]
        assert status == 200, name
        assert body == (site / "web" / name).read_text(), name
    assert out["/ui/"] == [200, (site / "web" / "index.html").read_text()]
