"""Map merge: the sessions and keyframes of one map join another, in one frame.

:func:`merge_maps` owns the operation and its transactions:

1. Both maps must exist, differ, and share an encoder version (their embeddings must be
   comparable). Nothing is written before the overlap is proven.
2. **Cross-map place recognition and verification**, outside any transaction: each keyframe
   of the source is searched in the target's FAISS index, put to the Fig. 6 test and verified
   geometrically, and the hypotheses must pass the same temporal consistency as loops
   (``models.loops``). No accepted group: 409, and neither map changes.
3. **One transaction**: both maps are locked; the source's sessions, keyframes and edges move
   to the target (ids are kept, so every keyframe id stays valid); the source's sessions become
   unaligned; the accepted edges are stored as inter-session edges; the source map is deleted.
4. The target's index is rebuilt from the database (it now holds keyframes below its
   high-water mark), and one worker job on the target aligns the joined sessions and
   optimises the whole graph.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from app.core.errors import Conflict, InvalidInput, NoOverlap
from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import EDGE_ACCEPTED, EDGE_INTER_SESSION
from app.services.container import Services
from app.services.mapbuilder import MapBuilder, Query
from app.services.maps import get_map
from app.services.relocalize import heads_of
from models.geometry import to_homogeneous
from models.loops import KeyframeTable, LoopHypothesis, consistent_groups


def merge_maps(services: Services, *, target_id: int, source_id: int, builder: MapBuilder | None = None) -> dict:
    """Merge map ``source_id`` into ``target_id``; returns the target as ``GET /v1/maps/{id}`` does."""
    if target_id == source_id:
        raise InvalidInput("a map cannot be merged into itself")
    with services.sessions() as db:
        target, source = repo.get_map(db, map_id=target_id), repo.get_map(db, map_id=source_id)
        if target.encoder_version != source.encoder_version:
            raise Conflict(
                f"map {source_id} was embedded by encoder {source.encoder_version}, map {target_id} by "
                f"{target.encoder_version}: their keyframes cannot be compared"
            )
        tk = repo.graph_keyframes(db, map_id=target_id)
        target_cameras = {s.id: s for s in repo.list_sessions(db, map_id=target_id)}
        for s in target_cameras.values():
            db.expunge(s)
        sk = repo.graph_keyframes(db, map_id=source_id)
        cameras = {s.id: s for s in repo.list_sessions(db, map_id=source_id)}
        for s in cameras.values():
            db.expunge(s)
    if len(tk.ids) == 0 or len(sk.ids) == 0:
        raise Conflict(f"nothing to merge: map {target_id if len(tk.ids) == 0 else source_id} has no keyframes")
    builder = builder or MapBuilder(services)
    edges = _cross_map_edges(services, builder, target_id, tk, sk, cameras, target_cameras)
    if not edges:
        raise NoOverlap(
            f"no verified overlap between map {source_id} and map {target_id}: nothing was merged "
            "(the maps must share a stretch of road, seen by both)"
        )
    with services.sessions() as db:
        begin_write(db)
        repo.lock_map_for_ingest(db, map_id=min(target_id, source_id))
        repo.lock_map_for_ingest(db, map_id=max(target_id, source_id))
        repo.move_map_contents(db, source_id=source_id, target_id=target_id)
        repo.add_edges(db, map_id=target_id, edges=edges)
        # the moved keyframes went through the source's worker: the target's mark covers them;
        # the target owes an optimisation (the new edges), whoever runs its next job
        src_state = repo.ensure_builder_state(db, map_id=source_id)
        if int(src_state.keyframe_hwm) >= int(sk.ids[-1]):
            repo.raise_builder_hwm(db, map_id=target_id, at_least=int(sk.ids[-1]))
        repo.request_optimisation(db, map_id=target_id)
        db.expire_all()
        repo.delete_map(db, map_id=source_id)
        db.commit()
    services.index.drop(source_id)
    heads_of(services).drop(source_id)
    services.index.rebuild(target_id)
    # one optimisation now; the in-process worker may hold the map's lease for a moment (if
    # it holds it longer, the map's pending optimisation is its next job)
    deadline = time.monotonic() + services.settings.worker_lease_s
    while builder.run_once(map_id=target_id, force=True) is None and time.monotonic() < deadline:
        time.sleep(0.2)
    return get_map(services, map_id=target_id)


def _cross_map_edges(
    services: Services,
    builder: MapBuilder,
    target_id: int,
    tk: repo.GraphKeyframes,
    sk: repo.GraphKeyframes,
    cameras: dict[int, Any],
    target_cameras: dict[int, Any],
) -> list[repo.NewEdge]:
    """Verified, temporally consistent edges (target keyframe -> source keyframe)."""
    conf = builder.loops
    t_poses = to_homogeneous(tk.poses)
    s_raw = to_homogeneous(sk.poses)  # the source's own map frame stands in for "raw" here
    table = KeyframeTable(
        ids=tk.ids,
        sessions=tk.sessions,
        frame_index=tk.frame_index,
        component=np.zeros(len(tk.ids), dtype=np.int64),
        positions=t_poses[:, :3, 3],
    )
    by_session: dict[int, list[int]] = {}
    for r in np.lexsort((sk.frame_index, sk.sessions)):
        by_session.setdefault(int(sk.sessions[r]), []).append(int(r))
    ordinal = {r: i for rows in by_session.values() for i, r in enumerate(rows)}
    hyps: list[LoopHypothesis] = []
    every_target = int(tk.ids.max()) + 1  # every target keyframe is a candidate
    for r in range(len(sk.ids)):
        query = Query(
            keyframe_id=int(sk.ids[r]),
            before_id=every_target,
            session_id=int(sk.sessions[r]),
            frame_index=int(sk.frame_index[r]),
            ordinal=ordinal[r],
            embedding=sk.embeddings[r],
            raw=s_raw[r],
            camera=cameras[int(sk.sessions[r])],
        )
        hyps.extend(
            builder.hypotheses(
                index_map_id=target_id, table=table, table_poses=t_poses, query=query, cameras=target_cameras
            )[0]
        )
    groups = consistent_groups(hyps, conf)
    out = []
    for g in groups:
        for i in g:
            h = hyps[i]
            out.append(
                repo.NewEdge(
                    EDGE_INTER_SESSION,
                    EDGE_ACCEPTED,
                    h.match_id,
                    h.query_id,
                    h.T_match_query,
                    h.edge_sigmas(conf),
                    {**h.stats, "merge": 1.0},
                )
            )
    return out
