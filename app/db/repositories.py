"""The queries of the service: every read and write of the database goes through here.

Functions take a SQLAlchemy ``Session`` and keyword arguments. They flush but never commit:
the caller (a domain service) owns the transaction, so that one ingest is one commit. They
raise the service's errors (``NotFound``, ``Conflict``, ``InvalidInput`` ...) for what a
client did wrong, and let database errors propagate for the rest.

Write transactions should start with ``app.db.engine.begin_write(session)`` (SQLite writers
then queue instead of failing); an ingest also calls ``lock_map_for_ingest`` (done for you by
``append_frames``), which keeps the keyframe ids of a map in commit order on Postgres.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import timedelta

import numpy as np
import numpy.typing as npt
from sqlalchemy import Select, case, delete, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.errors import (
    Conflict,
    IdempotencyInFlight,
    IdempotencyMismatch,
    InvalidInput,
    NotFound,
    ServiceError,
)
from app.db.models import (
    IDEMPOTENCY_COMPLETED,
    IDEMPOTENCY_IN_FLIGHT,
    KEY_LEN,
    NAME_LEN,
    VERSION_LEN,
    DriveSession,
    Frame,
    IdempotencyRecord,
    Keyframe,
    Map,
)
from app.db.types import (
    EmbeddingArray,
    PoseArray,
    identity_pose,
    pack_embedding,
    pose_to_3x4,
    unpack_embedding,
    utcnow,
)


def _check_text(what: str, value: str, max_len: int) -> None:
    # Postgres would refuse an over-long value with a DataError and SQLite would store it: check
    # here, so that both answer with the same 422.
    if not value or len(value) > max_len:
        raise InvalidInput(f"{what} must be 1 to {max_len} characters, got {len(value)}")


# --------------------------------------------------------------------------- maps


@dataclass(frozen=True)
class MapSummary:
    """A map with the number of sessions, frames and keyframes it holds."""

    map: Map
    session_count: int
    frame_count: int
    keyframe_count: int


def create_map(session: Session, *, name: str, encoder_version: str, description: str = "") -> Map:
    """A new map. Raises Conflict if the name is taken, InvalidInput if it is empty or too long."""
    _check_text("map name", name, NAME_LEN)
    _check_text("encoder version", encoder_version, VERSION_LEN)
    row = Map(name=name, description=description, encoder_version=encoder_version)
    try:
        with session.begin_nested():
            session.add(row)
    except IntegrityError as exc:
        raise Conflict(f"a map named {name!r} already exists") from exc
    return row


def get_map(session: Session, *, map_id: int) -> Map:
    """The map ``map_id``. Raises NotFound."""
    row = session.get(Map, map_id)
    if row is None:
        raise NotFound(f"map {map_id} does not exist")
    return row


def _map_summaries() -> Select[Map, int, int, int]:
    # Correlated counts: each one is an index range scan for the maps selected, whatever the
    # size of the other maps.
    sessions = select(func.count(DriveSession.id)).where(DriveSession.map_id == Map.id).correlate(Map).scalar_subquery()
    frames = (
        select(func.count(Frame.id))
        .join(DriveSession, Frame.session_id == DriveSession.id)
        .where(DriveSession.map_id == Map.id)
        .correlate(Map)
        .scalar_subquery()
    )
    keyframes = select(func.count(Keyframe.id)).where(Keyframe.map_id == Map.id).correlate(Map).scalar_subquery()
    return select(Map, sessions, frames, keyframes)


def list_maps(session: Session, *, offset: int = 0, limit: int = 100) -> list[MapSummary]:
    """A page of maps by id, each with its counts, in one query."""
    rows = session.execute(_map_summaries().order_by(Map.id).offset(offset).limit(limit)).all()
    return [MapSummary(m, s, f, k) for m, s, f, k in rows]


def count_maps(session: Session) -> int:
    return int(session.scalar(select(func.count(Map.id))) or 0)


def get_map_summary(session: Session, *, map_id: int) -> MapSummary:
    """One map with its counts. Raises NotFound."""
    row = session.execute(_map_summaries().where(Map.id == map_id)).one_or_none()
    if row is None:
        raise NotFound(f"map {map_id} does not exist")
    m, s, f, k = row
    return MapSummary(m, s, f, k)


def delete_map(session: Session, *, map_id: int) -> None:
    """Delete a map; the database cascades to its sessions, frames and keyframes. Raises NotFound.

    The map's FAISS index is not the database's business: drop it after the commit.
    """
    session.delete(get_map(session, map_id=map_id))
    session.flush()


def lock_map_for_ingest(session: Session, *, map_id: int) -> Map:
    """Lock the map's row until the transaction ends, and return it. Raises NotFound.

    On Postgres, ``SELECT ... FOR UPDATE`` serialises the ingests of one map, so that its
    keyframe ids are handed out in commit order: an index that has seen id ``h`` has then seen
    every committed keyframe of the map with a smaller id (the high-water mark invariant). On
    SQLite one writer at a time gives the same order (see ``begin_write``).
    """
    row = session.execute(
        select(Map).where(Map.id == map_id).with_for_update().execution_options(populate_existing=True)
    ).scalar_one_or_none()
    if row is None:
        raise NotFound(f"map {map_id} does not exist")
    return row


# --------------------------------------------------------------------------- sessions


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
    T_map_session: npt.ArrayLike | None = None,
    closed: bool = False,
    next_index: int = 0,
) -> DriveSession:
    """A new drive session in map ``map_id`` (raises NotFound), aligned by ``T_map_session``.

    ``closed`` sessions (imported ones) take no frames; ``next_index`` says where their drive ended.
    """
    get_map(session, map_id=map_id)
    _check_text("vehicle id", vehicle_id, NAME_LEN)
    if width <= 0 or height <= 0:
        raise InvalidInput(f"image size must be positive, got {width}x{height}")
    if mount_height_m is not None and not 0 < mount_height_m <= 10:
        raise InvalidInput(f"camera mount height must be in (0, 10] m, got {mount_height_m}")
    row = DriveSession(
        map_id=map_id,
        vehicle_id=vehicle_id,
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        width=width,
        height=height,
        mount_height_m=mount_height_m,
        T_map_session=identity_pose() if T_map_session is None else pose_to_3x4(T_map_session),
        next_index=next_index,
        closed=closed,
    )
    session.add(row)
    session.flush()
    return row


def get_session(session: Session, *, session_id: int, map_id: int | None = None) -> DriveSession:
    """The session ``session_id`` (of map ``map_id``, if given). Raises NotFound."""
    row = session.get(DriveSession, session_id)
    if row is None or (map_id is not None and row.map_id != map_id):
        where = f" in map {map_id}" if map_id is not None else ""
        raise NotFound(f"session {session_id} does not exist{where}")
    return row


def list_sessions(session: Session, *, map_id: int) -> list[DriveSession]:
    """The sessions of a map by id (raises NotFound for an unknown map)."""
    get_map(session, map_id=map_id)
    return list(session.scalars(select(DriveSession).where(DriveSession.map_id == map_id).order_by(DriveSession.id)))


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


def get_session_summary(session: Session, *, session_id: int) -> SessionSummary:
    """One session with its counts, in one query. Raises NotFound."""
    frames = select(func.count(Frame.id)).where(Frame.session_id == DriveSession.id).correlate(DriveSession)
    keyframes = select(func.count(Keyframe.id)).where(Keyframe.session_id == DriveSession.id).correlate(DriveSession)
    row = session.execute(
        select(DriveSession, frames.scalar_subquery(), keyframes.scalar_subquery()).where(DriveSession.id == session_id)
    ).one_or_none()
    if row is None:
        raise NotFound(f"session {session_id} does not exist")
    return SessionSummary(row[0], int(row[1]), int(row[2]))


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


# --------------------------------------------------------------------------- ingest


@dataclass(frozen=True)
class NewKeyframe:
    """What a frame selected as keyframe adds to the map.

    Shape: ``pose_map`` (3, 4), (12,) or (4, 4), in the map frame; ``embedding`` (d,).
    """

    pose_map: npt.ArrayLike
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
) -> AppendResult:
    """Append one batch of frames (and their keyframes) to a session, in the caller's transaction.

    The batch must continue the session: its indices are ``next_index, next_index + 1, ...``
    (else Conflict, which is what a retried batch without Idempotency-Key meets). Keyframes get
    the map's current encoder version and must have the dimension of the map's other
    keyframes of that version (else InvalidInput). The session's tail becomes
    ``tail_image`` and ``tail_pose`` (default: the pose of the last frame).

    Nothing is committed; on any error the caller rolls back and nothing of the batch is stored.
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
            pose=pose_to_3x4(frame.keyframe.pose_map),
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
    session.flush()
    return AppendResult(session=drive, frames=frame_rows, keyframes=keyframes)


