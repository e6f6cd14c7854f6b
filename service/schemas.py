"""Request and response bodies of the API (pydantic, at the edge only).

Experiment documents are free-form JSON objects validated by
:func:`brakebench.control.experiment.parse_experiment` (see its docstring for the fields); the
models here cover the small fixed-shape requests.
"""

from __future__ import annotations

from typing import Annotated, Any

from brakebench.control.model.limits import (
    CLIENT_NAME_MAX_CHARS,
    DAMPING_RANGE_NS_PER_M,
    FME_FORCE_RANGE_N,
    POSITION_RANGE_M,
    WALL_STIFFNESS_MAX_N_PER_M,
)
from brakebench.control.model.validators import check_name
from pydantic import AfterValidator, BaseModel, ConfigDict, Field
from pydantic_core import PydanticCustomError

Finite = Annotated[float, Field(allow_inf_nan=False)]
#: a number as control.experiment.parse_wall takes it: a JSON number, never true or "1e5"
# (the experiment documents go through parse_wall alone; the walls endpoints agree with it)
StrictFinite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
StrictVec2 = Annotated[list[StrictFinite], Field(min_length=2, max_length=2)]
Vec2 = Annotated[list[Finite], Field(min_length=2, max_length=2)]
# strict: a JSON number; true, false or "0.3" are no coordinates or forces
Coord = Annotated[float, Field(strict=True, ge=POSITION_RANGE_M[0], le=POSITION_RANGE_M[1],
                               allow_inf_nan=False)]
Point2 = Annotated[list[Coord], Field(min_length=2, max_length=2)]  #: metres, |x|, |y| <= 2
Force = Annotated[float, Field(strict=True, ge=FME_FORCE_RANGE_N[0], le=FME_FORCE_RANGE_N[1],
                               allow_inf_nan=False)]
#: a wall's damper: the range of control.model.limits (parse_wall's)
Damping = Annotated[float, Field(strict=True, ge=DAMPING_RANGE_NS_PER_M[0],
                                 le=DAMPING_RANGE_NS_PER_M[1], allow_inf_nan=False)]


def _client_name(v: str) -> str:
    """The lock holder's name: control.model's check_name (printable, not blank), 1–80."""
    try:
        return check_name(v, "client", max_len=CLIENT_NAME_MAX_CHARS)
    except ValueError as exc:  # "client: must not be blank", without pydantic's "Value error, "
        raise PydanticCustomError("value_error", str(exc)) from None


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class WallIn(Strict):
    """A frictionless half-plane wall; ``normal`` points out of the wall (normalised here)."""

    point_m: StrictVec2 = Field(description="a point on the wall surface [x, y] in metres "
                                            "(in the workspace)")
    normal: StrictVec2 = Field(description="outward normal, any non-zero length")
    stiffness_n_per_m: StrictFinite = Field(gt=0, le=WALL_STIFFNESS_MAX_N_PER_M,
                                            description="> 0 (a wall of zero stiffness is no "
                                                        "wall) and ≤ the bench's "
                                                        "wall_stiffness_max_n_per_m "
                                                        "(GET /api/info)")
    damping_ns_per_m: Damping = 0.0


class WallPatch(Strict):
    """Move (point_m), rotate (normal) or change stiffness/damping of a wall."""

    point_m: StrictVec2 | None = None
    normal: StrictVec2 | None = None
    stiffness_n_per_m: StrictFinite | None = Field(None, gt=0, le=WALL_STIFFNESS_MAX_N_PER_M)
    damping_ns_per_m: Damping | None = None


class Wall(BaseModel):
    id: str
    point_m: list[float]
    normal: list[float]
    stiffness_n_per_m: float
    damping_ns_per_m: float


class ControlIn(Strict):
    client: Annotated[str, AfterValidator(_client_name)] = Field(
        min_length=1, max_length=CLIENT_NAME_MAX_CHARS,
        description="a name others will see: printable, not blank")
    force: bool = Field(False, strict=True, description="take the lock from its current holder")


class Lease(BaseModel):
    lease: str
    client: str
    since: float
    ttl_s: float = Field(description="a lease lapses this long after its last use")
    expires_in_s: float = Field(description="seconds left unless renewed (POST /api/control "
                                            "again, or any command sent with the lease)")


class ControlState(BaseModel):
    held: bool
    client: str | None = None
    since: float | None = None
    expires_in_s: float | None = Field(None, description="the lease's seconds left")
    ttl_s: float | None = Field(None, description="a lease lapses this long after its last use")


class MoveIn(Strict):
    to: int = Field(ge=0, le=100000, strict=True,
                    description="new index in the queue (0 = next to run)")


class Experiment(BaseModel):
    id: str
    name: str
    status: str = Field(
        description="queued|running|completed|stopped|faulted|cancelled|interrupted")
    doc: dict[str, Any]
    run_doc: dict[str, Any] | None = None
    position: float | None = None
    created_at: float
    started_at: float | None = None
    ended_at: float | None = None
    reason: str | None = None
    summary: dict[str, Any] | None = None
    progress: float | None = None


class QueueState(BaseModel):
    running: bool
    note: str | None = None
    current: Experiment | None = None
    items: list[Experiment]


class FmePoint(Strict):
    design: str | dict[str, Any] = "after"
    points_m: Annotated[list[Point2], Field(min_length=1, max_length=10000)]
    fd_n: Annotated[list[Force], Field(min_length=2, max_length=2)] | None = None


EXPERIMENT_EXAMPLE = {
    "name": "wall_following",
    "design": "after",
    "controller": "coercive",
    "duration_s": 3.0,
    "walls": [{"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e7}],
    "hand": {"start_m": [0.28, 0.12], "segments": [
        {"kind": "line", "to_m": [0.31, 0.12], "speed_m_per_s": 0.05},
        {"kind": "follow_wall", "direction": [0.0, -1.0], "speed_m_per_s": 0.05,
         "duration_s": 2.0, "press_n": [8.0, 0.0]}]},
}
