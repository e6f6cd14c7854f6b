"""SQL over every experiment's log at once (DuckDB, embedded).

The layout is the one the bench writes (:mod:`brakebench.runtime.logwriter`), read as it is::

    DATA/logs/<experiment_id>/telemetry.parquet   one row per control cycle
    DATA/logs/<experiment_id>/summary.json        the experiment's summary
    DATA/logs/<experiment_id>/meta.json           its document, rate, mode and numerics

Two views:

* ``cycles``: every ``logs/*/telemetry.parquet`` (the columns of ``docs/guide/logs.md``) plus
  ``experiment_id``, the name of the file's directory. Logs without a telemetry.parquet (a run
  killed before it ended) are not in it until the service or ``finalize`` has converted them.
* ``experiments``: one row per ``logs/*/summary.json``: ``experiment_id``, the summary's
  figures, and from meta.json the experiment's ``name``, ``design`` (its name) and ``rate_hz``.

Any engine that reads Parquet with a glob reads the same files: DuckDB on object storage
``read_parquet('s3://BUCKET/data/logs/*/telemetry.parquet', filename = true)``, Spark
``spark.read.parquet("s3://BUCKET/data/logs/*/telemetry.parquet")`` with the experiment id
from ``input_file_name()`` (the directory before the file name).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pyarrow as pa

from .logwriter import _schema

SUMMARY_FIELDS: tuple[tuple[str, pa.DataType], ...] = (
    ("status", pa.string()), ("reason", pa.string()), ("controller", pa.string()),
    ("duration_s", pa.float64()), ("max_gamma_deg", pa.float64()), ("stuck_s", pa.float64()),
    ("stuck_moving_s", pa.float64()), ("max_penetration_m", pa.float64()),
    ("distance_along_wall_m", pa.float64()), ("achieved_rate_hz", pa.float64()),
    ("cycles", pa.int64()), ("overruns", pa.int64()), ("mode", pa.string()),
    ("started_at", pa.float64()), ("ended_at", pa.float64()), ("wall_time_s", pa.float64()),
)
META_FIELDS: tuple[tuple[str, pa.DataType], ...] = (
    ("name", pa.string()), ("design", pa.string()), ("rate_hz", pa.float64()),
    ("transport", pa.string()),
)


class QueryError(ValueError):
    """A query DuckDB refused (the message is its first line)."""


def _read_json(p: Path) -> dict:
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return d if isinstance(d, dict) else {}


def experiments_table(logs: Path) -> pa.Table:
    rows: list[dict[str, Any]] = []
    for s in sorted(logs.glob("*/summary.json")):
        summ, meta = _read_json(s), _read_json(s.with_name("meta.json"))
        exp = meta.get("experiment") or {}
        design = exp.get("design")
        row = {"experiment_id": s.parent.name}
        for k, typ in SUMMARY_FIELDS:
            v = summ.get(k)
            if typ == pa.float64() and v is not None:
                v = float(v)
            elif typ == pa.int64() and not isinstance(v, int):
                v = None
            elif typ == pa.string() and v is not None:
                v = str(v)
            row[k] = v
        row.update(name=exp.get("name"),
                   design=design.get("name", "custom") if isinstance(design, dict) else design,
                   rate_hz=float(meta["rate_hz"]) if isinstance(meta.get("rate_hz"), int | float)
                   else None,
                   transport=(meta.get("numerics") or {}).get("transport"))
        rows.append(row)
    schema = pa.schema([("experiment_id", pa.string()), *SUMMARY_FIELDS, *META_FIELDS])
    return pa.Table.from_pylist(rows, schema=schema)


def connect(data_dir: str | Path):
    """A DuckDB connection with the ``cycles`` and ``experiments`` views over ``DATA/logs``."""
    import duckdb

    logs = Path(data_dir) / "logs"
    con = duckdb.connect(":memory:")
    files = sorted(logs.glob("*/telemetry.parquet"))
    if files:
        glob = str(logs / "*" / "telemetry.parquet").replace("'", "''")
        con.execute(
            "CREATE VIEW cycles AS SELECT * EXCLUDE (filename), "
            "regexp_extract(filename, '([^/\\\\]+)[/\\\\]telemetry\\.parquet$', 1) "
            f"AS experiment_id FROM read_parquet('{glob}', filename = true, "
            "union_by_name = true)")
    else:
        from brakebench.control.loopstate import LOG_COLUMNS

        empty = _schema(LOG_COLUMNS).empty_table().append_column(
            "experiment_id", pa.array([], pa.string()))
        con.register("_cycles_empty", empty)
        con.execute("CREATE VIEW cycles AS SELECT * FROM _cycles_empty")
    con.register("_experiments", experiments_table(logs))
    con.execute("CREATE VIEW experiments AS SELECT * FROM _experiments")
    return con


def query(data_dir: str | Path, sql: str) -> tuple[list[str], list[tuple]]:
    """(column names, rows) of ``sql``; :class:`QueryError` for SQL DuckDB refuses."""
    import duckdb

    if not isinstance(sql, str) or not sql.strip():
        raise QueryError("query: empty SQL")
    con = connect(data_dir)
    try:
        cur = con.execute(sql)
        if cur.description is None:
            return [], []
        cols = [d[0] for d in cur.description]
        return cols, cur.fetchall()
    except duckdb.Error as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise QueryError(f"query: {first}") from None
    finally:
        con.close()


def jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, int | float | str | bool) or v is None:
        return v
    return str(v)
