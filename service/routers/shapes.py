"""The scene's shapes as resources: circles, polygons and guides (create, edit, delete).

The bodies are the experiment document's ``shapes`` entries (control/shapes.py), validated as
such and against the rig (stiffness limit, workspace): a 422 names the field, e.g.
``radius_m`` or ``path.points_m[2]``. A PATCH replaces the top-level fields it gives (a guide's
``path`` as a whole); the kind of a shape does not change.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Depends, HTTPException

from .. import deps
from ..apiroute import CONFLICT, ApiRoute
from ..auth import require_control
from ..errors import short
from ..scene import Scene, ShapeNotFound

router = APIRouter(route_class=ApiRoute, prefix="/api/scene/shapes", tags=["shapes"])

EXAMPLE = {"kind": "circle", "center_m": [0.32, 0.05], "radius_m": 0.02, "side": "outside",
           "stiffness_n_per_m": 1e6}
ShapeBody = Body(..., examples=[EXAMPLE, {
    "kind": "guide", "band_m": 0.002, "stiffness_n_per_m": 2e4,
    "path": {"kind": "polyline", "points_m": [[0.26, 0.1], [0.34, 0.1]]}}],
    description="a shapes entry of the experiment document: circle | polygon | guide")


def _get(scene: Scene, shape_id: str) -> dict:
    try:
        return scene.get_shape(shape_id)
    except ShapeNotFound:
        raise HTTPException(404, f"no shape {short(shape_id)}") from None


def _object(body: Any) -> dict:
    if not isinstance(body, dict):
        raise ValueError("body: must be a JSON object (a circle, polygon or guide)")
    return body


@router.get("", summary="Shapes of the live scene")
async def list_shapes(scene: deps.SceneDep) -> list[dict[str, Any]]:
    return scene.shapes()


@router.post("", status_code=201, dependencies=[Depends(require_control)], responses=CONFLICT,
             summary="Place a circle, polygon or guide (validated; applied within one period)")
def create_shape(scene: deps.SceneDep, body: Any = ShapeBody) -> dict[str, Any]:
    return scene.create_shape(_object(body))


@router.get("/{shape_id}")
async def get_shape(shape_id: str, scene: deps.SceneDep) -> dict[str, Any]:
    return _get(scene, shape_id)


@router.patch("/{shape_id}", dependencies=[Depends(require_control)], responses=CONFLICT,
              summary="Move or reshape a shape, or change its stiffness")
def patch_shape(shape_id: str, scene: deps.SceneDep, body: Any = ShapeBody) -> dict[str, Any]:
    _get(scene, shape_id)
    return scene.update_shape(shape_id, _object(body))


@router.delete("/{shape_id}", status_code=204, dependencies=[Depends(require_control)],
               responses=CONFLICT)
def delete_shape(shape_id: str, scene: deps.SceneDep) -> None:
    _get(scene, shape_id)
    scene.delete_shape(shape_id)
