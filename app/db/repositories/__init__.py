"""The queries of the service: every read and write of the database goes through here.

One module per aggregate (``maps``, ``sessions``, ``frames``, ``keyframes``, ``trajectories``,
``idempotency``, ``graph``); this package re-exports their names, so callers write
``from app.db import repositories as repo`` and ``repo.append_frames(...)``.

Functions take a SQLAlchemy ``Session`` and keyword arguments. They flush but never commit:
the caller (a domain service) owns the transaction, so that one ingest is one commit. They
raise the service's errors (``NotFound``, ``Conflict``, ``InvalidInput`` ...) for what a
client did wrong, and let database errors propagate for the rest.

Write transactions should start with ``app.db.engine.begin_write(session)`` (SQLite writers
then queue instead of failing); an ingest also calls ``lock_map_for_ingest`` (done for you by
``append_frames``), which keeps the keyframe ids of a map in commit order on Postgres.
"""

from __future__ import annotations

from app.db.repositories.frames import (
    AppendResult,
    ImportedKeyframe,
    NewFrame,
    NewKeyframe,
    append_frames,
    import_keyframes,
)
from app.db.repositories.graph import (
    BuilderLag,
    Claim,
    EdgeRow,
    GraphCounts,
    GraphKeyframes,
    LeaseLost,
    NewEdge,
    add_edges,
    builder_lag,
    bump_revision,
    claim_map_work,
    delete_edges,
    ensure_builder_state,
    finish_claim,
    graph_counts,
    graph_edges,
    graph_keyframes,
    keyframes_of_sessions_after,
    move_map_contents,
    raise_builder_hwm,
    release_claim,
    renew_claim,
    request_optimisation,
    session_links,
    sessions_with_keyframes,
    set_edge_status,
    set_keyframe_poses,
    set_session_frame,
)
from app.db.repositories.idempotency import (
    idempotency_begin,
    idempotency_complete,
    idempotency_get,
    idempotency_release,
)
from app.db.repositories.keyframes import (
    KeyframePoses,
    KeyframeStats,
    KeyframeVectors,
    SessionKeyframePoses,
    count_keyframes,
    get_keyframe,
    keyframe_images,
    keyframe_page,
    keyframe_poses_after,
    keyframe_stats,
    keyframes_after,
    keyframes_by_ids,
    session_keyframe_poses,
)
from app.db.repositories.maps import (
    MapSummary,
    count_maps,
    create_map,
    delete_map,
    get_map,
    get_map_summary,
    list_maps,
    lock_map_for_ingest,
)
from app.db.repositories.sessions import (
    LastKeyframe,
    SessionSummary,
    create_session,
    get_session,
    get_session_summary,
    last_keyframe_of_session,
    list_sessions,
    set_session_alignment,
)
from app.db.repositories.trajectories import (
    Trajectory,
    session_trajectory,
)

__all__ = [
    "AppendResult",
    "BuilderLag",
    "Claim",
    "EdgeRow",
    "GraphCounts",
    "GraphKeyframes",
    "ImportedKeyframe",
    "KeyframePoses",
    "KeyframeStats",
    "KeyframeVectors",
    "LastKeyframe",
    "LeaseLost",
    "MapSummary",
    "NewEdge",
    "NewFrame",
    "NewKeyframe",
    "SessionKeyframePoses",
    "SessionSummary",
    "Trajectory",
    "add_edges",
    "append_frames",
    "builder_lag",
    "bump_revision",
    "claim_map_work",
    "count_keyframes",
    "count_maps",
    "create_map",
    "create_session",
    "delete_edges",
    "delete_map",
    "ensure_builder_state",
    "finish_claim",
    "get_keyframe",
    "get_map",
    "get_map_summary",
    "get_session",
    "get_session_summary",
    "graph_counts",
    "graph_edges",
    "graph_keyframes",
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
    "keyframes_of_sessions_after",
    "last_keyframe_of_session",
    "list_maps",
    "list_sessions",
    "lock_map_for_ingest",
    "move_map_contents",
    "raise_builder_hwm",
    "release_claim",
    "renew_claim",
    "request_optimisation",
    "session_keyframe_poses",
    "session_links",
    "session_trajectory",
    "sessions_with_keyframes",
    "set_edge_status",
    "set_keyframe_poses",
    "set_session_alignment",
    "set_session_frame",
]
