"""Drive sessions: create, read, their alignment into the map frame, and where VO continues."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from app.core.errors import (
    Conflict,
    InvalidInput,
    NotFound,
)
from app.db.models import (
    MOUNT_DECLARED,
    MOUNT_ESTIMATED,
    NAME_LEN,
    DriveSession,
    Frame,
    Keyframe,
)
from app.db.repositories._common import check_id, check_text, pose_column
from app.db.repositories.maps import get_map, lock_map_for_ingest
from app.db.types import (
    EmbeddingArray,
    PoseArray,
    identity_pose,
    pose_to_3x4,
    unpack_embedding,
)
from models.views import MAX_MOUNT_TURN_DEG


def create_session(
    session: Session,
    *,
    map_id: int,
    vehicle_id: str,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    mount_height_m: float | None = None,
    mount_yaw_deg: float | None = None,
    mount_pitch_deg: float | None = None,
    mount_source: str | None = None,
    mount_since_index: int | None = None,
    mount_pairs: int | None = None,
    T_map_session: npt.ArrayLike | None = None,
    closed: bool = False,
    next_index: int = 0,
    aligned: bool | None = None,
) -> DriveSession:
    """A new drive session in map ``map_id`` (raises NotFound), aligned by ``T_map_session``.

    ``closed`` sessions (imported ones) take no frames; ``next_index`` says where their drive ended.
    ``aligned`` defaults to whether this is the map's first session: the first drive defines the
    map frame, later ones start in their own frame until the map-building worker aligns them.
    ``mount_source`` defaults to "declared" where a turn (even 0) is given, else NULL: the turn is
    to be estimated from the drive (``set_estimated_mount``); an import passes its bundle's.
    """
    lock_map_for_ingest(session, map_id=map_id)  # "first session" must not race
    check_text("vehicle id", vehicle_id, NAME_LEN)
    if width <= 0 or height <= 0:
        raise InvalidInput(f"image size must be positive, got {width}x{height}")
    if mount_height_m is not None and not 0 < mount_height_m <= 10:
        raise InvalidInput(f"camera mount height must be in (0, 10] m, got {mount_height_m}")
    for name, deg in (("yaw", mount_yaw_deg), ("pitch", mount_pitch_deg)):
        if deg is not None and not -MAX_MOUNT_TURN_DEG <= deg <= MAX_MOUNT_TURN_DEG:
            raise InvalidInput(f"camera mount {name} must be within ±{MAX_MOUNT_TURN_DEG:g} degrees, got {deg}")
    if mount_source is None and (mount_yaw_deg is not None or mount_pitch_deg is not None):
        mount_source = MOUNT_DECLARED
    if mount_source not in (None, MOUNT_DECLARED, MOUNT_ESTIMATED):
        known = f"{MOUNT_DECLARED!r} or {MOUNT_ESTIMATED!r}"
        raise InvalidInput(f"camera mount source must be {known}, got {mount_source!r}")
    if aligned is None:
        aligned = session.scalar(select(DriveSession.id).where(DriveSession.map_id == map_id).limit(1)) is None
    row = DriveSession(
        map_id=map_id,
        aligned=aligned,
        vehicle_id=vehicle_id,
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        width=width,
        height=height,
        mount_height_m=mount_height_m,
        mount_yaw_deg=mount_yaw_deg or None,
        mount_pitch_deg=mount_pitch_deg or None,
        mount_source=mount_source,
        mount_since_index=mount_since_index if mount_source == MOUNT_ESTIMATED else None,
        mount_pairs=mount_pairs if mount_source == MOUNT_ESTIMATED else None,
        T_map_session=identity_pose() if T_map_session is None else pose_to_3x4(T_map_session),
        next_index=next_index,
        closed=closed,
    )
    session.add(row)
    session.flush()
    return row


def get_session(session: Session, *, session_id: int, map_id: int | None = None) -> DriveSession:
    """The session ``session_id`` (of map ``map_id``, if given). Raises NotFound."""
    row = session.get(DriveSession, check_id("session", session_id))
    if row is None or (map_id is not None and row.map_id != map_id):
        where = f" in map {map_id}" if map_id is not None else ""
        raise NotFound(f"session {session_id} does not exist{where}")
    return row


def list_sessions(session: Session, *, map_id: int) -> list[DriveSession]:
    """The sessions of a map by id (raises NotFound for an unknown map)."""
    get_map(session, map_id=map_id)
    return list(session.scalars(select(DriveSession).where(DriveSession.map_id == map_id).order_by(DriveSession.id)))


def recent_session_poses(session: Session, *, session_id: int, limit: int) -> npt.NDArray[np.float64]:
    """The poses (M, 3, 4), in the session frame and index order, of its last ``limit`` frames."""
    rows = session.execute(
        select(Frame.pose).where(Frame.session_id == session_id).order_by(Frame.index.desc()).limit(limit)
    ).all()
    return pose_column(rows[::-1], 0)


def set_estimated_mount(
    session: Session, *, session_id: int, yaw_deg: float, pitch_deg: float, since_index: int, pairs: int
) -> DriveSession:
    """Record the turn estimated from a session's drive (``models.mount``); the frames from
    ``since_index`` on are embedded with it. A session whose turn is declared or already
    estimated keeps it (Conflict): the estimate is made once."""
    row = get_session(session, session_id=session_id)
    if row.mount_source is not None:
        raise Conflict(f"session {session_id}'s camera turn is already {row.mount_source}")
    for name, deg in (("yaw", yaw_deg), ("pitch", pitch_deg)):
        if not -MAX_MOUNT_TURN_DEG <= deg <= MAX_MOUNT_TURN_DEG:
            raise InvalidInput(f"camera mount {name} must be within ±{MAX_MOUNT_TURN_DEG:g} degrees, got {deg}")
    row.mount_yaw_deg, row.mount_pitch_deg = float(yaw_deg) or None, float(pitch_deg) or None
    row.mount_source, row.mount_since_index, row.mount_pairs = MOUNT_ESTIMATED, int(since_index), int(pairs)
    session.flush()
    return row


def set_session_alignment(session: Session, *, session_id: int, T_map_session: npt.ArrayLike) -> DriveSession:
    """Set the session-to-map alignment (multi-session alignment). Raises NotFound."""
    row = get_session(session, session_id=session_id)
    row.T_map_session = pose_to_3x4(T_map_session)
    session.flush()
    return row


@dataclass(frozen=True)
class SessionSummary:
    """A session with the number of frames and keyframes it holds."""

    session: DriveSession
    frame_count: int
    keyframe_count: int


def _session_summaries() -> Select[DriveSession, int, int]:
    frames = select(func.count(Frame.id)).where(Frame.session_id == DriveSession.id).correlate(DriveSession)
    keyframes = select(func.count(Keyframe.id)).where(Keyframe.session_id == DriveSession.id).correlate(DriveSession)
    return select(DriveSession, frames.scalar_subquery(), keyframes.scalar_subquery())


def get_session_summary(session: Session, *, session_id: int) -> SessionSummary:
    """One session with its counts, in one query. Raises NotFound."""
    row = session.execute(_session_summaries().where(DriveSession.id == check_id("session", session_id))).one_or_none()
    if row is None:
        raise NotFound(f"session {session_id} does not exist")
    return SessionSummary(row[0], int(row[1]), int(row[2]))


def session_page(session: Session, *, map_id: int, offset: int = 0, limit: int = 100) -> list[SessionSummary]:
    """A page of a map's sessions by id, each with its counts, in one query (raises NotFound for an unknown map)."""
    get_map(session, map_id=map_id)
    rows = session.execute(
        _session_summaries().where(DriveSession.map_id == map_id).order_by(DriveSession.id).offset(offset).limit(limit)
    ).all()
    return [SessionSummary(s, int(f), int(k)) for s, f, k in rows]


@dataclass(frozen=True)
class LastKeyframe:
    """The latest keyframe of a session: its session-frame pose (3, 4) and embedding (d,)."""

    keyframe_id: int
    frame_index: int
    pose_session: PoseArray
    embedding: EmbeddingArray


def last_keyframe_of_session(session: Session, *, session_id: int) -> LastKeyframe | None:
    """What keyframe selection continues from after a restart, or None for a new session."""
    row = session.execute(
        select(Keyframe.id, Keyframe.frame_index, Frame.pose, Keyframe.embedding, Keyframe.embedding_dim)
        .join(Frame, Frame.keyframe_id == Keyframe.id)
        .where(Keyframe.session_id == session_id)
        .order_by(Keyframe.id.desc())
        .limit(1)
    ).one_or_none()
    if row is None:
        return None
    kid, index, pose, blob, dim = row
    return LastKeyframe(int(kid), int(index), pose, unpack_embedding(bytes(blob), int(dim)))
