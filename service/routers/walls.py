"""The scene's walls as resources: create, move/rotate/change stiffness, delete."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException

from .. import deps
from ..apiroute import CONFLICT, ApiRoute
from ..auth import require_control
from ..errors import short
from ..scene import Scene, WallNotFound
from ..schemas import Wall, WallIn, WallPatch

router = APIRouter(route_class=ApiRoute, prefix="/api/walls", tags=["walls"])


def _get(scene: Scene, wall_id: str) -> dict:
    try:
        return scene.get(wall_id)
    except WallNotFound:
        raise HTTPException(404, f"no wall {short(wall_id)}") from None


@router.get("", response_model=list[Wall], summary="Walls of the live scene")
async def list_walls(scene: deps.SceneDep) -> list[dict]:
    return scene.walls()


@router.post("", response_model=Wall, status_code=201, dependencies=[Depends(require_control)],
             responses=CONFLICT,
             summary="Place a wall (validated; applied within one control period)")
def create_wall(body: WallIn, scene: deps.SceneDep) -> dict:
    return scene.create(body.model_dump())


@router.get("/{wall_id}", response_model=Wall)
async def get_wall(wall_id: str, scene: deps.SceneDep) -> dict:
    return _get(scene, wall_id)


@router.patch("/{wall_id}", response_model=Wall, dependencies=[Depends(require_control)],
              responses=CONFLICT,
              summary="Move, rotate or change the stiffness of a wall")
def patch_wall(wall_id: str, body: WallPatch, scene: deps.SceneDep) -> dict:
    _get(scene, wall_id)
    return scene.update(wall_id, body.model_dump(exclude_none=True))


@router.delete("/{wall_id}", status_code=204, dependencies=[Depends(require_control)],
               responses=CONFLICT)
def delete_wall(wall_id: str, scene: deps.SceneDep) -> None:
    _get(scene, wall_id)
    scene.delete(wall_id)
