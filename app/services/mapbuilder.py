"""The map-building worker: loop closure, pose-graph optimisation and multi-session alignment.

It runs off the request path (a thread of ``atdn serve``, or ``atdn worker`` on its own over
the same database) and never makes an upload fail. Inside ``atdn serve`` it gives way to the
process's uploads (``app.services.activity``): heads are trained only when uploads pause, and
loop verification keeps to a share of the time while they run. One job takes one map:

1. **Claim** (a short write transaction): a map with keyframes past its high-water mark,
   ``FOR UPDATE SKIP LOCKED`` on Postgres, under the write lock on SQLite. The claim is a lease
   with a fencing token, renewed by a heartbeat thread until the write; a worker that died is
   taken over when its lease runs out.
2. **Read** (no lock): every keyframe of the map (raw VO and current map poses, embeddings),
   its sessions and its edges.
3. **Compute** (no transaction): for each new keyframe, an odometry edge to its predecessor,
   place recognition (FAISS), geometric verification and temporal consistency
   (``models.loops``); then the map's components (sessions joined by inter-session edges),
   the alignment of sessions that just joined one, and, if anything was accepted, one GTSAM
   optimisation of the whole graph (``models.posegraph``).
4. **Write** (one transaction): the map row is locked (so ingest and the worker take turns),
   the edges go in, optimised poses and each session's ``T_map_session`` and ``aligned`` are
   written, keyframes ingested while the job computed get their session's new alignment, the
   map's ``revision`` is bumped, and the high-water mark moves on with the lease released,
   fenced by the token. A crash anywhere before the commit leaves the previous state whole;
   the next claim redoes the work from the same high-water mark.
"""

from __future__ import annotations

import itertools
import logging
import os
import socket
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

import numpy as np

from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import (
    EDGE_ACCEPTED,
    EDGE_INTER_SESSION,
    EDGE_LOOP,
    EDGE_ODOMETRY,
    EDGE_OUTLIER,
    EDGE_PENDING,
)
from app.services.container import Services
from app.services.maps import decoded_keyframe_image
from models.data.kitti import Intrinsics
from models.geometry import rotation_angle, se3_inverse, to_homogeneous
from models.loops import (
    NO_ROAD,
    KeyframeTable,
    LoopConfig,
    LoopHypothesis,
    consistent_groups,
    place_candidates,
    session_neighbour,
    two_view_verification,
    verify_relative_pose,
)
from models.posegraph import GraphEdge, PoseGraphConfig, odometry_sigmas, optimise_pose_graph
from models.unionfind import UnionFind

log = logging.getLogger(__name__)


@dataclass
class JobReport:
    """What one job did (logged, returned to tests and benchmarks)."""

    map_id: int
    keyframes: int = 0
    verified: int = 0
    loops_accepted: int = 0
    optimised: bool = False
    revision: int | None = None
    aligned_sessions: list[int] = field(default_factory=list)
    components: int = 0
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Query:
    """A keyframe asking "where have I been before?". Shape: embedding (d,), raw (4, 4).

    ``before_id``: only keyframes with a smaller id are candidates (the newer keyframe of a pair
    does the matching). ``camera`` is its session row (intrinsics, mount height).
    """

    keyframe_id: int
    before_id: int
    session_id: int
    frame_index: int
    ordinal: int
    embedding: np.ndarray
    raw: np.ndarray
    camera: Any


# Per keyframe step (about 1.5 m) geometric VO's translation is off by a median 3.7 % (p90 12 %)
# and its rotation by 0.03 deg on the held-out KITTI-00 route (bench.shared_map, odometry_step;
# the devkit's 2.0 % is over 100-800 m, where step errors average out); sigmas that claim 2 %
# made the robust kernel drop true loops.
ODOMETRY_T_FRAC = 0.08


def odometry_edge(a: int, b: int, raw_a: np.ndarray, raw_b: np.ndarray) -> GraphEdge:
    """The odometry edge between two consecutive keyframes of a session, from their raw VO poses."""
    T = se3_inverse(raw_a) @ raw_b
    sig = odometry_sigmas(float(np.linalg.norm(T[:3, 3])), float(rotation_angle(T[:3, :3])), t_frac=ODOMETRY_T_FRAC)
    return GraphEdge(kind=EDGE_ODOMETRY, source=a, target=b, T_source_target=T, sigmas=sig)