@dataclass(frozen=True)
class ImportedKeyframe:
    """A keyframe of a map bundle, for :func:`import_keyframes`. Shape: pose (3, 4), embedding (d,)."""

    session_id: int
    frame_index: int
    timestamp: float
    pose: npt.ArrayLike
    embedding: npt.ArrayLike
    image_jpeg: bytes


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
                embedding=blob,
                embedding_dim=len(blob) // 4,
                image_jpeg=kf.image_jpeg,
                encoder_version=map_row.encoder_version,
            )
        )
    session.add_all(rows)
    session.flush()
    return [r.id for r in rows]


# --------------------------------------------------------------------------- keyframes


@dataclass(frozen=True)
class KeyframeVectors:
    """Keyframe ids and embeddings, in id order. Shape: ``ids`` (N,) int64, ``embeddings`` (N, d)."""

    ids: npt.NDArray[np.int64]
    embeddings: EmbeddingArray

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass(frozen=True)
class KeyframeStats:
    """Facts about a map's keyframes of one encoder version (for index consistency checks)."""

    count: int
    max_id: int | None
    dim: int | None
    count_up_to: int  # how many have id <= the ``up_to_id`` asked for


def keyframes_after(
    session: Session, *, map_id: int, after_id: int, limit: int, encoder_version: str | None = None
) -> KeyframeVectors:
    """The embeddings of up to ``limit`` keyframes of a map with id > ``after_id``, by id.

    This is how an index catches up: page with ``after_id = result.ids[-1]`` until empty.
    Only keyframes of ``encoder_version`` if given (embeddings of two encoders do not mix).
    """
    if limit <= 0:
        raise ValueError(f"limit must be positive, got {limit}")
    query = select(Keyframe.id, Keyframe.embedding, Keyframe.embedding_dim).where(
        Keyframe.map_id == map_id, Keyframe.id > after_id
    )
    if encoder_version is not None:
        query = query.where(Keyframe.encoder_version == encoder_version)
    rows = session.execute(query.order_by(Keyframe.id).limit(limit)).all()
    if not rows:
        return KeyframeVectors(np.zeros(0, dtype=np.int64), np.zeros((0, 0), dtype=np.float32))
    dims = {dim for _, _, dim in rows}
    if len(dims) != 1:
        raise ServiceError(f"map {map_id}: keyframes with mixed embedding dims {sorted(dims)} in one version")
    (dim,) = dims
    ids = np.fromiter((i for i, _, _ in rows), dtype=np.int64, count=len(rows))
    flat = np.frombuffer(b"".join(bytes(blob) for _, blob, _ in rows), dtype="<f4")
    return KeyframeVectors(ids, flat.astype(np.float32).reshape(len(rows), dim))


