"""The tables of the keyframe map database.

    maps ─┬─< sessions ─┬─< frames >─┐ (frames.keyframe_id, nullable)
          │             └─< keyframes ┘
          ├─< keyframes ─< graph_edges (source, target: two keyframes of the map)
          └── map_builder_state (one row per map: the worker's high-water mark and lease)
    idempotency_records   (stand-alone: the stored responses of Idempotency-Key requests)

Deleting a map deletes its sessions, frames and keyframes in the database (ON DELETE CASCADE;
SQLite enforces it because every connection sets ``foreign_keys=ON``).

Ids are autoincrementing integers that are never reused (``AUTOINCREMENT`` on SQLite,
sequences on Postgres). Keyframe ids of one map grow in commit order (ingest locks the map row,
see ``repositories.lock_map_for_ingest``), which is what lets a FAISS index catch up from the
keyframes table by a high-water mark.

Poses are float64 (3, 4) arrays (``T`` in KITTI's 3x4 row-major convention, see ``types``).
``Frame.pose`` and ``Keyframe.pose_session`` are the raw VO poses in the session's frame, and
are never changed; ``Keyframe.pose`` is the keyframe's pose in the map's frame, which the
map-building worker's pose-graph optimisation rewrites (bumping ``Map.revision``).
``DriveSession.T_map_session`` is the correction of the session's newest optimised keyframe,
``pose @ inv(pose_session)``: ingest maps a new keyframe's VO pose into the map frame with it,
so a drive continues from where the last optimisation put it.
"""

from __future__ import annotations

from datetime import datetime

import numpy as np
from sqlalchemy import (
    Boolean,
    CheckConstraint,
    Double,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import Mapped, mapped_column

from app.db.base import Base
from app.db.types import IdType, PoseArray, PoseType, UTCDateTime, identity_pose, utcnow
from models.views import mount_rotation

# Column lengths: names and keys come from HTTP clients, so they are bounded.
NAME_LEN = 200
VERSION_LEN = 100
KEY_LEN = 255
_AUTOINCREMENT = {"sqlite_autoincrement": True}

IDEMPOTENCY_IN_FLIGHT = "in_flight"
IDEMPOTENCY_COMPLETED = "completed"


class Map(Base):
    """A keyframe map: the keyframes of every session driven in it, under one encoder version."""

    __tablename__ = "maps"
    __table_args__ = (_AUTOINCREMENT,)

    id: Mapped[int] = mapped_column(IdType, primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LEN), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # The mapping-encoder weights whose embeddings this map's index holds (swapped atomically later).
    encoder_version: Mapped[str] = mapped_column(String(VERSION_LEN))
    # Bumped by every pose-graph optimisation (keyframe poses in the map frame changed).
    revision: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    optimised_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


# where a session camera's turn comes from (sessions.mount_source)
MOUNT_DECLARED = "declared"
MOUNT_ESTIMATED = "estimated"


class DriveSession(Base):
    """One drive of one vehicle with one camera, appended to a map batch by batch."""

    __tablename__ = "sessions"
    __table_args__ = (
        CheckConstraint("width > 0 AND height > 0", name="image_size_positive"),
        CheckConstraint("next_index >= 0", name="next_index_non_negative"),
        CheckConstraint("length(t_map_session) = 96", name="t_map_session_is_3x4_f64"),
        CheckConstraint("tail_pose IS NULL OR length(tail_pose) = 96", name="tail_pose_is_3x4_f64"),
        CheckConstraint("mount_source IS NULL OR mount_source IN ('declared', 'estimated')", name="mount_source_known"),
        _AUTOINCREMENT,
    )

    id: Mapped[int] = mapped_column(IdType, primary_key=True)
    map_id: Mapped[int] = mapped_column(IdType, ForeignKey("maps.id", ondelete="CASCADE"), index=True)
    vehicle_id: Mapped[str] = mapped_column(String(NAME_LEN))
    # Pinhole intrinsics of the uploaded images, in pixels.
    fx: Mapped[float] = mapped_column(Double)
    fy: Mapped[float] = mapped_column(Double)
    cx: Mapped[float] = mapped_column(Double)
    cy: Mapped[float] = mapped_column(Double)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    # The camera's height above the road (m): the metric scale of geometric VO; NULL: the service default.
    mount_height_m: Mapped[float | None] = mapped_column(Double, nullable=True)
    # How the camera is turned on its car (degrees; yaw to the right, pitch up); NULL: straight ahead.
    mount_yaw_deg: Mapped[float | None] = mapped_column(Double, nullable=True)
    mount_pitch_deg: Mapped[float | None] = mapped_column(Double, nullable=True)
    # Where that turn comes from: "declared" by the vehicle, "estimated" from the drive's VO
    # (``models.mount``), or NULL while a session that declared none has not driven enough to tell.
    mount_source: Mapped[str | None] = mapped_column(String(16), nullable=True)
    # For an estimated turn: the first frame index embedded with it (the keyframes before it were
    # embedded as taken), and how many of the drive's frame pairs it is the median of.
    mount_since_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    mount_pairs: Mapped[int | None] = mapped_column(Integer, nullable=True)

    @property
    def mount_rotation(self) -> np.ndarray | None:
        """R_car_camera of the camera's mounting (``models.views.mount_rotation``); None: straight ahead."""
        return mount_rotation(self.mount_yaw_deg or 0.0, self.mount_pitch_deg or 0.0)

    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # The session's VO frame into the map frame (see the module docstring). A session starts
    # unaligned, in its own frame (identity), unless it is the first of its map; it becomes
    # aligned when verified inter-session edges join it to the map's main component.
    T_map_session: Mapped[PoseArray] = mapped_column("t_map_session", PoseType, default=identity_pose)
    aligned: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    next_index: Mapped[int] = mapped_column(Integer, default=0)
    # A closed session takes no more frames (an imported session: its drive ended elsewhere).
    closed: Mapped[bool] = mapped_column(Boolean, default=False)
    # The last frame at network resolution and its session-frame pose, so that VO continues
    # across batches and across restarts.
    tail_image: Mapped[bytes | None] = mapped_column(LargeBinary, deferred=True)
    tail_pose: Mapped[PoseArray | None] = mapped_column(PoseType)
    # The drive's speed measurements of its last second (models.speed.SpeedTrack.to_bytes), so
    # that geometric VO's smoothed scale continues across batches and restarts; NULL: none yet.
    speed_track: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True, deferred=True)


