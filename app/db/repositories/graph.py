"""The pose graph and the map-building worker's state: edges, claims, optimised poses."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

import numpy as np
import numpy.typing as npt
from sqlalchemy import bindparam, delete, exists, func, select, update
from sqlalchemy.orm import Session

from app.core.errors import Conflict, NotFound
from app.db.models import (
    EDGE_ACCEPTED,
    EDGE_INTER_SESSION,
    EDGE_LOOP,
    EDGE_ODOMETRY,
    DriveSession,
    GraphEdge,
    Keyframe,
    Map,
    MapBuilderState,
)
from app.db.notify import announce_map_change
from app.db.repositories._common import column, pose_column
from app.db.types import pose_to_3x4, unpack_embedding, utcnow


class LeaseLost(Conflict):
    """The worker's claim on a map was taken over (it ran past its lease): its result is void."""


# --------------------------------------------------------------------------- claims


@dataclass(frozen=True)
class Claim:
    """A worker's hold on one map's work: the map, the fencing token, where it starts from."""

    map_id: int
    token: int
    keyframe_hwm: int
    owner: str
    needs_optimise: bool = False


def ensure_builder_state(session: Session, *, map_id: int) -> MapBuilderState:
    """The map's worker state row, made if missing (maps made before the worker existed)."""
    row = session.get(MapBuilderState, map_id)
    if row is None:
        row = MapBuilderState(map_id=map_id, keyframe_hwm=0, lease_token=0)
        session.add(row)
        session.flush()
    return row


def claim_map_work(
    session: Session, *, owner: str, lease: timedelta, map_id: int | None = None, force: bool = False
) -> Claim | None:
    """Claim a map with keyframes past its high-water mark (or ``map_id``), or None.

    On Postgres the candidate row is read ``FOR UPDATE SKIP LOCKED``: two workers looking at
    once take different maps, never the same. On SQLite the caller's ``begin_write`` already
    holds the database's write lock. A map whose lease is held and unexpired is not claimed;
    an expired lease (its worker died) is taken over, and the token grows so that the old
    holder can no longer commit. ``force`` claims ``map_id`` even with no new keyframes (a merge).
    Commit right after, so the lease is visible; the work itself runs outside this transaction.
    """
    now = utcnow()
    pending = (
        exists().where(Keyframe.map_id == MapBuilderState.map_id, Keyframe.id > MapBuilderState.keyframe_hwm)
    ) | MapBuilderState.needs_optimise.is_(True)
    free = (MapBuilderState.lease_until.is_(None)) | (MapBuilderState.lease_until < now)
    query = select(MapBuilderState).where(free)
    if map_id is not None:
        query = query.where(MapBuilderState.map_id == map_id)
    if not force:
        query = query.where(pending)
    row = session.scalars(
        query.order_by(MapBuilderState.updated_at).limit(1).with_for_update(skip_locked=True)
    ).one_or_none()
    if row is None:
        return None
    row.lease_owner = owner
    row.lease_until = now + lease
    row.lease_token = row.lease_token + 1
    session.flush()
    return Claim(
        map_id=row.map_id,
        token=row.lease_token,
        keyframe_hwm=int(row.keyframe_hwm),
        owner=owner,
        needs_optimise=bool(row.needs_optimise) or force,
    )


def renew_claim(session: Session, *, claim: Claim, lease: timedelta) -> None:
    """Push the lease out while the work runs. Raises LeaseLost if it was taken over."""
    done = session.execute(
        update(MapBuilderState)
        .where(MapBuilderState.map_id == claim.map_id, MapBuilderState.lease_token == claim.token)
        .values(lease_until=utcnow() + lease)
        .execution_options(synchronize_session=False)
    )
    if done.rowcount != 1:  # type: ignore[attr-defined]
        raise LeaseLost(f"map {claim.map_id}: the worker's lease was taken over")