def keyframe_stats(session: Session, *, map_id: int, encoder_version: str, up_to_id: int = -1) -> KeyframeStats:
    """Count, largest id and dim of a map's keyframes of ``encoder_version``, in one query."""
    count, max_id, min_dim, max_dim, count_up_to = session.execute(
        select(
            func.count(Keyframe.id),
            func.max(Keyframe.id),
            func.min(Keyframe.embedding_dim),
            func.max(Keyframe.embedding_dim),
            func.coalesce(func.sum(case((Keyframe.id <= up_to_id, 1), else_=0)), 0),
        ).where(Keyframe.map_id == map_id, Keyframe.encoder_version == encoder_version)
    ).one()
    if min_dim != max_dim:
        raise ServiceError(f"map {map_id}: keyframes with mixed embedding dims {min_dim}..{max_dim}")
    return KeyframeStats(count=int(count), max_id=max_id, dim=min_dim, count_up_to=int(count_up_to))


def count_keyframes(session: Session, *, map_id: int, encoder_version: str, after_id: int, up_to_id: int) -> int:
    """How many keyframes of a map and encoder version have ``after_id < id <= up_to_id``."""
    return int(
        session.scalar(
            select(func.count(Keyframe.id)).where(
                Keyframe.map_id == map_id,
                Keyframe.encoder_version == encoder_version,
                Keyframe.id > after_id,
                Keyframe.id <= up_to_id,
            )
        )
        or 0
    )


@dataclass(frozen=True)
class KeyframePoses:
    """Keyframe ids, map-frame poses and sessions. Shape: ids (N,), poses (N, 3, 4), session_ids (N,)."""

    ids: npt.NDArray[np.int64]
    poses: npt.NDArray[np.float64]
    session_ids: npt.NDArray[np.int64]


