"""Short real lockstep runs (``brakebench run``: bench process + emulator) for the report and
replay tests."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"


def short_doc(follow_s: float = 0.6) -> dict:
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = follow_s  # a short follow keeps tests fast
    return doc


def run_doc(doc: dict, data_dir: Path, *argv: str) -> dict:
    """Run ``doc`` with ``brakebench run`` and return its summary (asserting it completed)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    p = data_dir / f"doc-{len(list(data_dir.glob('doc-*.json')))}.json"
    p.write_text(json.dumps(doc))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["run", str(p), "--data-dir", str(data_dir), "--summary-json", *argv])
    out = buf.getvalue()
    assert rc == 0, out
    return json.loads(out.strip().splitlines()[-1])
