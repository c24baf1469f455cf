"""Ingest: one batch of frames (and its keyframes) appended in the caller's transaction; bundle import."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.errors import (
    Conflict,
    InvalidInput,
)
from app.db.models import (
    DriveSession,
    Frame,
    Keyframe,
)
from app.db.notify import announce_map_change
from app.db.repositories.maps import lock_map_for_ingest
from app.db.repositories.sessions import get_session
from app.db.types import (
    pack_embedding,
    pose_to_3x4,
)
from models.geometry import to_homogeneous


@dataclass(frozen=True)
class NewKeyframe:
    """What a frame selected as keyframe adds to the map. Shape: ``embedding`` (d,).

    Its raw pose is its frame's VO pose; its map pose is that pose through the session's
    ``T_map_session`` as of the write (see :func:`append_frames`).
    """

    embedding: npt.ArrayLike
    image_jpeg: bytes


@dataclass(frozen=True)
class NewFrame:
    """One uploaded frame: its index in the session, time in seconds, and session-frame pose."""

    index: int
    timestamp: float
    pose: npt.ArrayLike
    keyframe: NewKeyframe | None = None


@dataclass(frozen=True)
class AppendResult:
    """The rows one batch created; ``keyframes`` are in frame order, with ascending ids."""

    session: DriveSession
    frames: list[Frame]
    keyframes: list[Keyframe]


def append_frames(
    session: Session,
    *,
    session_id: int,
    frames: Sequence[NewFrame],
    tail_image: bytes | None,
    tail_pose: npt.ArrayLike | None = None,
    speed_track: bytes | None = None,
) -> AppendResult:
    """Append one batch of frames (and their keyframes) to a session, in the caller's transaction.

    The batch must continue the session: its indices are ``next_index, next_index + 1, ...``
    (else Conflict, which is what a retried batch without Idempotency-Key meets). Keyframes get
    the map's current encoder version and must have the dimension of the map's other
    keyframes of that version (else InvalidInput). The session's tail becomes
    ``tail_image`` and ``tail_pose`` (default: the pose of the last frame), its speed track
    ``speed_track`` (``models.speed.SpeedTrack.to_bytes``; None clears it).

    A keyframe's map-frame pose is ``T_map_session @ frame.pose`` with the session's alignment
    read under the map's row lock, so a pose-graph optimisation that committed while this batch
    was computed is applied to it, never overwritten by a stale alignment.

    Nothing is committed; on any error the caller rolls back and nothing of the batch is stored.
    The commit tells the other replicas of the map (``announce_map_change``) if keyframes came.
    """
    if not frames:
        raise InvalidInput("a batch must contain at least one frame")
    drive = get_session(session, session_id=session_id)
    map_row = lock_map_for_ingest(session, map_id=drive.map_id)
    session.refresh(drive)  # next_index as of the lock, not as of an earlier read
    if drive.closed:
        raise Conflict(f"session {session_id} is closed and takes no more frames; start a new session")

    first = frames[0].index
    if first != drive.next_index:
        raise Conflict(f"session {session_id} expects frame index {drive.next_index} next, got {first}")
    for offset, frame in enumerate(frames):
        if frame.index != first + offset:
            raise InvalidInput(f"frame indices must be consecutive: expected {first + offset}, got {frame.index}")

    version = map_row.encoder_version
    T_map_session = to_homogeneous(drive.T_map_session)
    expected_dim = session.scalar(
        select(Keyframe.embedding_dim)
        .where(Keyframe.map_id == map_row.id, Keyframe.encoder_version == version)
        .limit(1)
    )
    keyframes: list[Keyframe] = []
    keyframe_of: dict[int, Keyframe] = {}
    for frame in frames:
        if frame.keyframe is None:
            continue
        blob = pack_embedding(frame.keyframe.embedding)
        dim = len(blob) // 4
        if expected_dim is None:
            expected_dim = dim
        elif dim != expected_dim:
            raise InvalidInput(
                f"frame {frame.index}: embedding dim {dim} differs from the map's {expected_dim} (encoder {version!r})"
            )
        row = Keyframe(
            map_id=map_row.id,
            session_id=drive.id,
            frame_index=frame.index,
            timestamp=float(frame.timestamp),
            pose=pose_to_3x4(T_map_session @ to_homogeneous(pose_to_3x4(frame.pose))),
            pose_session=pose_to_3x4(frame.pose),
            embedding=blob,
            embedding_dim=dim,
            image_jpeg=frame.keyframe.image_jpeg,
            encoder_version=version,
        )
        keyframes.append(row)
        keyframe_of[frame.index] = row
    session.add_all(keyframes)
    session.flush()  # keyframe ids, for the frames that point at them

    frame_rows = [
        Frame(
            session_id=drive.id,
            index=frame.index,
            timestamp=float(frame.timestamp),
            pose=pose_to_3x4(frame.pose),
            keyframe_id=keyframe_of[frame.index].id if frame.index in keyframe_of else None,
        )
        for frame in frames
    ]
    session.add_all(frame_rows)
    drive.next_index = first + len(frames)
    drive.tail_image = tail_image
    drive.tail_pose = pose_to_3x4(frame_rows[-1].pose if tail_pose is None else tail_pose)
    drive.speed_track = speed_track
    session.flush()
    if keyframes:
        announce_map_change(session, map_id=map_row.id)
    return AppendResult(session=drive, frames=frame_rows, keyframes=keyframes)


@dataclass(frozen=True)
class ImportedKeyframe:
    """A keyframe of a map bundle, for :func:`import_keyframes`.

    Shape: pose (3, 4) map frame, embedding (d,), pose_session (3, 4) raw VO (None: bundles
    older than the pose graph, whose map pose then stands for it).
    """

    session_id: int
    frame_index: int
    timestamp: float
    pose: npt.ArrayLike
    embedding: npt.ArrayLike
    image_jpeg: bytes
    pose_session: npt.ArrayLike | None = None


def import_keyframes(session: Session, *, map_id: int, keyframes: Sequence[ImportedKeyframe]) -> list[int]:
    """Insert a bundle's keyframes into map ``map_id`` in the given order; returns their new ids.

    They get the map's encoder version. Nothing is committed.
    """
    map_row = lock_map_for_ingest(session, map_id=map_id)
    rows = []
    for kf in keyframes:
        blob = pack_embedding(kf.embedding)
        rows.append(
            Keyframe(
                map_id=map_id,
                session_id=kf.session_id,
                frame_index=int(kf.frame_index),
                timestamp=float(kf.timestamp),
                pose=pose_to_3x4(kf.pose),
                pose_session=pose_to_3x4(kf.pose if kf.pose_session is None else kf.pose_session),
                embedding=blob,
                embedding_dim=len(blob) // 4,
                image_jpeg=kf.image_jpeg,
                encoder_version=map_row.encoder_version,
            )
        )
    session.add_all(rows)
    session.flush()
    announce_map_change(session, map_id=map_id)
    return [r.id for r in rows]