def keyframe_poses_after(session: Session, *, map_id: int, after_id: int) -> KeyframePoses:
    """The poses of a map's keyframes with id > ``after_id``, by id (for in-memory pose caches)."""
    rows = session.execute(
        select(Keyframe.id, Keyframe.pose, Keyframe.session_id)
        .where(Keyframe.map_id == map_id, Keyframe.id > after_id)
        .order_by(Keyframe.id)
    ).all()
    n = len(rows)
    return KeyframePoses(
        ids=np.fromiter((r[0] for r in rows), dtype=np.int64, count=n),
        poses=np.stack([r[1] for r in rows]) if rows else np.zeros((0, 3, 4)),
        session_ids=np.fromiter((r[2] for r in rows), dtype=np.int64, count=n),
    )


def keyframe_images(session: Session, *, map_id: int, page: int = 500) -> Iterator[tuple[int, bytes]]:
    """(id, JPEG bytes) of every keyframe of a map, by id, read a page at a time."""
    after = -1
    while True:
        rows = session.execute(
            select(Keyframe.id, Keyframe.image_jpeg)
            .where(Keyframe.map_id == map_id, Keyframe.id > after)
            .order_by(Keyframe.id)
            .limit(page)
        ).all()
        for kid, jpeg in rows:
            yield int(kid), bytes(jpeg)
        if len(rows) < page:
            return
        after = int(rows[-1][0])


def keyframe_page(session: Session, *, map_id: int, offset: int = 0, limit: int = 100) -> list[Keyframe]:
    """A page of a map's keyframes by id (images are not loaded until accessed)."""
    return list(
        session.scalars(
            select(Keyframe).where(Keyframe.map_id == map_id).order_by(Keyframe.id).offset(offset).limit(limit)
        )
    )


def get_keyframe(session: Session, *, keyframe_id: int, map_id: int | None = None) -> Keyframe:
    """The keyframe ``keyframe_id`` (of map ``map_id``, if given). Raises NotFound."""
    row = session.get(Keyframe, keyframe_id)
    if row is None or (map_id is not None and row.map_id != map_id):
        where = f" in map {map_id}" if map_id is not None else ""
        raise NotFound(f"keyframe {keyframe_id} does not exist{where}")
    return row


def keyframes_by_ids(session: Session, *, map_id: int, ids: Sequence[int]) -> list[Keyframe]:
    """The keyframes of a map with these ids, in the order given (unknown ids are left out)."""
    wanted = [int(i) for i in ids if int(i) >= 0]  # FAISS pads missing neighbours with -1
    if not wanted:
        return []
    rows = session.scalars(select(Keyframe).where(Keyframe.map_id == map_id, Keyframe.id.in_(set(wanted))))
    by_id = {row.id: row for row in rows}
    return [by_id[i] for i in wanted if i in by_id]


# --------------------------------------------------------------------------- trajectories


@dataclass(frozen=True)
class Trajectory:
    """The frames of a session in index order.

    Shape: ``index`` (N,) int64, ``timestamp`` (N,) float64, ``pose`` (N, 3, 4) float64 in the
    session frame, ``keyframe_id`` (N,) int64 with -1 where the frame is not a keyframe;
    ``T_map_session`` (3, 4) maps these poses into the map frame.
    """

    session_id: int
    T_map_session: PoseArray
    index: npt.NDArray[np.int64]
    timestamp: npt.NDArray[np.float64]
    pose: npt.NDArray[np.float64]
    keyframe_id: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.index.shape[0])


def session_trajectory(session: Session, *, session_id: int) -> Trajectory:
    """The whole trajectory of a session. Raises NotFound."""
    drive = get_session(session, session_id=session_id)
    rows = session.execute(
        select(Frame.index, Frame.timestamp, Frame.pose, Frame.keyframe_id)
        .where(Frame.session_id == session_id)
        .order_by(Frame.index)
    ).all()
    n = len(rows)
    return Trajectory(
        session_id=session_id,
        T_map_session=drive.T_map_session,
        index=np.fromiter((r[0] for r in rows), dtype=np.int64, count=n),
        timestamp=np.fromiter((r[1] for r in rows), dtype=np.float64, count=n),
        pose=np.stack([r[2] for r in rows]) if rows else np.zeros((0, 3, 4)),
        keyframe_id=np.fromiter((-1 if r[3] is None else r[3] for r in rows), dtype=np.int64, count=n),
    )


