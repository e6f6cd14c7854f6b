"""Log download: CSV, Parquet, the raw Arrow stream, and the metadata (document, software
version, design, profile). Only finished experiments; an incomplete log says so
(``X-Brakebench-Complete: false`` and ``complete: false`` in the metadata).

Logs are research data: every download needs the access token, as a header or ``?token=``
(see :mod:`brakebench.service.auth`); without it 401 before anything is looked up."""

from __future__ import annotations

from typing import Any

import pyarrow.parquet as pq
from brakebench.runtime.logwriter import arrow_chunks, csv_chunks, dictionary_metadata
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse

from brakebench import __version__

from .. import deps
from ..apiroute import CONFLICT, ApiRoute
from ..auth import require_download_token
from ..bench import BenchGateway, BenchRefused
from ..logfiles import convert, convert_bytes, locate, read_stream_tables, source_batches, with_meta

router = APIRouter(route_class=ApiRoute, prefix="/api/experiments", tags=["logs"],
                   dependencies=[Depends(require_download_token)],
                   responses={401: {"description": "missing or wrong access token"}})
FORMATS = ("csv", "parquet", "arrow", "meta.json")

MEDIA = {"csv": "text/csv", "parquet": "application/vnd.apache.parquet",
         "arrow": "application/vnd.apache.arrow.stream"}


def _meta(request: Request, rec: dict[str, Any], complete: bool, files: dict) -> dict[str, Any]:
    cfg = request.app.state.config
    return {
        "experiment": {k: rec[k] for k in ("id", "name", "status", "reason", "created_at",
                                           "started_at", "ended_at")},
        "summary": rec["summary"],
        "document": rec["doc"],
        "run_document": rec["run_doc"],
        "software_version": __version__,
        "design": request.app.state.limits.design.to_dict(),
        "profile": cfg.profile,
        "rig": cfg.rig,
        "complete": complete,
        "files": {k: [p.name for p in v] for k, v in files.items()},
        **dictionary_metadata(),  # columns: unit and meaning; codes of the integer columns
    }


def _files(request: Request, eid: str, bench: BenchGateway) -> dict:
    try:
        reported = bench.call("log_files", eid)
    except (BenchRefused, ValueError, KeyError):
        reported = None  # e.g. a bench process started after a restart does not know this run
    return locate(request.app.state.config.data_dir / "logs" / eid, reported)


@router.get("/{eid}/log.{fmt}",
            summary="Download the full-rate log: csv, parquet, arrow or meta.json (token)",
            description="Needs the access token: `Authorization: Bearer <token>` or "
                        "`?token=<token>` (for a plain link). Missing or wrong: 401, nothing "
                        "served. Queued or running: 409. An interrupted run's log is what was "
                        "flushed, served as `*.partial.*` with `X-Brakebench-Complete: false`.",
            responses={**CONFLICT, 200: {"content": {m: {} for m in MEDIA.values()}}})
def download(eid: deps.ExperimentId, fmt: str, request: Request, store: deps.StoreDep,
             bench: deps.BenchDep):
    if fmt not in FORMATS:
        raise ValueError(f"fmt: must be one of {', '.join(FORMATS)}, got {fmt[:40]!r}")
    rec = store.get(eid)
    if rec["status"] in ("queued", "running"):
        raise HTTPException(409, f"experiment {eid} is {rec['status']}; its log is not finished")
    files = _files(request, eid, bench)
    complete = rec["status"] in ("completed", "stopped", "cancelled") and bool(
        files["parquet"] or files["csv"])
    headers = {"X-Brakebench-Complete": "true" if complete else "false"}
    if fmt == "meta.json":
        return JSONResponse(_meta(request, rec, complete, files), headers=headers)
    if fmt == "arrow":
        if len(files["arrow"]) == 1 and not files["parquet"]:  # a run's segment as written
            return FileResponse(files["arrow"][0], media_type=MEDIA["arrow"], headers=headers,
                                filename=f"{eid}.arrows")
        src = source_batches(files)  # the Parquet, or several segments: one stream
        if src is None:
            raise HTTPException(404, f"experiment {eid} has no Arrow log")
        schema = with_meta(src[0], _meta(request, rec, complete, files))
        return _streamed(arrow_chunks(schema, src[1]), "arrow", f"{eid}.arrows", headers)
    name = f"{eid}.{fmt}"
    log_dir = request.app.state.config.data_dir / "logs" / eid
    if fmt == "csv" and not (complete and files["csv"]):
        # converted from the Parquet (or what was flushed) as it is sent: no file is written
        src = source_batches(files)
        if src is None:
            raise HTTPException(404, f"experiment {eid} has no log "
                                     f"({rec['status']}: {rec['reason']})")
        return _streamed(csv_chunks(*src), "csv", name if complete else f"{eid}.partial.csv",
                         headers)
    if complete and fmt == "parquet" and files["parquet"]:
        # once per run: a copy with the metadata in the Parquet schema (key b"brakebench")
        dest = log_dir / "download-complete.parquet"
        if not dest.exists():
            convert(pq.read_table(files["parquet"][0]), "parquet", dest,
                    _meta(request, rec, complete, files))
        return FileResponse(dest, media_type=MEDIA[fmt], headers=headers, filename=name)
    if complete and files[fmt]:
        return FileResponse(files[fmt][0], media_type=MEDIA[fmt], headers=headers, filename=name)
    # not produced by the bench (incomplete run, or produced on demand): convert what was flushed
    table = read_stream_tables(files["arrow"])
    if table is None and files["parquet"]:  # a run that ended without completing: its Parquet
        table = pq.read_table(files["parquet"][0])
    if table is None:
        if files[fmt]:
            return FileResponse(files[fmt][0], media_type=MEDIA[fmt], headers=headers,
                                filename=name)
        raise HTTPException(404, f"experiment {eid} has no log "
                                 f"({rec['status']}: {rec['reason']})")
    tag = "complete" if complete else "partial"
    dest = log_dir / f"download-{tag}.{fmt}"
    filename = name if complete else f"{eid}.partial.{fmt}"
    meta = _meta(request, rec, complete, files)
    try:
        convert(table, fmt, dest, meta)
    except OSError:  # no room for the converted copy (a full disk): send it from memory
        body = convert_bytes(table, fmt, meta)
        return Response(body, media_type=MEDIA[fmt], headers={
            **headers, "Content-Disposition": f'attachment; filename="{filename}"'})
    return FileResponse(dest, media_type=MEDIA[fmt], headers=headers, filename=filename)


def _streamed(chunks, fmt: str, filename: str, headers: dict) -> StreamingResponse:
    return StreamingResponse(chunks, media_type=MEDIA[fmt], headers={
        **headers, "Content-Disposition": f'attachment; filename="{filename}"'})