class MapBuilder:
    """Runs map-building jobs against one ``Services`` (its database, index and pipeline)."""

    def __init__(
        self,
        services: Services,
        *,
        owner: str | None = None,
        loops: LoopConfig | None = None,
        graph: PoseGraphConfig | None = None,
    ) -> None:
        self.services = services
        settings = services.settings
        self.owner = owner or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.loops = loops or LoopConfig(equalize=settings.loop_equalize)
        # GNC (truncated least squares) on Pose3 by default: the most robust to a false loop of
        # the kernels measured, and Sim3 measured worse on our metric-scale VO (BENCHMARKS §8);
        # GTSAM's GNC cannot copy the Sim3 loop factor, so Sim3 runs graduated Cauchy
        sim3 = settings.pose_graph == "sim3"
        self.graph = graph or PoseGraphConfig(similarity=sim3, robust_kernel="cauchy" if sim3 else "gnc")
        self.lease = timedelta(seconds=settings.worker_lease_s)
        self.batch = settings.worker_batch_keyframes
        self.busy_share = settings.worker_busy_share
        self.head_quiet_s = settings.worker_head_quiet_s
        self.wake = services.worker_wake
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # the background thread of `atdn serve`, in which the worker gives way to this process's
        # uploads (a merge request runs jobs on the same builder, in its own thread, at full pace)
        self._background: threading.Thread | None = None
        # per thread, as a merge's job may run beside the background thread's: the lease heartbeat
        self._local = threading.local()
        self.jobs = 0
        self.last_report: JobReport | None = None

    # ------------------------------------------------------------------ running

    def start(self) -> None:
        """Run jobs in a background thread until :meth:`stop`."""
        self._thread = threading.Thread(target=self.run_forever, name="atdn-map-builder", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        self._stop.set()
        self.wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def run_forever(self) -> None:
        self._background = threading.current_thread()
        poll = self.services.settings.worker_poll_s
        next_purge = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_purge:  # housekeeping, hourly: the stored Idempotency-Key answers
                next_purge = time.monotonic() + 3600
                self.purge_idempotency_records()
            try:
                report = self.run_once()
            except Exception:  # a job that fails is retried later; the worker itself carries on
                log.exception("map-building job failed")
                report = None
            if report is None:
                # idle: no map has new keyframes; the tight heads are trained now, one map at a time
                if self.train_one_head():
                    continue
                self.wake.wait(poll)
                self.wake.clear()

    def train_one_head(self) -> bool:
        """Train the tight-coupling head of one map that lacks one or outgrew it; True if one was.

        In the background thread, only once this process's uploads have paused for
        ``ATDN_WORKER_HEAD_QUIET_S``, and an upload that starts meanwhile stops the training
        (nothing is written; it is tried again at the next pause): a head takes seconds of both
        cores, a growing map would retrain it after every few batches, and measured through HTTP
        that cost the uploads a quarter of their rate (BENCHMARKS §11).
        """
        from app.services.relocalize import heads_of

        activity = self.services.activity
        if self._gives_way() and activity.quiet_for() < self.head_quiet_s:
            return False
        uploads_before = activity.started

        def should_stop() -> bool:
            return self._stop.is_set() or (self._gives_way() and activity.started != uploads_before)

        heads = heads_of(self.services)
        with self.services.sessions() as db:
            maps = [(m.map.id, m.map.encoder_version, m.keyframe_count) for m in repo.list_maps(db, limit=10**6)]
        for map_id, version, count in maps:
            if count < 2:
                continue
            try:
                if self._stop.is_set():
                    return False
                if heads.train(self.services, map_id, version, should_stop=should_stop) is not None:
                    log.info("map %d: trained its tight-coupling head on %d keyframes", map_id, count)
                    return True
            except Exception:
                log.exception("map %d: training the tight-coupling head failed", map_id)
        return False

    def purge_idempotency_records(self) -> int:
        """Forget stored idempotent answers older than ``ATDN_IDEMPOTENCY_TTL_H``."""
        ttl = timedelta(hours=self.services.settings.idempotency_ttl_h)
        try:
            with self.services.sessions() as db:
                begin_write(db)
                n = repo.idempotency_purge(db, older_than=ttl)
                db.commit()
        except Exception:
            log.exception("purging idempotency records failed")
            return 0
        if n:
            log.info("purged %d idempotency records older than %s", n, ttl)
        return n

    def run_until_idle(self, *, map_id: int | None = None, max_jobs: int = 10_000) -> list[JobReport]:
        """Run jobs until no map has work left (tests, benchmarks, ``atdn worker --once``)."""
        reports = []
        for _ in range(max_jobs):
            report = self.run_once(map_id=map_id)
            if report is None:
                break
            reports.append(report)
        return reports

    def run_once(self, *, map_id: int | None = None, force: bool = False) -> JobReport | None:
        """Claim one map with work, do its job, commit; None when there was nothing to claim."""
        with self.services.sessions() as db:
            begin_write(db)
            claim = repo.claim_map_work(db, owner=self.owner, lease=self.lease, map_id=map_id, force=force)
            db.commit()
        if claim is None:
            return None
        try:
            with self._lease_heartbeat(claim):
                report = self._job(claim)
        except BaseException:
            with self.services.sessions() as db:
                begin_write(db)
                repo.release_claim(db, claim=claim)
                db.commit()
            raise
        self.jobs += 1
        self.last_report = report
        return report

    # ------------------------------------------------------------------ one job

    def _job(self, claim: repo.Claim) -> JobReport:
        t0 = time.perf_counter()
        services = self.services
        report = JobReport(map_id=claim.map_id)
        with services.sessions() as db:
            kfs = repo.graph_keyframes(db, map_id=claim.map_id)
            sessions = {s.id: s for s in repo.list_sessions(db, map_id=claim.map_id)}
            for s in sessions.values():
                db.expunge(s)
            edges = repo.graph_edges(db, map_id=claim.map_id)
        snapshot_max_id = int(kfs.ids[-1]) if len(kfs.ids) else 0
        row_of = {int(k): r for r, k in enumerate(kfs.ids)}
        poses = to_homogeneous(kfs.poses) if len(kfs.ids) else np.zeros((0, 4, 4))
        raw = to_homogeneous(kfs.raw) if len(kfs.ids) else np.zeros((0, 4, 4))
        new_rows = [r for r, k in enumerate(kfs.ids) if k > claim.keyframe_hwm][: self.batch]
        hwm = int(kfs.ids[new_rows[-1]]) if new_rows else claim.keyframe_hwm
        report.keyframes = len(new_rows)
        existing = {(e.source_id, e.target_id, e.kind) for e in edges}

        # each session's keyframes in frame order: the odometry chain and the ordinals
        by_session: dict[int, list[int]] = defaultdict(list)
        for r in np.lexsort((kfs.frame_index, kfs.sessions)):
            by_session[int(kfs.sessions[r])].append(int(r))
        ordinal = {r: i for rows in by_session.values() for i, r in enumerate(rows)}

        new_edges: list[repo.NewEdge] = []
        for r in new_rows:
            rows = by_session[int(kfs.sessions[r])]
            i = ordinal[r]
            if i > 0:
                a, b = int(kfs.ids[rows[i - 1]]), int(kfs.ids[r])
                if (a, b, EDGE_ODOMETRY) not in existing:
                    odo = odometry_edge(a, b, raw[rows[i - 1]], raw[r])
                    new_edges.append(
                        repo.NewEdge(EDGE_ODOMETRY, EDGE_ACCEPTED, a, b, odo.T_source_target, odo.sigmas, {})
                    )

        # frames before this job: the aligned sessions share the map frame; unaligned ones share
        # a frame where an optimisation already joined them (their own island), else their own
        session_of = {int(k): int(s) for k, s in zip(kfs.ids, kfs.sessions, strict=True)}
        old_uf = UnionFind(sorted(sessions))
        aligned_before = [s for s in sorted(sessions) if sessions[s].aligned]
        for sid in aligned_before[1:]:
            old_uf.union(aligned_before[0], sid)
        for e in edges:
            if e.kind == EDGE_INTER_SESSION and e.status != EDGE_PENDING:
                a, b = session_of[e.source_id], session_of[e.target_id]
                if not sessions[a].aligned and not sessions[b].aligned:
                    old_uf.union(a, b)

        # place recognition and verification of the new keyframes
        t_loops = time.perf_counter()
        hypotheses = self._pending_hypotheses(edges, row_of, kfs, poses, raw, ordinal)
        pending_ids = [h_id for h_id, _ in hypotheses]
        hyps: list[LoopHypothesis] = [h for _, h in hypotheses]
        if new_rows and len(kfs.ids) > 1:
            table = KeyframeTable(
                ids=kfs.ids,
                sessions=kfs.sessions,
                frame_index=kfs.frame_index,
                component=np.array([old_uf.find(int(s)) for s in kfs.sessions], dtype=np.int64),
                positions=poses[:, :3, 3],
            )
            for r in new_rows:
                kid = int(kfs.ids[r])
                query = Query(
                    keyframe_id=kid,
                    before_id=kid,
                    session_id=int(kfs.sessions[r]),
                    frame_index=int(kfs.frame_index[r]),
                    ordinal=ordinal[r],
                    embedding=kfs.embeddings[r],
                    raw=raw[r],
                    camera=sessions[int(kfs.sessions[r])],
                )
                found = self.hypotheses(
                    index_map_id=claim.map_id, table=table, table_poses=poses, query=query, cameras=sessions
                )
                report.verified += found[1]
                hyps.extend(found[0])
        t_verified = time.perf_counter()

        self._renew(claim)  # verification may have taken a while: keep the map

        # temporal consistency over pending and new hypotheses
        groups = consistent_groups(hyps, self.loops)
        confirmed = {i for g in groups for i in g}
        promote = [pending_ids[i] for i in confirmed if i < len(pending_ids)]
        # a pending hypothesis whose drive has moved on past the window can never be confirmed
        newest_ordinal: dict[int, int] = {}
        for r, kid in enumerate(kfs.ids):
            if kid <= hwm:
                sid = int(kfs.sessions[r])
                newest_ordinal[sid] = max(newest_ordinal.get(sid, -1), ordinal[r])
        stale = [
            pending_ids[i]
            for i in range(len(pending_ids))
            if i not in confirmed and newest_ordinal[hyps[i].query_session] - hyps[i].query_ordinal > self.loops.window
        ]
        accepted: list[LoopHypothesis] = [hyps[i] for i in sorted(confirmed)]
        for i in range(len(pending_ids), len(hyps)):
            h = hyps[i]
            kind = EDGE_LOOP if h.query_session == h.match_session else EDGE_INTER_SESSION
            key = (h.match_id, h.query_id, kind)
            if key in existing:
                continue
            existing.add(key)
            status = EDGE_ACCEPTED if i in confirmed else EDGE_PENDING
            new_edges.append(
                repo.NewEdge(
                    kind,
                    status,
                    h.match_id,
                    h.query_id,
                    h.T_match_query,
                    h.edge_sigmas(self.loops),
                    h.stats,
                )
            )
        report.loops_accepted = len(accepted)

        # components after: the accepted inter-session edges join sessions
        promoted = set(promote)
        graph_edges: list[Any] = [e for e in edges if e.status != EDGE_PENDING or e.id in promoted]
        refs: list[tuple[str, int]] = [("stored", e.id) for e in graph_edges]
        for i, ne in enumerate(new_edges):
            if ne.status == EDGE_ACCEPTED:
                graph_edges.append(ne)
                refs.append(("new", i))
        new_uf = UnionFind(sorted(sessions))
        for e in graph_edges:
            if e.kind == EDGE_INTER_SESSION:
                new_uf.union(session_of[int(e.source_id)], session_of[int(e.target_id)])
        aligned_ids = [s for s in sorted(sessions) if sessions[s].aligned]
        main_root = new_uf.find(aligned_ids[0] if aligned_ids else min(sessions)) if sessions else None
        joined = any(
            old_uf.find(s) != old_uf.find(t) and new_uf.find(s) == new_uf.find(t) for s in sessions for t in sessions
        )
        report.components = len({new_uf.find(s) for s in sessions})

        optimised: dict[int, np.ndarray] = {}
        outliers: list[int] = []
        new_outliers: set[int] = set()
        revived: list[int] = []
        t_opt = time.perf_counter()
        if accepted or joined or (claim.needs_optimise and graph_edges):
            init = self._initial_poses(kfs, poses, raw, sessions, old_uf, new_uf, graph_edges, session_of, row_of)
            result, edge_ids = self._optimise(kfs, init, raw, by_session, graph_edges, refs, new_uf, sessions)
            optimised = result.poses
            report.optimised = True
            flagged = [edge_ids[i] for i in result.outlier_edges]
            outliers = [ref for kind, ref in flagged if kind == "stored"]
            new_outliers = {ref for kind, ref in flagged if kind == "new"}
            revived = [e.id for e in edges if e.status == EDGE_OUTLIER and e.id not in set(outliers)]
        t_done = time.perf_counter()
        self._end_heartbeat()  # no renewal may land after the write below releases the claim
        self._renew(claim)

        # the write: one transaction, fenced by the claim
        with services.sessions() as db:
            begin_write(db)
            repo.lock_map_for_ingest(db, map_id=claim.map_id)
            new_ids = repo.add_edges(db, map_id=claim.map_id, edges=new_edges)
            outliers += [new_ids[i] for i in sorted(new_outliers)]
            repo.set_edge_status(db, edge_ids=promote + revived, status=EDGE_ACCEPTED)
            repo.set_edge_status(db, edge_ids=outliers, status=EDGE_OUTLIER)
            repo.delete_edges(db, edge_ids=stale)
            aligned_now: list[int] = []
            if optimised:
                repo.set_keyframe_poses(db, poses=optimised)
                corrections: dict[int, np.ndarray] = {}
                for sid, rows in by_session.items():
                    last = rows[-1]
                    C = optimised[int(kfs.ids[last])] @ se3_inverse(raw[last])
                    corrections[sid] = C
                    in_main = new_uf.find(sid) == main_root
                    repo.set_session_frame(db, session_id=sid, T_map_session=C, aligned=in_main)
                    if in_main and not sessions[sid].aligned:
                        aligned_now.append(sid)
                # keyframes ingested while this job computed follow their session's new frame
                late = repo.keyframes_of_sessions_after(db, session_ids=list(corrections), after_id=snapshot_max_id)
                repo.set_keyframe_poses(db, poses={k: corrections[s] @ to_homogeneous(p) for k, s, p in late})
                report.revision = repo.bump_revision(db, map_id=claim.map_id)
            repo.finish_claim(db, claim=claim, keyframe_hwm=hwm)
            db.commit()
        report.aligned_sessions = aligned_now
        report.seconds = {
            "read": t_loops - t0,
            "verify": t_verified - t_loops,
            "optimise": t_done - t_opt,
            "total": time.perf_counter() - t0,
        }
        if optimised:
            log.info(
                "map %d: %d keyframes, %d loop edges accepted, optimised to revision %s, aligned %s (%.2f s)",
                claim.map_id,
                report.keyframes,
                report.loops_accepted,
                report.revision,
                aligned_now,
                report.seconds["total"],
            )
        return report

    # ------------------------------------------------------------------ steps

    def _gives_way(self) -> bool:
        """Whether this call runs in the background thread, which gives way to uploads."""
        return self._background is not None and self._background is threading.current_thread()

    @contextmanager
    def _lease_heartbeat(self, claim: repo.Claim) -> Iterator[None]:
        """Renew the job's lease every third of it, from a thread, until the job's write.

        A job's steps (an index rebuilt, a verification on a loaded machine, and more so the
        waits of giving way to uploads) can outlast a lease, and another worker would then take
        the map over and void the job. :meth:`_end_heartbeat` stops it before the job's final
        write, which releases the claim.
        """
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(self.lease.total_seconds() / 3):
                try:
                    self._renew(claim)
                except repo.LeaseLost:
                    return  # the job finds out at its own renewal before the write
                except Exception:  # a missed beat only shortens the lease; the job goes on
                    log.warning("renewing map %d's lease failed", claim.map_id, exc_info=True)

        thread = threading.Thread(target=beat, name="atdn-lease-heartbeat", daemon=True)
        self._local.heartbeat = (stop, thread)
        thread.start()
        try:
            yield
        finally:
            self._end_heartbeat()

    def _end_heartbeat(self) -> None:
        beat = getattr(self._local, "heartbeat", None)
        if beat is None:
            return
        stop, thread = beat
        stop.set()
        thread.join()
        self._local.heartbeat = None

    def _renew(self, claim: repo.Claim) -> None:
        """Push the lease out; raises LeaseLost (the job is void) if another worker took the map."""
        with self.services.sessions() as db:
            begin_write(db)
            repo.renew_claim(db, claim=claim, lease=self.lease)
            db.commit()

    def _camera(self, session: Any) -> tuple[Intrinsics, float]:
        net = self.services.pipeline.image_size
        camera = Intrinsics(session.fx, session.fy, session.cx, session.cy, session.width, session.height).scaled(*net)
        height = session.mount_height_m or self.services.settings.camera_height_m
        return camera, float(height)

    def hypotheses(
        self,
        *,
        index_map_id: int,
        table: KeyframeTable,
        table_poses: np.ndarray,
        query: Query,
        cameras: dict[int, Any],
    ) -> tuple[list[LoopHypothesis], int]:
        """Place recognition and verification of one query keyframe against ``table``.

        ``table`` holds the keyframes of map ``index_map_id`` (whose FAISS index is searched),
        ``table_poses`` (N, 4, 4) their map-frame poses, ``cameras`` their sessions' rows by id
        (intrinsics and mount height of the matched keyframe's camera). Returns the verified
        hypotheses and how many candidates were verified.
        """
        d2, ids = self.services.index.distances_to_all(index_map_id, query.embedding[None])
        dist = np.full(len(table.ids), np.inf)
        rows = table.rows(ids)
        ok = rows >= 0
        dist[rows[ok]] = np.sqrt(np.maximum(d2[0][ok], 0.0))
        dist[table.ids == query.keyframe_id] = np.inf
        cands = place_candidates(
            query_id=query.before_id,
            query_session=query.session_id,
            query_frame=query.frame_index,
            table=table,
            distances=dist,
            conf=self.loops,
        )
        if not cands:
            return [], 0
        query_camera, _ = self._camera(query.camera)
        query_image = decoded_keyframe_image(self.services, query.keyframe_id)
        pipeline = self.services.pipeline
        out = []
        for c in cands:
            m = int(np.searchsorted(table.ids, c.keyframe_id))
            # the road plane is fitted in the matched camera's frame: its intrinsics and height
            camera, height = self._camera(cameras[int(table.sessions[m])])
            match_image = decoded_keyframe_image(self.services, c.keyframe_id)
            started = time.perf_counter()
            with pipeline.inference():
                v = verify_relative_pose(
                    pipeline.vo.flow, match_image, query_image, camera, height, self.loops, intrinsics_b=query_camera
                )
            n = session_neighbour(table, table_poses, m, self.loops) if v.reason == NO_ROAD else None
            if n is not None:  # the motion but no road for its scale: a second keyframe places it
                neighbour_image = decoded_keyframe_image(self.services, int(table.ids[n]))
                with pipeline.inference():
                    v_n = verify_relative_pose(
                        pipeline.vo.flow, neighbour_image, query_image, camera, height, self.loops, query_camera
                    )
                v = two_view_verification(v, v_n, se3_inverse(table_poses[m]) @ table_poses[n], self.loops)
            if self._gives_way():
                self.services.activity.give_way(time.perf_counter() - started, self.busy_share, self._stop)
            if not v.accepted or v.T_a_b is None:
                continue
            out.append(
                LoopHypothesis(
                    query_id=query.keyframe_id,
                    query_session=query.session_id,
                    query_ordinal=query.ordinal,
                    match_id=c.keyframe_id,
                    match_session=int(table.sessions[m]),
                    T_match_query=v.T_a_b,
                    predicted=table_poses[m] @ v.T_a_b,
                    query_raw=query.raw,
                    stats={**v.stats, "embedding_distance": c.distance, "confidence": c.confidence},
                )
            )
        return out, len(cands)

    def _pending_hypotheses(
        self,
        edges: list[repo.EdgeRow],
        row_of: dict[int, int],
        kfs: repo.GraphKeyframes,
        poses: np.ndarray,
        raw: np.ndarray,
        ordinal: dict[int, int],
    ) -> list[tuple[int, LoopHypothesis]]:
        """Stored pending edges as hypotheses again, so that consistency spans job boundaries."""
        out = []
        for e in edges:
            if e.status != EDGE_PENDING:
                continue
            m, q = row_of[e.source_id], row_of[e.target_id]
            T = to_homogeneous(e.T)
            out.append(
                (
                    e.id,
                    LoopHypothesis(
                        query_id=e.target_id,
                        query_session=int(kfs.sessions[q]),
                        query_ordinal=ordinal[q],
                        match_id=e.source_id,
                        match_session=int(kfs.sessions[m]),
                        T_match_query=T,
                        predicted=poses[m] @ T,
                        query_raw=raw[q],
                        stats=e.stats,
                    ),
                )
            )
        return out

    def _initial_poses(
        self,
        kfs: repo.GraphKeyframes,
        poses: np.ndarray,
        raw: np.ndarray,
        sessions: dict[int, Any],
        old_uf: UnionFind,
        new_uf: UnionFind,
        graph_edges: list[Any],
        session_of: dict[int, int],
        row_of: dict[int, int],
    ) -> np.ndarray:
        """Current poses, with every old component that just joined another moved into its frame.

        Breadth-first from each new component's anchor (its oldest aligned session, else its
        oldest): an old component reached through an inter-session edge (a, b, T_a_b) is moved
        rigidly by ``P_a · T_a_b · inv(P_b)``, so the optimiser starts near the answer.
        """
        init = poses.copy()
        links: dict[int, list[tuple[int, int, np.ndarray]]] = defaultdict(list)
        for e in graph_edges:
            if e.kind != EDGE_INTER_SESSION:
                continue
            a, b = int(e.source_id), int(e.target_id)
            T = to_homogeneous(np.asarray(e.T)[:3, :4])
            links[old_uf.find(session_of[a])].append((a, b, T))
            links[old_uf.find(session_of[b])].append((b, a, se3_inverse(T)))
        roots = {new_uf.find(s) for s in sessions}
        for root in roots:
            members = [s for s in sessions if new_uf.find(s) == root]
            aligned = [s for s in members if sessions[s].aligned]
            start = old_uf.find(aligned[0] if aligned else min(members))
            placed = {start}
            queue = [start]
            while queue:
                comp = queue.pop(0)
                for a, b, T in links[comp]:
                    other = old_uf.find(session_of[b])
                    if other in placed:
                        continue
                    ra, rb = row_of[a], row_of[b]
                    move = init[ra] @ T @ se3_inverse(init[rb])
                    rows = [r for r in range(len(kfs.ids)) if old_uf.find(int(kfs.sessions[r])) == other]
                    init[rows] = move @ init[rows]
                    placed.add(other)
                    queue.append(other)
        return init

    def _optimise(
        self,
        kfs: repo.GraphKeyframes,
        init: np.ndarray,
        raw: np.ndarray,
        by_session: dict[int, list[int]],
        graph_edges: list[Any],
        refs: list[tuple[str, int]],
        new_uf: UnionFind,
        sessions: dict[int, Any],
    ) -> tuple[Any, list[tuple[str, int]]]:
        """One optimisation of the whole map; returns the result and each factor's edge reference
        (("stored", edge id) or ("new", index into the job's new edges); odometry: ("odometry", 0))."""
        edges: list[GraphEdge] = []
        edge_ids: list[tuple[str, int]] = []
        for rows in by_session.values():
            for a, b in itertools.pairwise(rows):
                edges.append(odometry_edge(int(kfs.ids[a]), int(kfs.ids[b]), raw[a], raw[b]))
                edge_ids.append(("odometry", 0))
        for e, ref in zip(graph_edges, refs, strict=True):
            if e.kind == EDGE_ODOMETRY:
                continue
            edges.append(
                GraphEdge(
                    kind=e.kind,
                    source=int(e.source_id),
                    target=int(e.target_id),
                    T_source_target=to_homogeneous(np.asarray(e.T)[:3, :4]),
                    sigmas=np.asarray(e.sigmas, dtype=np.float64),
                )
            )
            edge_ids.append(ref)
        anchors = []
        for root in {new_uf.find(s) for s in sessions}:
            members = [s for s in sessions if new_uf.find(s) == root and s in by_session]
            if not members:
                continue
            aligned = [s for s in members if sessions[s].aligned]
            anchor_session = aligned[0] if aligned else min(members)
            anchors.append(int(kfs.ids[by_session[anchor_session][0]]))
        initial = {int(k): init[r] for r, k in enumerate(kfs.ids)}
        result = optimise_pose_graph(initial, edges, anchors, self.graph)
        return result, edge_ids