def finish_claim(session: Session, *, claim: Claim, keyframe_hwm: int) -> None:
    """Record the new high-water mark and release the lease, in the caller's (result) transaction.

    Raises LeaseLost, and the caller rolls everything back, if another worker took the map over.
    """
    done = session.execute(
        update(MapBuilderState)
        .where(MapBuilderState.map_id == claim.map_id, MapBuilderState.lease_token == claim.token)
        .values(
            keyframe_hwm=keyframe_hwm, lease_owner=None, lease_until=None, needs_optimise=False, updated_at=utcnow()
        )
        .execution_options(synchronize_session=False)
    )
    if done.rowcount != 1:  # type: ignore[attr-defined]
        raise LeaseLost(f"map {claim.map_id}: the worker's lease was taken over")


def release_claim(session: Session, *, claim: Claim) -> None:
    """Give a claim back without a result (the work failed); the map is retried later."""
    session.execute(
        update(MapBuilderState)
        .where(MapBuilderState.map_id == claim.map_id, MapBuilderState.lease_token == claim.token)
        .values(lease_owner=None, lease_until=None, updated_at=utcnow())
        .execution_options(synchronize_session=False)
    )


@dataclass(frozen=True)
class BuilderLag:
    """How far the worker is behind on a map: keyframes past its high-water mark."""

    map_id: int
    keyframe_hwm: int
    pending_keyframes: int
    lease_owner: str | None
    lease_until: datetime | None


def builder_lags(session: Session) -> dict[int, int]:
    """Keyframes past the worker's high-water mark, per map, in one query (for /metrics)."""
    rows = session.execute(
        select(MapBuilderState.map_id, func.count(Keyframe.id))
        .join(Keyframe, (Keyframe.map_id == MapBuilderState.map_id) & (Keyframe.id > MapBuilderState.keyframe_hwm))
        .group_by(MapBuilderState.map_id)
    ).all()
    lags = {int(m): 0 for m in session.scalars(select(MapBuilderState.map_id))}
    lags.update({int(m): int(n) for m, n in rows})
    return lags


def builder_lag(session: Session, *, map_id: int) -> BuilderLag:
    state = session.get(MapBuilderState, map_id)
    hwm = 0 if state is None else int(state.keyframe_hwm)
    pending = int(
        session.scalar(select(func.count(Keyframe.id)).where(Keyframe.map_id == map_id, Keyframe.id > hwm)) or 0
    )
    return BuilderLag(
        map_id, hwm, pending, None if state is None else state.lease_owner, None if state is None else state.lease_until
    )


# --------------------------------------------------------------------------- the graph as the worker reads it


@dataclass(frozen=True)
class GraphKeyframes:
    """Every keyframe of a map, in id order. Shape: poses and raw (N, 3, 4), embeddings (N, d)."""

    ids: npt.NDArray[np.int64]
    sessions: npt.NDArray[np.int64]
    frame_index: npt.NDArray[np.int64]
    poses: npt.NDArray[np.float64]
    raw: npt.NDArray[np.float64]
    embeddings: npt.NDArray[np.float32]


def graph_keyframes(session: Session, *, map_id: int) -> GraphKeyframes:
    rows = session.execute(
        select(
            Keyframe.id,
            Keyframe.session_id,
            Keyframe.frame_index,
            Keyframe.pose,
            Keyframe.pose_session,
            Keyframe.embedding,
            Keyframe.embedding_dim,
        )
        .where(Keyframe.map_id == map_id)
        .order_by(Keyframe.id)
    ).all()
    dim = int(rows[0][6]) if rows else 0
    return GraphKeyframes(
        ids=column(rows, 0),
        sessions=column(rows, 1),
        frame_index=column(rows, 2),
        poses=pose_column(rows, 3),
        raw=pose_column(rows, 4),
        embeddings=np.stack([unpack_embedding(bytes(r[5]), dim) for r in rows])
        if rows
        else np.zeros((0, 0), np.float32),
    )


@dataclass(frozen=True)
class EdgeRow:
    """One stored edge. Shape: T (3, 4) T_source_target; sigmas (6,)."""

    id: int
    kind: str
    status: str
    source_id: int
    target_id: int
    T: npt.NDArray[np.float64]
    sigmas: npt.NDArray[np.float64]
    stats: dict[str, float]


