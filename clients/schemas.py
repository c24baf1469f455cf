"""The typed values of the map API: small frozen dataclasses parsed from its JSON.

Poses are ``Pose``: a tuple of 12 floats, the 3x4 row-major ``T_world_camera`` of the KITTI
convention, exactly as the API sends them (``pose_matrix`` turns one into a (3, 4) array).
Tuples keep the client free of numpy and keep values hashable and comparable (all but the two
that carry a dict of names: ``Health.models`` and ``GraphEdge.stats``, and so ``MapGraph``).

Each ``from_json`` raises ``ResponseFormatError`` naming the missing or malformed field, so a
service that drifts from the contract fails loudly at the boundary, not later in caller code.
Fields the contract does not name are ignored, which lets the service add fields freely.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from clients.exceptions import InputError, ResponseFormatError

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "Camera",
    "FrameMeta",
    "FrameResult",
    "GraphEdge",
    "GraphNode",
    "Health",
    "IngestResult",
    "Keyframe",
    "KeyframePage",
    "Map",
    "MapGraph",
    "Pose",
    "RelocCandidate",
    "RelocMethod",
    "RelocResult",
    "Session",
    "TrajectoryFrame",
    "UploadSummary",
    "pose_matrix",
]

Pose = tuple[float, ...]
"""12 floats: the 3x4 row-major T_world_camera (KITTI). Always of length 12 when parsed."""

RelocMethod = Literal["loose", "tight"]
TrajectoryFormat = Literal["kitti", "tum", "json"]
ExportFormat = Literal["bundle", "kitti", "tum", "json", "colmap"]

_T = TypeVar("_T")


def pose_matrix(pose: Sequence[float]) -> np.ndarray:
    """A 12-float pose as a float64 (3, 4) array (imports numpy on first use).

    Shape: (12,) -> (3, 4).
    """
    import numpy as np

    if len(pose) != 12:
        raise ValueError(f"pose_matrix: expected 12 floats, got {len(pose)}")
    return np.asarray(pose, dtype=np.float64).reshape(3, 4)


# --------------------------------------------------------------------------- parsing helpers


_MISSING: Any = object()


class _Fields:
    """Typed reads from one JSON object; errors name ``what`` and the field."""

    def __init__(self, data: object, what: str) -> None:
        if not isinstance(data, Mapping):
            raise ResponseFormatError(f"{what}: expected a JSON object, got {type(data).__name__}")
        self.data: Mapping[str, Any] = data
        self.what = what

    def _get(self, key: str) -> Any:
        if key not in self.data:
            raise ResponseFormatError(f"{self.what}: missing field {key!r}")
        return self.data[key]

    def _fail(self, key: str, expected: str, value: object) -> ResponseFormatError:
        return ResponseFormatError(f"{self.what}: field {key!r} should be {expected}, got {value!r:.80}")

    def integer(self, key: str, default: Any = _MISSING) -> Any:
        if key not in self.data and default is not _MISSING:
            return default
        value = self._get(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self._fail(key, "an integer", value)
        return value

    def opt_integer(self, key: str) -> int | None:
        return None if self.data.get(key) is None else self.integer(key)

    def number(self, key: str) -> float:
        value = self._get(key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self._fail(key, "a number", value)
        return float(value)

    def opt_number(self, key: str) -> float | None:
        return None if self.data.get(key) is None else self.number(key)

    def text(self, key: str, default: Any = _MISSING) -> Any:
        if key not in self.data and default is not _MISSING:
            return default
        value = self._get(key)
        if not isinstance(value, str):
            raise self._fail(key, "a string", value)
        return value

    def opt_text(self, key: str) -> str | None:
        return None if self.data.get(key) is None else self.text(key)

    def flag(self, key: str, default: Any = _MISSING) -> Any:
        if key not in self.data and default is not _MISSING:
            return default
        value = self._get(key)
        if not isinstance(value, bool):
            raise self._fail(key, "a boolean", value)
        return value

    def when(self, key: str) -> datetime:
        value = self.text(key)
        try:
            return datetime.fromisoformat(value)
        except ValueError:
            raise self._fail(key, "an ISO 8601 date-time", value) from None

    def opt_when(self, key: str) -> datetime | None:
        return None if self.data.get(key) is None else self.when(key)

    def pose(self, key: str) -> Pose:
        value = self._get(key)
        if not isinstance(value, list) or len(value) != 12 or not all(_is_number(v) for v in value):
            raise self._fail(key, "a list of 12 numbers", value)
        return tuple(float(v) for v in value)

    def opt_pose(self, key: str) -> Pose | None:
        return None if self.data.get(key) is None else self.pose(key)

    def numbers(self, key: str) -> tuple[float, ...]:
        value = self._get(key)
        if not isinstance(value, list) or not all(_is_number(v) for v in value):
            raise self._fail(key, "a list of numbers", value)
        return tuple(float(v) for v in value)

    def integer_lists(self, key: str) -> tuple[tuple[int, ...], ...]:
        value = self._get(key)
        if not isinstance(value, list) or not all(
            isinstance(group, list) and all(_is_integer(v) for v in group) for group in value
        ):
            raise self._fail(key, "a list of lists of integers", value)
        return tuple(tuple(group) for group in value)

    def number_map(self, key: str) -> dict[str, float]:
        value = self._get(key)
        if not isinstance(value, Mapping) or not all(_is_number(v) for v in value.values()):
            raise self._fail(key, "an object of numbers", value)
        return {str(k): float(v) for k, v in value.items()}

    def obj(self, key: str) -> _Fields:
        return _Fields(self._get(key), f"{self.what}.{key}")

    def items(self, key: str, parse: Callable[[object, str], _T]) -> tuple[_T, ...]:
        value = self._get(key)
        if not isinstance(value, list):
            raise self._fail(key, "a list", value)
        return tuple(parse(item, f"{self.what}.{key}[{i}]") for i, item in enumerate(value))


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_integer(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# --------------------------------------------------------------------------- values


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics of the uploaded images, in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    # height above the road (m): the scale of the service's geometric VO; None: its default
    mount_height_m: float | None = None
    # how the camera is turned on its car (degrees; yaw to the right, pitch up); None: straight ahead
    mount_yaw_deg: float | None = None
    mount_pitch_deg: float | None = None

    def to_json(self) -> dict[str, float | int]:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    @classmethod
    def from_json(cls, data: object, what: str = "camera") -> Camera:
        f = _Fields(data, what)
        return cls(
            fx=f.number("fx"),
            fy=f.number("fy"),
            cx=f.number("cx"),
            cy=f.number("cy"),
            width=f.integer("width"),
            height=f.integer("height"),
            mount_height_m=f.opt_number("mount_height_m"),
            mount_yaw_deg=f.opt_number("mount_yaw_deg"),
            mount_pitch_deg=f.opt_number("mount_pitch_deg"),
        )


@dataclass(frozen=True)
class Health:
    status: str
    database: str
    models: Mapping[str, str]
    maps: int

    @classmethod
    def from_json(cls, data: object, what: str = "health") -> Health:
        f = _Fields(data, what)
        models = f.obj("models").data
        return cls(
            status=f.text("status"),
            database=f.text("database"),
            models={str(k): str(v) for k, v in models.items()},
            maps=f.integer("maps"),
        )


@dataclass(frozen=True)
class Map:
    """A map, and the state of its shared-map pose graph.

    - ``revision``: bumped by every pose-graph optimisation; ``optimised_at`` the last one's time.
    - ``components``: groups of sessions (those holding keyframes) joined by verified edges;
      1 means every session is in the map's one frame.
    - ``loop_edges``: accepted loop and inter-session edges.
    - ``worker_lag_keyframes``: keyframes the service's map-building worker has not processed.

    An older service sends none of these; they parse as 0 and None.
    """

    id: int
    name: str
    description: str
    created_at: datetime
    session_count: int
    frame_count: int
    keyframe_count: int
    # Not in the contract's table, but sent by the service: the encoder the map's embeddings use.
    encoder_version: str | None = None
    revision: int = 0
    components: int = 0
    loop_edges: int = 0
    optimised_at: datetime | None = None
    worker_lag_keyframes: int = 0

    @classmethod
    def from_json(cls, data: object, what: str = "map") -> Map:
        f = _Fields(data, what)
        return cls(
            id=f.integer("id"),
            name=f.text("name"),
            description=f.text("description", ""),
            created_at=f.when("created_at"),
            session_count=f.integer("session_count"),
            frame_count=f.integer("frame_count"),
            keyframe_count=f.integer("keyframe_count"),
            encoder_version=f.text("encoder_version", None),
            revision=f.integer("revision", 0),
            components=f.integer("components", 0),
            loop_edges=f.integer("loop_edges", 0),
            optimised_at=f.opt_when("optimised_at"),
            worker_lag_keyframes=f.integer("worker_lag_keyframes", 0),
        )


@dataclass(frozen=True)
class Session:
    """One drive of one vehicle in a map; ``next_index`` is the frame index it expects next.

    ``aligned``: its poses are in the map's frame (its main component); false while they are
    still in the session's own frame, until a verified edge joins it to the map.

    ``mount_source`` says where ``camera.mount_yaw_deg`` and ``mount_pitch_deg`` come from:
    "declared", "estimated" from the drive (from frame ``mount_since_index`` on, read from
    ``mount_pairs`` frame pairs), or None while a camera that declared no turn has not driven
    enough to tell. An older service sends none of them.
    """

    id: int
    map_id: int
    vehicle_id: str
    camera: Camera
    frame_count: int
    keyframe_count: int
    created_at: datetime
    next_index: int
    aligned: bool = True
    mount_source: str | None = None
    mount_since_index: int | None = None
    mount_pairs: int | None = None

    @classmethod
    def from_json(cls, data: object, what: str = "session") -> Session:
        f = _Fields(data, what)
        frame_count = f.integer("frame_count")
        return cls(
            id=f.integer("id"),
            map_id=f.integer("map_id"),
            vehicle_id=f.text("vehicle_id"),
            camera=Camera.from_json(f.obj("camera").data, f"{what}.camera"),
            frame_count=frame_count,
            keyframe_count=f.integer("keyframe_count"),
            created_at=f.when("created_at"),
            # The create answer may leave it out; frames are contiguous from 0, so it is frame_count.
            next_index=f.integer("next_index", frame_count),
            # An older service had one frame per map, so every session was in it.
            aligned=f.flag("aligned", True),
            mount_source=f.opt_text("mount_source"),
            mount_since_index=f.opt_integer("mount_since_index"),
            mount_pairs=f.opt_integer("mount_pairs"),
        )


@dataclass(frozen=True)
class FrameMeta:
    """What ``meta`` says about one uploaded image."""

    index: int
    timestamp: float

    def __post_init__(self) -> None:
        if isinstance(self.index, bool) or not isinstance(self.index, int) or self.index < 0:
            raise InputError(f"frame index must be an integer >= 0, got {self.index!r}")
        if not math.isfinite(self.timestamp):
            raise InputError(f"frame {self.index}: timestamp must be finite, got {self.timestamp!r}")

    def to_json(self) -> dict[str, float | int]:
        return {"index": self.index, "timestamp": float(self.timestamp)}


@dataclass(frozen=True)
class FrameResult:
    """The VO pose of one ingested frame, and its keyframe id when it became a keyframe."""

    index: int
    pose: Pose
    keyframe_id: int | None

    @classmethod
    def from_json(cls, data: object, what: str = "frame") -> FrameResult:
        f = _Fields(data, what)
        return cls(index=f.integer("index"), pose=f.pose("pose"), keyframe_id=f.opt_integer("keyframe_id"))


@dataclass(frozen=True)
class IngestResult:
    """One batch's results; ``aligned``: whether its poses are in the map's frame yet (else the
    session's own), None from an older service."""

    frames: tuple[FrameResult, ...]
    keyframes_added: int
    aligned: bool | None = None

    @classmethod
    def from_json(cls, data: object, what: str = "ingest") -> IngestResult:
        f = _Fields(data, what)
        return cls(
            frames=f.items("frames", FrameResult.from_json),
            keyframes_added=f.integer("keyframes_added"),
            aligned=f.flag("aligned", None),
        )


@dataclass(frozen=True)
class TrajectoryFrame:
    index: int
    timestamp: float
    pose: Pose

    @classmethod
    def from_json(cls, data: object, what: str = "trajectory frame") -> TrajectoryFrame:
        f = _Fields(data, what)
        return cls(index=f.integer("index"), timestamp=f.number("timestamp"), pose=f.pose("pose"))


@dataclass(frozen=True)
class Keyframe:
    """A frame kept in the map; ``pose`` is in the map's frame (optimised by the pose graph),
    ``pose_session`` the raw VO pose in the session's own frame, never optimised (None from an
    older service)."""

    id: int
    session_id: int
    frame_index: int
    timestamp: float
    pose: Pose
    pose_session: Pose | None = None

    @classmethod
    def from_json(cls, data: object, what: str = "keyframe") -> Keyframe:
        f = _Fields(data, what)
        return cls(
            id=f.integer("id"),
            session_id=f.integer("session_id"),
            frame_index=f.integer("frame_index"),
            timestamp=f.number("timestamp"),
            pose=f.pose("pose"),
            pose_session=f.opt_pose("pose_session"),
        )


@dataclass(frozen=True)
class KeyframePage:
    """One page of a map's keyframes; ``count`` is what the service reports."""

    data: tuple[Keyframe, ...]
    count: int
    offset: int
    limit: int

    @classmethod
    def from_json(cls, data: object, *, offset: int, limit: int, what: str = "keyframes") -> KeyframePage:
        f = _Fields(data, what)
        return cls(data=f.items("data", Keyframe.from_json), count=f.integer("count"), offset=offset, limit=limit)


@dataclass(frozen=True)
class RelocCandidate:
    keyframe_id: int
    distance: float
    pose: Pose

    @classmethod
    def from_json(cls, data: object, what: str = "candidate") -> RelocCandidate:
        f = _Fields(data, what)
        return cls(keyframe_id=f.integer("keyframe_id"), distance=f.number("distance"), pose=f.pose("pose"))


@dataclass(frozen=True)
class RelocResult:
    """Where a query image is in the map: the pose, the matched keyframe and the candidates.

    ``session_id`` is the matched keyframe's session; ``aligned`` false means ``pose`` is in that
    session's own frame, not the map's. Both are None from an older service.
    """

    pose: Pose
    keyframe_id: int | None
    distance: float
    confidence: float
    is_outlier: bool
    method: str
    candidates: tuple[RelocCandidate, ...]
    # Sent by the service, not in the contract table: whether the keyframe's position was
    # refined to the query's, and by what ("pair", "two-keyframes", "rotation", "none").
    refined: bool | None = None
    refinement: str | None = None
    session_id: int | None = None
    aligned: bool | None = None
    # where the query was matched: "encoder", "lens" (in the view it shares with a narrower
    # lens, its own or some keyframes') or "pending" (such a view still being built); None
    # from an older service
    view: str | None = None
    # how many candidate places had their geometry measured (1: the best alone); None from an
    # older service
    places_verified: int | None = None

    @classmethod
    def from_json(cls, data: object, what: str = "relocalize") -> RelocResult:
        f = _Fields(data, what)
        return cls(
            pose=f.pose("pose"),
            keyframe_id=f.opt_integer("keyframe_id"),
            distance=f.number("distance"),
            confidence=f.number("confidence"),
            is_outlier=f.flag("is_outlier"),
            method=f.text("method"),
            candidates=f.items("candidates", RelocCandidate.from_json),
            refined=f.flag("refined", None),
            refinement=f.text("refinement", None),
            session_id=f.opt_integer("session_id"),
            aligned=f.flag("aligned", None),
            view=f.text("view", None),
            places_verified=f.opt_integer("places_verified"),
        )


@dataclass(frozen=True)
class GraphNode:
    """A keyframe as a node of the pose graph; ``pose`` is in the map's frame."""

    id: int
    session_id: int
    frame_index: int
    pose: Pose

    @classmethod
    def from_json(cls, data: object, what: str = "node") -> GraphNode:
        f = _Fields(data, what)
        return cls(
            id=f.integer("id"),
            session_id=f.integer("session_id"),
            frame_index=f.integer("frame_index"),
            pose=f.pose("pose"),
        )


@dataclass(frozen=True)
class GraphEdge:
    """A relative-pose constraint between two keyframes (``source``, ``target``: node ids).

    - ``kind``: ``odometry``, ``loop`` or ``inter_session``; ``status``: ``accepted``,
      ``pending`` or ``outlier`` (strings, so a newer service's values still parse).
    - ``T``: ``T_source_target``, 12 floats row-major like every pose.
    - ``sigmas``: the noise model, rotation (rad) x3 then translation (m) x3.
    - ``stats``: the verification's figures (inliers, ...), by name.
    """

    id: int
    kind: str
    status: str
    source: int
    target: int
    T: Pose
    sigmas: tuple[float, ...]
    stats: Mapping[str, float]

    @classmethod
    def from_json(cls, data: object, what: str = "edge") -> GraphEdge:
        f = _Fields(data, what)
        return cls(
            id=f.integer("id"),
            kind=f.text("kind"),
            status=f.text("status"),
            source=f.integer("source"),
            target=f.integer("target"),
            T=f.pose("T"),
            sigmas=f.numbers("sigmas"),
            stats=f.number_map("stats"),
        )


@dataclass(frozen=True)
class MapGraph:
    """A map's pose graph at ``revision``: keyframe nodes, every stored edge, and the components
    (session ids per component, the main one, in the map's frame, first)."""

    map_id: int
    revision: int
    components: tuple[tuple[int, ...], ...]
    nodes: tuple[GraphNode, ...]
    edges: tuple[GraphEdge, ...]

    @classmethod
    def from_json(cls, data: object, what: str = "graph") -> MapGraph:
        f = _Fields(data, what)
        return cls(
            map_id=f.integer("map_id"),
            revision=f.integer("revision"),
            components=f.integer_lists("components"),
            nodes=f.items("nodes", GraphNode.from_json),
            edges=f.items("edges", GraphEdge.from_json),
        )


def trajectory_from_json(data: object) -> tuple[TrajectoryFrame, ...]:
    return _Fields(data, "trajectory").items("frames", TrajectoryFrame.from_json)


def maps_from_json(data: object) -> tuple[tuple[Map, ...], int]:
    """A page of ``GET /v1/maps``: (maps, count of all maps)."""
    f = _Fields(data, "maps")
    return f.items("data", Map.from_json), f.integer("count")


def sessions_from_json(data: object) -> tuple[tuple[Session, ...], int]:
    """A page of ``GET /v1/maps/{id}/sessions``: (sessions, count of all the map's sessions)."""
    f = _Fields(data, "sessions")
    return f.items("data", Session.from_json), f.integer("count")


# --------------------------------------------------------------------------- upload summary


@dataclass(frozen=True)
class UploadSummary:
    """What ``upload_sequence`` did.

    - ``frames_sent``: frames this call stored in the session (confirmed or recovered).
    - ``frames_skipped``: frames the session already held when the call began (resume).
    - ``frames_recovered``: frames a batch stored although its answer was lost and could not be
      replayed; they are in the session, but their per-frame results are not in ``results``.
    - ``retries``: repeated requests over the whole call; ``batches``: batches committed.
    """

    session_id: int
    frames_sent: int
    frames_skipped: int
    frames_recovered: int
    keyframes_added: int
    batches: int
    retries: int
    seconds: float
    next_index: int
    results: tuple[FrameResult, ...] = field(repr=False)

    @property
    def frames_per_s(self) -> float:
        return self.frames_sent / self.seconds if self.seconds > 0 else 0.0
