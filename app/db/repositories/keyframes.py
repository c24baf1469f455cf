"""Keyframes: embeddings and poses paged by id (how indexes and caches catch up), images, lookups."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from app.core.errors import (
    NotFound,
    ServiceError,
)
from app.db.models import (
    Keyframe,
)
from app.db.repositories._common import check_id, column, pose_column
from app.db.types import (
    EmbeddingArray,
)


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
    ids = column(rows, 0)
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
    return KeyframePoses(
        ids=column(rows, 0),
        poses=pose_column(rows, 1),
        session_ids=column(rows, 2),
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


def keyframe_images_of(
    session: Session, *, map_id: int, ids: Sequence[int], page: int = 256
) -> Iterator[tuple[int, bytes]]:
    """(id, JPEG bytes) of the given keyframes of a map, by id, read a page of ids at a time;
    ids that are not the map's (or no longer exist) are left out."""
    wanted = sorted({int(i) for i in ids})
    for start in range(0, len(wanted), page):
        rows = session.execute(
            select(Keyframe.id, Keyframe.image_jpeg)
            .where(Keyframe.map_id == map_id, Keyframe.id.in_(wanted[start : start + page]))
            .order_by(Keyframe.id)
        ).all()
        for kid, jpeg in rows:
            yield int(kid), bytes(jpeg)


def keyframe_page(session: Session, *, map_id: int, offset: int = 0, limit: int = 100) -> list[Keyframe]:
    """A page of a map's keyframes by id (images are not loaded until accessed)."""
    return list(
        session.scalars(
            select(Keyframe).where(Keyframe.map_id == map_id).order_by(Keyframe.id).offset(offset).limit(limit)
        )
    )


def get_keyframe(session: Session, *, keyframe_id: int, map_id: int | None = None) -> Keyframe:
    """The keyframe ``keyframe_id`` (of map ``map_id``, if given). Raises NotFound."""
    row = session.get(Keyframe, check_id("keyframe", keyframe_id))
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


@dataclass(frozen=True)
class SessionKeyframePoses:
    """A session's keyframes by frame index. Shape: frame_index (K,), poses and raw (K, 3, 4)."""

    ids: npt.NDArray[np.int64]
    frame_index: npt.NDArray[np.int64]
    poses: npt.NDArray[np.float64]
    raw: npt.NDArray[np.float64]


def session_keyframe_poses(session: Session, *, session_id: int) -> SessionKeyframePoses:
    """Map-frame and raw VO poses of a session's keyframes, in frame order (what its frames follow)."""
    rows = session.execute(
        select(Keyframe.id, Keyframe.frame_index, Keyframe.pose, Keyframe.pose_session)
        .where(Keyframe.session_id == session_id)
        .order_by(Keyframe.frame_index)
    ).all()
    return SessionKeyframePoses(
        ids=column(rows, 0),
        frame_index=column(rows, 1),
        poses=pose_column(rows, 2),
        raw=pose_column(rows, 3),
    )