def graph_edges(session: Session, *, map_id: int, statuses: Sequence[str] | None = None) -> list[EdgeRow]:
    """The edges of a map by id (of the given statuses, if given)."""
    query = select(GraphEdge).where(GraphEdge.map_id == map_id)
    if statuses is not None:
        query = query.where(GraphEdge.status.in_(list(statuses)))
    return [
        EdgeRow(
            e.id,
            e.kind,
            e.status,
            e.source_id,
            e.target_id,
            e.T,
            np.frombuffer(e.sigmas, dtype="<f8").copy(),
            json.loads(e.stats or "{}"),
        )
        for e in session.scalars(query.order_by(GraphEdge.id))
    ]


@dataclass(frozen=True)
class NewEdge:
    """An edge to store. Shape: T (4, 4) or (3, 4) T_source_target; sigmas (6,)."""

    kind: str
    status: str
    source_id: int
    target_id: int
    T: npt.ArrayLike
    sigmas: npt.ArrayLike
    stats: Mapping[str, float]


def add_edges(session: Session, *, map_id: int, edges: Sequence[NewEdge]) -> list[int]:
    rows = [
        GraphEdge(
            map_id=map_id,
            kind=e.kind,
            status=e.status,
            source_id=int(e.source_id),
            target_id=int(e.target_id),
            T=pose_to_3x4(e.T),
            sigmas=np.asarray(e.sigmas, dtype="<f8").reshape(6).tobytes(),
            stats=json.dumps({k: float(v) for k, v in e.stats.items()}),
        )
        for e in edges
    ]
    session.add_all(rows)
    session.flush()
    return [r.id for r in rows]


def set_edge_status(session: Session, *, edge_ids: Sequence[int], status: str) -> None:
    if edge_ids:
        session.execute(
            update(GraphEdge)
            .where(GraphEdge.id.in_([int(i) for i in edge_ids]))
            .values(status=status)
            .execution_options(synchronize_session=False)
        )


def delete_edges(session: Session, *, edge_ids: Sequence[int]) -> None:
    if edge_ids:
        session.execute(
            delete(GraphEdge)
            .where(GraphEdge.id.in_([int(i) for i in edge_ids]))
            .execution_options(synchronize_session=False)
        )


def set_keyframe_poses(session: Session, *, poses: Mapping[int, npt.ArrayLike]) -> int:
    """Write optimised map-frame poses (id -> (4, 4) or (3, 4)) in one executemany."""
    if not poses:
        return 0
    stmt = (
        update(Keyframe.__table__)  # type: ignore[arg-type]
        .where(Keyframe.__table__.c.id == bindparam("kid"))
        .values(pose=bindparam("new_pose"))
    )
    session.execute(
        stmt,
        [{"kid": int(k), "new_pose": pose_to_3x4(v)} for k, v in poses.items()],
        execution_options={"synchronize_session": False},
    )
    return len(poses)


def keyframes_of_sessions_after(
    session: Session, *, session_ids: Sequence[int], after_id: int
) -> list[tuple[int, int, npt.NDArray[np.float64]]]:
    """(id, session id, raw pose (3, 4)) of the sessions' keyframes with id > ``after_id``."""
    if not session_ids:
        return []
    rows = session.execute(
        select(Keyframe.id, Keyframe.session_id, Keyframe.pose_session).where(
            Keyframe.session_id.in_([int(s) for s in session_ids]), Keyframe.id > after_id
        )
    ).all()
    return [(int(a), int(b), c) for a, b, c in rows]


def set_session_frame(session: Session, *, session_id: int, T_map_session: npt.ArrayLike, aligned: bool) -> None:
    """A session's alignment into the map frame, and whether it is in the map's main component."""
    row = session.get(DriveSession, session_id)
    if row is None:
        raise NotFound(f"session {session_id} does not exist")
    row.T_map_session = pose_to_3x4(T_map_session)
    row.aligned = aligned
    session.flush()


