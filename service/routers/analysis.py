"""Analysis for the page: reference forces and β at a pose, the β map over a volume.

One pose (``GET /fme``) is cheap and open like the other reads. Many points (``POST /fme``)
and the β map cost seconds of CPU: they need the access token and run in the analysis worker
process with an admission limit (:mod:`brakebench.service.heavywork`), so they never delay
the e-stop or the page's polls."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
from brakebench.control.design import BUILTIN_DESIGNS, Design, design_from_dict, load_design
from brakebench.control.fme import LABELS, fme_at_points, local_indices, region_containing
from brakebench.control.kinematics import Status, handle_position
from brakebench.control.workspace import BUILTIN_WORKSPACES, points_from_spec
from fastapi import APIRouter, Depends, Query, Request, Response

from ..apiroute import ApiRoute
from ..auth import require_token
from ..schemas import FmePoint

router = APIRouter(route_class=ApiRoute, prefix="/api/analysis", tags=["analysis"])

MAX_MAP_POINTS = 40_000


def _design(request: Request, spec: str | dict) -> Design:
    if isinstance(spec, dict):
        try:
            return design_from_dict(spec)
        except ValueError as exc:
            raise ValueError(f"design: {exc}") from None
    if spec == "current":
        return request.app.state.limits.design
    if spec not in BUILTIN_DESIGNS:
        raise ValueError(f"design: must be 'current', one of {list(BUILTIN_DESIGNS)} or a design "
                         f"object, got {spec!r}")
    return load_design(spec)


def _flags(st: int) -> list[str]:
    return [f.name.lower() for f in Status if f and st & f]


def _joints(design: Design, theta: np.ndarray) -> dict[str, list[float]]:
    l1, l2, l3, l4, l5 = design.l_m
    t1, t2, t3, t4 = (float(v) for v in theta)
    a = [l1 * math.cos(t1), l1 * math.sin(t1)]
    b = [l2 * math.cos(t2), l2 * math.sin(t2)]
    c = [a[0] + l3 * math.cos(t1 + t3), a[1] + l3 * math.sin(t1 + t3)]
    p = handle_position(design, theta[None, :])[0].tolist()
    return {"O": [0.0, 0.0], "A": a, "B": b, "C": c, "P": p}


def fme_report(design: Design, points: np.ndarray, fd: np.ndarray | None = None) -> list[dict]:
    f = fme_at_points(design, points)
    P_a, P_f = local_indices(f.regions.beta_rad)
    out = []
    for i in range(points.shape[0]):
        st = int(f.status[i])
        reachable = not st & 0b111
        item: dict[str, Any] = {
            "point_m": points[i].tolist(), "status": st, "flags": _flags(st), "valid": st == 0,
        }
        if reachable:
            item["theta_rad"] = f.theta[i].tolist()
            item["joints_m"] = _joints(design, f.theta[i])
            item["forces"] = [{"label": LABELS[j], "unit": f.unit_forces[i, j].tolist()}
                              for j in range(8)]
            item["regions"] = [
                {"from": LABELS[int(f.regions.order[i, j])],
                 "to": LABELS[int(f.regions.order[i, (j + 1) % 8])],
                 "start_rad": float(f.regions.start_rad[i, j]),
                 "beta_rad": float(f.regions.beta_rad[i, j])} for j in range(8)]
            item["P_a"], item["P_f_rad"] = float(P_a[i]), float(P_f[i])
            if fd is not None and np.hypot(*fd) > 0:
                ang = math.atan2(fd[1], fd[0])
                reg = f.regions
                one = type(reg)(reg.order[i:i + 1], reg.start_rad[i:i + 1], reg.beta_rad[i:i + 1])
                item["fd_region"] = int(region_containing(one, np.array([ang]))[0])
                # Pseudo friction cone: the region opposite the one holding F_d (paper §5.2);
                # the reference forces come in ± pairs, so it is the region holding F_d + π.
                item["pfc_region"] = int(region_containing(one, np.array([ang + math.pi]))[0])
        out.append(item)
    return out


@router.get("/fme", summary="Reference forces, regions β, P_a, P_f at one handle position")
def fme_get(request: Request, x_m: float = Query(..., ge=-2, le=2, allow_inf_nan=False),
            y_m: float = Query(..., ge=-2, le=2, allow_inf_nan=False),
            design: str = Query("current", max_length=40),
            fd_x_n: float | None = Query(None, ge=-1e9, le=1e9, allow_inf_nan=False),
            fd_y_n: float | None = Query(None, ge=-1e9, le=1e9, allow_inf_nan=False)) -> dict:
    if (fd_x_n is None) != (fd_y_n is None):
        raise ValueError(f"{'fd_y_n' if fd_y_n is None else 'fd_x_n'}: F_d needs both "
                         "fd_x_n and fd_y_n (N, each in [-1e9, 1e9]), or neither")
    d = _design(request, design)
    fd = np.array([fd_x_n, fd_y_n]) if fd_x_n is not None and fd_y_n is not None else None
    return fme_report(d, np.array([[x_m, y_m]]), fd)[0]


def _json(body: bytes) -> Response:
    return Response(body, media_type="application/json")


@router.post("/fme", summary="The same at many points, for a design given inline (token)",
             dependencies=[Depends(require_token)], response_model=list[dict],
             responses={429: {"description": "analysis busy; retry (Retry-After)"}})
async def fme_post(body: FmePoint, request: Request) -> Response:
    d = _design(request, body.design)
    return _json(await request.app.state.heavy.run(
        fme_report, d, np.asarray(body.points_m, dtype=float),
        np.asarray(body.fd_n) if body.fd_n else None))


@lru_cache(maxsize=16)
def _beta_map(design_key: str, design: Design, x0: float, x1: float, y0: float, y1: float,
              nx: int, ny: int) -> dict:
    pts = points_from_spec({"kind": "rect", "x_m": [x0, x1], "y_m": [y0, y1], "nx": nx, "ny": ny})
    f = fme_at_points(design, pts)
    _, P_f = local_indices(f.regions.beta_rad)
    beta_min = np.min(f.regions.beta_rad, axis=1)
    valid = f.status == 0
    return {
        "design": design_key, "x_m": [x0, x1], "y_m": [y0, y1], "nx": nx, "ny": ny,
        "order": "x-major: index = ix * ny + iy",
        "P_f_rad": [float(v) if ok else None for v, ok in zip(P_f, valid, strict=True)],
        "beta_min_rad": [float(v) if ok else None for v, ok in zip(beta_min, valid, strict=True)],
        "invalid": int((~valid).sum()),
    }


def _workspace_map(d: Design, workspace: str) -> dict:
    pts = points_from_spec(BUILTIN_WORKSPACES[workspace])
    rep = fme_at_points(d, pts)
    _, P_f = local_indices(rep.regions.beta_rad)
    valid = rep.status == 0
    return {"design": d.name, "workspace": workspace, "points_m": pts.tolist(),
            "P_f_rad": [float(v) if ok else None for v, ok in zip(P_f, valid, strict=True)],
            "invalid": int((~valid).sum())}


@router.get("/beta-map", summary="Largest region β (P_f) over a rectangle or a built-in volume "
                                 "(token)",
            dependencies=[Depends(require_token)], response_model=dict,
            responses={429: {"description": "analysis busy; retry (Retry-After)"}})
async def beta_map(request: Request, design: str = Query("current", max_length=40),
             x0_m: float = Query(0.05, ge=-2, le=2, allow_inf_nan=False),
             x1_m: float = Query(0.55, ge=-2, le=2, allow_inf_nan=False),
             y0_m: float = Query(-0.35, ge=-2, le=2, allow_inf_nan=False),
             y1_m: float = Query(0.35, ge=-2, le=2, allow_inf_nan=False),
             nx: int = Query(51, ge=2, le=400), ny: int = Query(71, ge=2, le=400),
             workspace: str | None = Query(None, max_length=40)) -> Response:
    d = _design(request, design)
    heavy = request.app.state.heavy
    if workspace is not None:
        if workspace not in BUILTIN_WORKSPACES:
            raise ValueError(f"workspace: must be one of {list(BUILTIN_WORKSPACES)}, "
                             f"got {workspace[:40]!r}")
        return _json(await heavy.run(_workspace_map, d, workspace))
    if x1_m <= x0_m or y1_m <= y0_m:
        raise ValueError("x1_m: the rectangle needs x0_m < x1_m and y0_m < y1_m")
    if nx * ny > MAX_MAP_POINTS:
        raise ValueError(f"nx: nx*ny must be at most {MAX_MAP_POINTS}, got {nx * ny}")
    return _json(await heavy.run(_beta_map, d.name + repr(d.l_m) + repr(d.k), d, x0_m, x1_m,
                                 y0_m, y1_m, nx, ny))