class Keyframe(Base):
    """A frame kept in the map: its map-frame pose, embedding and image."""

    __tablename__ = "keyframes"
    __table_args__ = (
        # Index catch-up reads "keyframes of map m with id > hwm, by id".
        Index("ix_keyframes_map_id_id", "map_id", "id"),
        # ...and checks it with counts per encoder, read from this index alone (no JPEG rows)
        Index("ix_keyframes_map_encoder", "map_id", "encoder_version", "embedding_dim", "id"),
        UniqueConstraint("session_id", "frame_index"),
        CheckConstraint("embedding_dim > 0", name="embedding_dim_positive"),
        CheckConstraint("length(embedding) = 4 * embedding_dim", name="embedding_is_f32_of_dim"),
        CheckConstraint("length(pose) = 96", name="pose_is_3x4_f64"),
        CheckConstraint("length(pose_session) = 96", name="pose_session_is_3x4_f64"),
        _AUTOINCREMENT,
    )

    id: Mapped[int] = mapped_column(IdType, primary_key=True)
    map_id: Mapped[int] = mapped_column(IdType, ForeignKey("maps.id", ondelete="CASCADE"))
    session_id: Mapped[int] = mapped_column(IdType, ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    frame_index: Mapped[int] = mapped_column(Integer)
    timestamp: Mapped[float] = mapped_column(Double)
    pose: Mapped[PoseArray] = mapped_column(PoseType)  # map frame, optimised
    pose_session: Mapped[PoseArray] = mapped_column(PoseType)  # raw VO, session frame
    embedding: Mapped[bytes] = mapped_column(LargeBinary)
    embedding_dim: Mapped[int] = mapped_column(Integer)
    image_jpeg: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    encoder_version: Mapped[str] = mapped_column(String(VERSION_LEN))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Frame(Base):
    """Every uploaded frame of a session, with its VO pose; a keyframe links to its map entry."""

    __tablename__ = "frames"
    __table_args__ = (
        # Also the index that trajectory reads and cascades from sessions use.
        UniqueConstraint("session_id", "index"),
        CheckConstraint('"index" >= 0', name="index_non_negative"),
        CheckConstraint("length(pose) = 96", name="pose_is_3x4_f64"),
        _AUTOINCREMENT,
    )

    id: Mapped[int] = mapped_column(IdType, primary_key=True)
    session_id: Mapped[int] = mapped_column(IdType, ForeignKey("sessions.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column(Integer)
    timestamp: Mapped[float] = mapped_column(Double)
    pose: Mapped[PoseArray] = mapped_column(PoseType)
    keyframe_id: Mapped[int | None] = mapped_column(IdType, ForeignKey("keyframes.id", ondelete="SET NULL"), index=True)


class IdempotencyRecord(Base):
    """The stored outcome of one Idempotency-Key request, unique per (scope, key).

    ``scope`` names the endpoint and resource (e.g. ``session:12:frames``) so that one key may
    be reused across resources; ``request_hash`` fingerprints the payload to detect a key
    reused with another body.
    """

    __tablename__ = "idempotency_records"
    __table_args__ = (
        UniqueConstraint("scope", "key"),
        CheckConstraint(f"status IN ('{IDEMPOTENCY_IN_FLIGHT}', '{IDEMPOTENCY_COMPLETED}')", name="status_known"),
        CheckConstraint(
            f"status <> '{IDEMPOTENCY_COMPLETED}' OR (status_code IS NOT NULL AND completed_at IS NOT NULL)",
            name="completed_has_response",
        ),
        _AUTOINCREMENT,
    )

    id: Mapped[int] = mapped_column(IdType, primary_key=True)
    scope: Mapped[str] = mapped_column(String(KEY_LEN))
    key: Mapped[str] = mapped_column(String(KEY_LEN))
    request_hash: Mapped[str] = mapped_column(String(128))
    status: Mapped[str] = mapped_column(String(16), default=IDEMPOTENCY_IN_FLIGHT)
    response_json: Mapped[str | None] = mapped_column(Text)
    status_code: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # renewed every few seconds while the request runs: a claim whose heartbeat stopped (its
    # process died) is taken over by the next request with the key (NULL: created_at counts)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


EDGE_ODOMETRY = "odometry"
EDGE_LOOP = "loop"
EDGE_INTER_SESSION = "inter_session"
EDGE_ACCEPTED = "accepted"
EDGE_PENDING = "pending"
EDGE_OUTLIER = "outlier"


class GraphEdge(Base):
    """A relative-pose measurement between two keyframes of one map: the pose graph's factors.

    ``kind``: ``odometry`` (VO between consecutive keyframes of a session), ``loop`` (a verified
    revisit within one session) or ``inter_session`` (a verified match across sessions).
    ``status``: ``accepted`` (in the graph), ``pending`` (verified, waiting for the temporal
    consistency of its neighbours) or ``outlier`` (in the graph, but the robust kernel gave up
    on it at the last optimisation). ``T`` is T_source_target; ``sigmas`` six float64 standard
    deviations (rotation in rad, then translation in m) whose inverse squares are its
    information; ``stats`` the verification's figures as JSON.
    """

    __tablename__ = "graph_edges"
    __table_args__ = (
        Index("ix_graph_edges_map_id_id", "map_id", "id"),
        UniqueConstraint("source_id", "target_id", "kind"),
        CheckConstraint(
            f"kind IN ('{EDGE_ODOMETRY}', '{EDGE_LOOP}', '{EDGE_INTER_SESSION}')",
            name="kind_known",
        ),
        CheckConstraint(f"status IN ('{EDGE_ACCEPTED}', '{EDGE_PENDING}', '{EDGE_OUTLIER}')", name="status_known"),
        CheckConstraint("length(t) = 96", name="t_is_3x4_f64"),
        CheckConstraint("length(sigmas) = 48", name="sigmas_are_6_f64"),
        _AUTOINCREMENT,
    )

    id: Mapped[int] = mapped_column(IdType, primary_key=True)
    map_id: Mapped[int] = mapped_column(IdType, ForeignKey("maps.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16), default=EDGE_ACCEPTED)
    source_id: Mapped[int] = mapped_column(IdType, ForeignKey("keyframes.id", ondelete="CASCADE"), index=True)
    target_id: Mapped[int] = mapped_column(IdType, ForeignKey("keyframes.id", ondelete="CASCADE"), index=True)
    T: Mapped[PoseArray] = mapped_column("t", PoseType)
    sigmas: Mapped[bytes] = mapped_column(LargeBinary)
    stats: Mapped[str] = mapped_column(Text, default="{}")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class MapBuilderState(Base):
    """The map-building worker's progress on one map, and who holds the map's work now.

    ``keyframe_hwm``: every keyframe of the map with a smaller or equal id has been through
    place recognition (its edges are in ``graph_edges``). ``lease_owner``/``lease_until``: the
    worker that claimed the map and until when; ``lease_token`` grows at every claim and fences
    the claim's final write, so a worker whose lease was taken over cannot commit.
    """

    __tablename__ = "map_builder_state"

    map_id: Mapped[int] = mapped_column(IdType, ForeignKey("maps.id", ondelete="CASCADE"), primary_key=True)
    keyframe_hwm: Mapped[int] = mapped_column(IdType, default=0)
    lease_owner: Mapped[str | None] = mapped_column(String(NAME_LEN), nullable=True)
    lease_until: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    lease_token: Mapped[int] = mapped_column(Integer, default=0)
    # set when the graph changed without new keyframes (a merge): the next job optimises
    needs_optimise: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


ROLE_ADMIN = "admin"
ROLE_VEHICLE = "vehicle"


class ApiKey(Base):
    """An API key: its role, its shown prefix and the SHA-256 of the whole key (never the key).

    Keys are 32 random bytes, so a fast hash is enough: nobody can search 2^256 keys, and a
    slow password hash would cost every request tens of milliseconds for nothing. A vehicle
    key is scoped to the maps in ``api_key_maps``; an admin key to everything.
    """

    __tablename__ = "api_keys"
    __table_args__ = (
        CheckConstraint(f"role IN ('{ROLE_ADMIN}', '{ROLE_VEHICLE}')", name="role_known"),
        _AUTOINCREMENT,
    )

    id: Mapped[int] = mapped_column(IdType, primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LEN), default="")
    role: Mapped[str] = mapped_column(String(16))
    prefix: Mapped[str] = mapped_column(String(16), unique=True)
    key_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class ApiKeyMap(Base):
    """A map a vehicle key may use (deleting the map or the key deletes the grant)."""

    __tablename__ = "api_key_maps"

    key_id: Mapped[int] = mapped_column(IdType, ForeignKey("api_keys.id", ondelete="CASCADE"), primary_key=True)
    map_id: Mapped[int] = mapped_column(IdType, ForeignKey("maps.id", ondelete="CASCADE"), primary_key=True, index=True)