def bump_revision(session: Session, *, map_id: int) -> int:
    """Mark the map's poses as rewritten (an optimisation): caches reload them, and the other
    replicas hear of it at commit (``announce_map_change``)."""
    row = session.get(Map, map_id)
    if row is None:
        raise NotFound(f"map {map_id} does not exist")
    row.revision = int(row.revision) + 1
    row.optimised_at = utcnow()
    session.flush()
    announce_map_change(session, map_id=map_id)
    return row.revision


@dataclass(frozen=True)
class GraphCounts:
    loop_edges: int  # accepted loop and inter-session edges
    odometry_edges: int
    outlier_edges: int


def graph_counts(session: Session, *, map_id: int) -> GraphCounts:
    rows = session.execute(
        select(GraphEdge.kind, GraphEdge.status, func.count(GraphEdge.id))
        .where(GraphEdge.map_id == map_id)
        .group_by(GraphEdge.kind, GraphEdge.status)
    ).all()
    loops = sum(n for k, s, n in rows if k in (EDGE_LOOP, EDGE_INTER_SESSION) and s == EDGE_ACCEPTED)
    odo = sum(n for k, _, n in rows if k == EDGE_ODOMETRY)
    outliers = sum(n for _, s, n in rows if s == "outlier")
    return GraphCounts(int(loops), int(odo), int(outliers))


def sessions_with_keyframes(session: Session, *, map_id: int) -> set[int]:
    return {int(i) for i in session.scalars(select(Keyframe.session_id).where(Keyframe.map_id == map_id).distinct())}


def session_links(session: Session, *, map_id: int) -> list[tuple[int, int]]:
    """Pairs of sessions joined by an accepted inter-session edge (for the map's components)."""
    src = Keyframe.__table__.alias("src")
    dst = Keyframe.__table__.alias("dst")
    rows = session.execute(
        select(src.c.session_id, dst.c.session_id)
        .select_from(GraphEdge)
        .join(src, src.c.id == GraphEdge.source_id)
        .join(dst, dst.c.id == GraphEdge.target_id)
        .where(
            GraphEdge.map_id == map_id,
            GraphEdge.kind == EDGE_INTER_SESSION,
            GraphEdge.status != "pending",
        )
        .distinct()
    ).all()
    return [(int(a), int(b)) for a, b in rows]


def move_map_contents(session: Session, *, source_id: int, target_id: int) -> list[int]:
    """Move every session, keyframe and edge of map ``source_id`` into ``target_id`` (a merge).

    Ids are kept. The moved sessions become unaligned: they are in the source's frame until
    the target's worker aligns them. Returns their ids. The caller locks both maps and deletes
    the source after.
    """
    moved = list(session.scalars(select(DriveSession.id).where(DriveSession.map_id == source_id)))
    for table in (DriveSession, Keyframe, GraphEdge):
        session.execute(
            update(table)
            .where(table.map_id == source_id)
            .values(map_id=target_id)
            .execution_options(synchronize_session=False)
        )
    if moved:
        session.execute(
            update(DriveSession)
            .where(DriveSession.id.in_(moved))
            .values(aligned=False)
            .execution_options(synchronize_session=False)
        )
    announce_map_change(session, map_id=target_id)  # keyframes arrive below its high-water mark
    return [int(i) for i in moved]


def request_optimisation(session: Session, *, map_id: int) -> None:
    """Have the map's next worker job optimise it even without new keyframes."""
    session.execute(
        update(MapBuilderState)
        .where(MapBuilderState.map_id == map_id)
        .values(needs_optimise=True)
        .execution_options(synchronize_session=False)
    )


def raise_builder_hwm(session: Session, *, map_id: int, at_least: int) -> None:
    session.execute(
        update(MapBuilderState)
        .where(MapBuilderState.map_id == map_id, MapBuilderState.keyframe_hwm < at_least)
        .values(keyframe_hwm=at_least)
        .execution_options(synchronize_session=False)
    )
