"""Strict JSON for documents: the one reader of the command line and the service.

``json.loads`` lets the last of two equal keys win (a second ``"walls": []`` silently removes
the walls) and recurses once per level of nesting (3 000 levels: a ``RecursionError``). Here a
key given twice in one object is refused naming the key, and a document nested deeper than
:data:`MAX_DEPTH` levels is refused before it is parsed; the error is
:class:`~brakebench.control.experiment.ExperimentError` (a ``ValueError``), one line. Parsing
text is no I/O; :func:`read_document` reads a file for the command line.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from .experiment import ExperimentError

#: levels of objects and arrays; a document needs about 8 (hand → segments → path → points)
MAX_DEPTH = 64

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_OPEN = np.zeros(256, dtype=np.int8)
_OPEN[[ord("["), ord("{")]] = 1
_OPEN[[ord("]"), ord("}")]] = -1


def nesting_depth(raw: bytes) -> int:
    """The deepest level of ``[``/``{`` in JSON text, strings left out (no parsing)."""
    steps = _OPEN[np.frombuffer(_STRING.sub(b"", raw), dtype=np.uint8)]
    steps = steps[steps != 0].astype(np.int64)  # the brackets alone
    return max(0, int(np.cumsum(steps).max())) if steps.size else 0


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ExperimentError(k if k.strip() else "body",
                                  f"duplicate key {k[:60]!r} in one JSON object (each key may "
                                  "appear once; the last would silently replace the first)")
        out[k] = v
    return out


def loads_document(raw: str | bytes) -> Any:
    """Parse JSON text strictly (see the module docstring). A syntax error or too deep a
    nesting is an error of field ``body``, a duplicate key one of the key."""
    data = raw.encode("utf-8", "surrogatepass") if isinstance(raw, str) else bytes(raw)
    depth = nesting_depth(data)
    if depth > MAX_DEPTH:
        raise ExperimentError("body", f"nested {depth} levels deep; at most {MAX_DEPTH} levels "
                              "of objects and arrays")
    try:
        return json.loads(data, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise ExperimentError("body", f"not valid JSON ({exc.msg} at line {exc.lineno} column "
                              f"{exc.colno})") from None
    except UnicodeDecodeError as exc:
        raise ExperimentError("body", f"not UTF-8 text ({exc.reason} at byte {exc.start})"
                              ) from None
    except RecursionError:  # not reached below MAX_DEPTH; one line all the same
        raise ExperimentError("body", f"nested too deep; at most {MAX_DEPTH} levels of objects "
                              "and arrays") from None


def read_document(path: str | Path) -> Any:
    """A JSON document file, strictly: ``ValueError`` ``PATH: why`` in one line (``walls:
    duplicate key …`` naming the key); an unreadable file is the ``OSError``."""
    p = Path(path)
    try:
        return loads_document(p.read_bytes())
    except ExperimentError as exc:
        raise ValueError(f"{path}: {exc.reason if exc.field == 'body' else exc}") from None
