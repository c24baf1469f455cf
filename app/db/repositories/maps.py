"""Maps: create, read, list with their counts, delete, and the row lock that orders a map's writes."""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

from sqlalchemy import Select, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.errors import (
    Conflict,
    NotFound,
)
from app.db.models import (
    NAME_LEN,
    VERSION_LEN,
    DriveSession,
    Frame,
    Keyframe,
    Map,
    MapBuilderState,
)
from app.db.notify import announce_map_change
from app.db.repositories._common import check_id, check_text


@dataclass(frozen=True)
class MapSummary:
    """A map with the number of sessions, frames and keyframes it holds."""

    map: Map
    session_count: int
    frame_count: int
    keyframe_count: int


def create_map(session: Session, *, name: str, encoder_version: str, description: str = "") -> Map:
    """A new map. Raises Conflict if the name is taken, InvalidInput if it is empty or too long."""
    check_text("map name", name, NAME_LEN)
    check_text("encoder version", encoder_version, VERSION_LEN)
    row = Map(name=name, description=description, encoder_version=encoder_version)
    try:
        with session.begin_nested():
            session.add(row)
    except IntegrityError as exc:
        raise Conflict(f"a map named {name!r} already exists") from exc
    session.add(MapBuilderState(map_id=row.id, keyframe_hwm=0, lease_token=0))
    session.flush()
    return row


def get_map(session: Session, *, map_id: int) -> Map:
    """The map ``map_id``. Raises NotFound."""
    row = session.get(Map, check_id("map", map_id))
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


def list_maps(
    session: Session, *, offset: int = 0, limit: int = 100, map_ids: Collection[int] | None = None
) -> list[MapSummary]:
    """A page of maps by id (of ``map_ids`` only, if given), each with its counts, in one query."""
    query = _map_summaries()
    if map_ids is not None:
        query = query.where(Map.id.in_([int(m) for m in map_ids]))
    rows = session.execute(query.order_by(Map.id).offset(offset).limit(limit)).all()
    return [MapSummary(m, s, f, k) for m, s, f, k in rows]


def count_maps(session: Session, *, map_ids: Collection[int] | None = None) -> int:
    query = select(func.count(Map.id))
    if map_ids is not None:
        query = query.where(Map.id.in_([int(m) for m in map_ids]))
    return int(session.scalar(query) or 0)


def get_map_summary(session: Session, *, map_id: int) -> MapSummary:
    """One map with its counts. Raises NotFound."""
    row = session.execute(_map_summaries().where(Map.id == check_id("map", map_id))).one_or_none()
    if row is None:
        raise NotFound(f"map {map_id} does not exist")
    m, s, f, k = row
    return MapSummary(m, s, f, k)


def delete_map(session: Session, *, map_id: int) -> None:
    """Delete a map; the database cascades to its sessions, frames and keyframes. Raises NotFound.

    The map's FAISS index is not the database's business: drop it after the commit (the other
    replicas drop theirs when they hear of it, ``announce_map_change``).
    """
    session.delete(get_map(session, map_id=map_id))
    session.flush()
    announce_map_change(session, map_id=map_id)


def lock_map_for_ingest(session: Session, *, map_id: int) -> Map:
    """Lock the map's row until the transaction ends, and return it. Raises NotFound.

    On Postgres, ``SELECT ... FOR UPDATE`` serialises the ingests of one map, so that its
    keyframe ids are handed out in commit order: an index that has seen id ``h`` has then seen
    every committed keyframe of the map with a smaller id (the high-water mark invariant). On
    SQLite one writer at a time gives the same order (see ``begin_write``).
    """
    row = session.execute(
        select(Map).where(Map.id == check_id("map", map_id)).with_for_update().execution_options(populate_existing=True)
    ).scalar_one_or_none()
    if row is None:
        raise NotFound(f"map {map_id} does not exist")
    return row
