"""The browser page (plain JS + SVG, no build step), shipped as package data.

:func:`directory` is where the files are — the source tree's ``web/`` in a checkout or an
editable install, the installed package in a wheel — for the service to mount.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

#: the page's files (package data in pyproject.toml lists the same patterns)
FILES = ("index.html", "app.js", "fme.js", "shapes.js", "style.css", "favicon.svg")


def directory() -> Path:
    """The folder holding :data:`FILES` (always a real directory: wheels install unzipped)."""
    return Path(str(resources.files(__name__)))
