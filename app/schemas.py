"""The JSON shapes of the HTTP API (pydantic), as the issue's contract names them.

Poses are 12 floats: the 3x4 row-major ``T_world_camera`` of the KITTI convention.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from models.views import MAX_MOUNT_TURN_DEG

Pose = Annotated[list[float], Field(min_length=12, max_length=12, description="3x4 row-major T_world_camera")]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorOut(BaseModel):
    """Every 4xx and 5xx answer: what is wrong, and a stable machine-readable code."""

    detail: str | list[dict[str, Any]] = Field(description="what is wrong (a list of problems for a 422 of the schema)")
    code: str = Field(description="e.g. not_found, conflict, no_overlap, invalid_input, unauthenticated, forbidden")


class MapCreate(_Strict):
    name: Annotated[str, Field(min_length=1, max_length=200, pattern=r"\S")]
    description: Annotated[str, Field(max_length=10_000)] = ""


class MapOut(BaseModel):
    id: int
    name: str
    description: str
    created_at: datetime
    session_count: int
    frame_count: int
    keyframe_count: int
    encoder_version: str
    revision: int = Field(description="bumped by every pose-graph optimisation of the map")
    optimised_at: datetime | None
    components: int = Field(description="groups of sessions joined by verified edges; 1 = one shared frame")
    loop_edges: int = Field(description="accepted loop and inter-session edges")
    worker_lag_keyframes: int = Field(description="keyframes the map-building worker has not processed yet")


class MapList(BaseModel):
    data: list[MapOut]
    count: int


class Camera(_Strict):
    fx: Annotated[float, Field(gt=0, lt=1e6)]
    fy: Annotated[float, Field(gt=0, lt=1e6)]
    cx: Annotated[float, Field(gt=-1e5, lt=1e5)]
    cy: Annotated[float, Field(gt=-1e5, lt=1e5)]
    width: Annotated[int, Field(gt=0, le=16384)]
    height: Annotated[int, Field(gt=0, le=16384)]
    mount_height_m: Annotated[float | None, Field(gt=0, le=10)] = Field(
        default=None,
        description="The camera's height above the road, in metres: the scale of geometric VO. "
        "Unset: the service's ATDN_CAMERA_HEIGHT_M.",
    )
    mount_yaw_deg: Annotated[float | None, Field(ge=-MAX_MOUNT_TURN_DEG, le=MAX_MOUNT_TURN_DEG)] = Field(
        default=None,
        description="How far the camera is turned to the right of the car's straight ahead, in degrees. "
        "The encoder sees each image turned back by it. Unset (with mount_pitch_deg): a session's turn is "
        "estimated from its drive (mount_source), a query's is straight ahead.",
    )
    mount_pitch_deg: Annotated[float | None, Field(ge=-MAX_MOUNT_TURN_DEG, le=MAX_MOUNT_TURN_DEG)] = Field(
        default=None,
        description="How far the camera is pitched up from the car's straight ahead, in degrees. Unset: as "
        "mount_yaw_deg.",
    )


class SessionCreate(_Strict):
    vehicle_id: Annotated[str, Field(min_length=1, max_length=200)]
    camera: Camera


class SessionOut(BaseModel):
    id: int
    map_id: int
    vehicle_id: str
    camera: Camera
    mount_source: Literal["declared", "estimated"] | None = Field(
        default=None,
        description="Where camera.mount_yaw_deg and mount_pitch_deg come from: declared by the vehicle, or "
        "estimated from the drive's motion (once ATDN_MOUNT_ESTIMATE_PAIRS frame pairs tell it); null: "
        "not known yet, frames are seen as straight ahead.",
    )
    mount_since_index: int | None = Field(
        default=None,
        description="For an estimated turn: the first frame index whose keyframes embed turned back by it; the "
        "session's keyframes before it embed as taken.",
    )
    mount_pairs: int | None = Field(
        default=None, description="For an estimated turn: how many moving, nearly straight frame pairs it is read from."
    )
    frame_count: int
    keyframe_count: int
    next_index: int
    created_at: datetime
    aligned: bool = Field(description="in the map's frame (its main component); false: in the session's own frame")


class SessionList(BaseModel):
    data: list[SessionOut]
    count: int


class FrameMeta(_Strict):
    index: Annotated[int, Field(ge=0)]
    timestamp: float

    @field_validator("timestamp")
    @classmethod
    def _finite(cls, v: float) -> float:
        if v != v or v in (float("inf"), float("-inf")):
            raise ValueError("timestamp must be a finite number")
        return v


class FramesMeta(_Strict):
    frames: Annotated[list[FrameMeta], Field(min_length=1)]


class FrameResult(BaseModel):
    index: int
    pose: Pose
    keyframe_id: int | None


class IngestResponse(BaseModel):
    frames: list[FrameResult]
    keyframes_added: int
    aligned: bool = Field(description="whether the poses are in the map frame yet (else the session's own)")


class TrajectoryFrame(BaseModel):
    index: int
    timestamp: float
    pose: Pose


class TrajectoryOut(BaseModel):
    session_id: int
    aligned: bool
    revision: int
    frames: list[TrajectoryFrame]


class KeyframeOut(BaseModel):
    id: int
    session_id: int
    frame_index: int
    timestamp: float
    pose: Pose
    pose_session: Pose = Field(description="the raw VO pose in the session's own frame, never optimised")


class KeyframeList(BaseModel):
    data: list[KeyframeOut]
    count: int


class RelocCandidate(BaseModel):
    keyframe_id: int
    distance: float
    pose: Pose


class RelocResponse(BaseModel):
    pose: Pose
    keyframe_id: int | None
    distance: float
    confidence: float
    is_outlier: bool
    method: Literal["loose", "tight"]
    refined: bool = Field(description="loose: the keyframe's position (and rotation) was refined to the query's")
    refinement: Literal["pair", "two-keyframes", "rotation", "none"] = Field(
        description="what refined it: the keyframe and the query with the road's scale (pair); the query's "
        "centre where two keyframes' directions meet (two-keyframes); the rotation alone, the keyframe's "
        "position kept (rotation); nothing (none: tight, or the pair told nothing)"
    )
    places_verified: int = Field(
        description="how many candidate places had their geometry measured against the query: 0 with no "
        "refinement (tight), 1 the best match alone; up to 3 where the best's pair told nothing, or it failed "
        "the outlier test and its pair was weak, and the place whose motion the most correspondences fit was "
        "answered"
    )
    view: Literal["encoder", "lens", "pending"] = Field(
        description="where the query was matched: through the encoder's camera (encoder); in the view that it "
        "and a lens narrower than the encoder's both see, the query's or some keyframes' (lens); or without a "
        "view it needs, which is being built in the background (pending)"
    )
    session_id: int | None = Field(description="the session of the matched keyframe")
    aligned: bool = Field(description="false: the pose is in that session's own frame, not the map's")
    candidates: list[RelocCandidate]


class GraphNode(BaseModel):
    id: int
    session_id: int
    frame_index: int
    pose: Pose


class GraphEdgeOut(BaseModel):
    id: int
    kind: Literal["odometry", "loop", "inter_session"]
    status: Literal["accepted", "pending", "outlier"]
    source: int
    target: int
    T: Pose = Field(description="T_source_target, 12 floats row-major")
    sigmas: list[float] = Field(description="rotation (rad) x3, translation (m) x3")
    stats: dict[str, float]


class GraphOut(BaseModel):
    map_id: int
    revision: int
    components: list[list[int]] = Field(description="session ids per component, the main (map-frame) one first")
    nodes: list[GraphNode]
    edges: list[GraphEdgeOut]


class MergeRequest(_Strict):
    source_map_id: int


class HealthOut(BaseModel):
    status: Literal["ok"]
    database: Literal["sqlite", "postgresql"]
    models: dict[str, str]
    maps: int
    worker: Literal["in-process", "external"] = Field(
        description="in-process: `atdn serve` runs the map-building worker; external: `atdn worker` must"
    )