# --------------------------------------------------------------------------- idempotency


def idempotency_get(session: Session, *, scope: str, key: str) -> IdempotencyRecord | None:
    """The record of (scope, key), if any."""
    return session.scalars(
        select(IdempotencyRecord)
        .where(IdempotencyRecord.scope == scope, IdempotencyRecord.key == key)
        .execution_options(populate_existing=True)
    ).one_or_none()


def idempotency_begin(
    session: Session, *, scope: str, key: str, request_hash: str, stale_after: timedelta | None = None
) -> IdempotencyRecord:
    """Claim (scope, key) for a request, or return the completed record to replay.

    - New key: an ``in_flight`` record is created and returned. Commit it before doing the
      work, so that concurrent requests with the key see it.
    - Completed with the same ``request_hash``: that record is returned (``status ==
      "completed"``); the caller replays ``status_code`` and ``response_json``.
    - Another ``request_hash``: IdempotencyMismatch (422).
    - Still in flight: IdempotencyInFlight (409), unless it began more than ``stale_after``
      ago (its worker presumably died), in which case it is taken over and returned.
    """
    _check_text("idempotency scope", scope, KEY_LEN)
    _check_text("idempotency key", key, KEY_LEN)
    record = IdempotencyRecord(scope=scope, key=key, request_hash=request_hash, status=IDEMPOTENCY_IN_FLIGHT)
    try:
        with session.begin_nested():
            session.add(record)
        return record
    except IntegrityError:
        pass
    existing = idempotency_get(session, scope=scope, key=key)
    if existing is None:  # deleted (released) between our insert and this read: the caller may retry
        raise IdempotencyInFlight(f"idempotency key {key!r} is being processed; retry")
    if existing.request_hash != request_hash:
        raise IdempotencyMismatch(f"idempotency key {key!r} was used with a different request")
    if existing.status == IDEMPOTENCY_COMPLETED:
        return existing
    if stale_after is not None:
        now = utcnow()
        taken = session.execute(
            update(IdempotencyRecord)
            .where(
                IdempotencyRecord.id == existing.id,
                IdempotencyRecord.status == IDEMPOTENCY_IN_FLIGHT,
                IdempotencyRecord.created_at < now - stale_after,
            )
            .values(created_at=now)
            .execution_options(synchronize_session=False)
        )
        if taken.rowcount == 1:  # type: ignore[attr-defined]
            session.refresh(existing)
            return existing
    raise IdempotencyInFlight(f"a request with idempotency key {key!r} is still in flight")


def idempotency_complete(
    session: Session, *, record: IdempotencyRecord, status_code: int, response_json: str
) -> IdempotencyRecord:
    """Store the response of a claimed request; do it in the transaction of the work itself."""
    if record.status != IDEMPOTENCY_IN_FLIGHT:
        raise Conflict(f"idempotency record {record.id} is already {record.status}")
    record.status = IDEMPOTENCY_COMPLETED
    record.status_code = status_code
    record.response_json = response_json
    record.completed_at = utcnow()
    session.flush()
    return record


def idempotency_release(session: Session, *, record: IdempotencyRecord) -> None:
    """Forget an in-flight claim whose request failed, so that the client may retry the key."""
    session.execute(
        delete(IdempotencyRecord)
        .where(IdempotencyRecord.id == record.id, IdempotencyRecord.status == IDEMPOTENCY_IN_FLIGHT)
        .execution_options(synchronize_session=False)
    )


__all__ = [
    "AppendResult",
    "ImportedKeyframe",
    "KeyframePoses",
    "KeyframeStats",
    "KeyframeVectors",
    "MapSummary",
    "NewFrame",
    "NewKeyframe",
    "Trajectory",
    "append_frames",
    "count_keyframes",
    "count_maps",
    "create_map",
    "create_session",
    "delete_map",
    "get_keyframe",
    "get_map",
    "get_map_summary",
    "get_session",
    "get_session_summary",
    "idempotency_begin",
    "idempotency_complete",
    "idempotency_get",
    "idempotency_release",
    "import_keyframes",
    "keyframe_images",
    "keyframe_page",
    "keyframe_poses_after",
    "keyframe_stats",
    "keyframes_after",
    "keyframes_by_ids",
    "last_keyframe_of_session",
    "list_maps",
    "list_sessions",
    "lock_map_for_ingest",
    "session_trajectory",
    "set_session_alignment",
]
