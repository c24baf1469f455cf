"""The shared map on the held-out KITTI-00 route: loop closure, two vehicles, their cost.

    python -m bench.shared_map [--shared ../shared] [--database-url URL] [--parts one,choices,two,cost] [--plain-flow]

Everything runs the service's own code in-process (``build_services``, ``ingest_frames``,
``MapBuilder``, ``relocalize``) on a fresh SQLite file (or ``--database-url``), with the
bundled weights, on the route rendered with a world seed nothing was trained on. All ATE
figures are keyframe ATE after one rigid SE(3) alignment of the whole map to the rendered
truth, with no scale; relocalization errors are against the truth, under that same alignment.

1. **One drive of the whole route** (4541 frames, 3.7 km): ATE before and after the worker;
   loop detection precision and recall against the truth (a revisit is a keyframe within 5 m
   of one more than 100 frames earlier, facing the same way; an accepted edge is true when
   its relative pose is within 1 m and 3 degrees of the truth); relocalization of frames of a
   second drive (other exposure and noise) before and after the optimisation.
2. **Two vehicles**: A drives frames 0-899, B frames 600-1499 of another pass, each in its own
   frame; the in-process worker runs during the uploads, as in ``atdn serve``. Map ATE over
   both, seconds from B's last upload to ``aligned: true``, relocalization of a third pass.
   ``--parts vehicle,narrow,narrow-first`` give B (or A) another vehicle's camera, its session
   declaring the camera's height and its turn on the car (``--no-mount``: the height only).
   ``--mount estimated`` declares only the heights, and the service estimates every session's
   turn from its drive (``ATDN_MOUNT_ESTIMATE_PAIRS``, its default since 24 December, a
   fifteenth session); ``--mount off`` switches the estimate off, as before that (the turn
   declared, or with ``--no-mount`` not). A condition of ``bench.reloc_conditions`` in
   ``--parts`` (``dusk``, ``fog``, ...) has B drive under it: another light or weather than A's.
3. **Cost**: worker seconds per keyframe; ingest frames/s with the worker thread on and off
   in the same run (in-process, batch 32).
4. **The pose graph's design choices** on the one-drive graph: Pose3 against Sim3, the robust
   kernels, batch LM against incremental iSAM2.
"""

from __future__ import annotations

import argparse
import itertools
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import REPO, command_line, heldout_arguments, machine, set_threads, write_json

FRAME_BATCH = 32


def _rigid(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, rmse) of the rigid alignment of positions ``est`` onto ``gt`` (N, 3)."""
    from models.geometry import umeyama_alignment

    R, t, _ = umeyama_alignment(est, gt, with_scale=False)
    rmse = float(np.sqrt(np.mean(np.sum((est @ R.T + t - gt) ** 2, axis=1))))
    return R, t, rmse


class Harness:
    """One service (database, index, pipeline) and the drives, for the experiments below."""

    def __init__(
        self,
        work: Path,
        database_url: str | None,
        weights: Path,
        warp_refine: bool = True,
        settle_road: bool = True,
        reject_moving: bool = True,
        mount_estimate: bool = True,
        loop_equalize: bool = True,
    ) -> None:
        from app.core.config import Settings
        from app.services.container import build_services

        self.work = work
        settings = Settings.explicit(
            data_dir=work / "data",
            database_url=database_url,
            vo_weights=weights / "vo.pt",
            mapper_weights=weights / "mapper.pt",
            worker=False,
            vo_warp_refine=warp_refine,
            vo_settle_road=settle_road,
            vo_reject_moving=reject_moving,
            loop_equalize=loop_equalize,
            **({} if mount_estimate else {"mount_estimate_pairs": 0}),
        )
        self.services = build_services(settings)

    def map(self, name: str) -> int:
        from app.services import maps

        return int(maps.create_map(self.services, name=name)["id"])

    def upload(
        self, map_id: int, seq: Any, start: int, stop: int, vehicle: str, mount: dict[str, float] | None = None
    ) -> tuple[int, float]:
        """A session of frames start..stop-1 of ``seq`` (indices from 0), from a camera mounted as
        ``mount`` says (``mount_height_m`` above the road, turned by ``mount_yaw_deg`` and
        ``mount_pitch_deg``; None: the service's default height, straight ahead); returns (id, seconds)."""
        from app.services import maps
        from app.services.ingest import Upload, ingest_frames

        k = seq.intrinsics
        camera: dict[str, Any] = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}
        camera.update(mount or {})
        sid = int(maps.create_session(self.services, map_id=map_id, vehicle_id=vehicle, camera=camera)["id"])
        t0 = time.perf_counter()
        for i in range(start, stop, FRAME_BATCH):
            j = min(stop, i + FRAME_BATCH)
            uploads = [Upload(p.name, p.read_bytes()) for p in seq.image_paths[i:j]]
            meta = {"frames": [{"index": n - start, "timestamp": float(seq.times[n])} for n in range(i, j)]}
            ingest_frames(self.services, session_id=sid, uploads=uploads, meta=json.dumps(meta))
        return sid, time.perf_counter() - t0

    def keyframes(self, map_id: int) -> Any:
        from app.db import repositories as repo

        with self.services.sessions() as db:
            return repo.graph_keyframes(db, map_id=map_id)

    def edges(self, map_id: int) -> list[Any]:
        from app.db import repositories as repo

        with self.services.sessions() as db:
            return repo.graph_edges(db, map_id=map_id)

    def relocalize(
        self, map_id: int, seq: Any, frames: range, R: np.ndarray, t: np.ndarray, kf_truth: dict[int, np.ndarray]
    ) -> dict[str, Any]:
        """Relocalize frames of ``seq``; errors against the truth under the map's alignment (R, t).

        Where the error comes from, per answer: ``matched_keyframe_error`` is how far the matched
        keyframe's own map pose is from its truth (``kf_truth``: keyframe id -> true pose); the
        ``error_on_a_true_map`` puts the same keyframe at its true pose and keeps the answer's
        pose relative to it (the matching and the VO refinement alone).
        """
        from app.services.relocalize import KeyframePoseCache, RelocHeads, relocalize
        from models.geometry import to_homogeneous

        cache, heads = KeyframePoseCache(), RelocHeads(self.work / "heads")
        gt = seq.require_poses()
        errors, ms, kf_errors, true_map_errors = [], [], [], []
        now = self.keyframes(map_id)
        poses = {int(i): to_homogeneous(p) for i, p in zip(now.ids, now.poses, strict=True)}
        # as a client sends it: the query camera's intrinsics. A map with another vehicle's
        # narrower lens builds its view on the first query (app.services.lens_views); the
        # queries are timed once it is built
        ask = {"map_id": map_id, "pose_cache": cache, "heads": heads, "camera": seq.intrinsics}
        relocalize(self.services, image=seq.image_paths[frames[0]].read_bytes(), **ask)
        self.services.lens_views.wait_idle(1200)
        for i in frames:
            t0 = time.perf_counter()
            body, _ = relocalize(self.services, image=seq.image_paths[i].read_bytes(), **ask)
            ms.append((time.perf_counter() - t0) * 1000)
            answer = np.vstack([np.reshape(body["pose"], (3, 4)), [0, 0, 0, 1]])
            errors.append(float(np.linalg.norm(answer[:3, 3] @ R.T + t - gt[i][:3, 3])))
            kf = body.get("keyframe_id")
            if kf is not None and int(kf) in kf_truth:
                T_kf = poses[int(kf)]
                kf_errors.append(float(np.linalg.norm(T_kf[:3, 3] @ R.T + t - kf_truth[int(kf)][:3, 3])))
                on_truth = kf_truth[int(kf)] @ np.linalg.inv(T_kf) @ answer
                true_map_errors.append(float(np.linalg.norm(on_truth[:3, 3] - gt[i][:3, 3])))
        e = np.asarray(errors)
        return {
            "queries": len(e),
            "median_m": round(float(np.median(e)), 3),
            "p90_m": round(float(np.percentile(e, 90)), 3),
            "recall_5m": round(float(np.mean(e <= 5.0)), 4),
            "recall_1m": round(float(np.mean(e <= 1.0)), 4),
            "matched_keyframe_error_median_m": round(float(np.median(kf_errors)), 3) if kf_errors else None,
            "error_on_a_true_map_median_m": round(float(np.median(true_map_errors)), 3) if true_map_errors else None,
            "error_on_a_true_map_recall_5m": round(float(np.mean(np.asarray(true_map_errors) <= 5.0)), 4)
            if true_map_errors
            else None,
            "ms_p50": round(float(np.median(ms)), 1),
        }


def _truth_poses(kfs: Any, truth: dict[int, tuple[np.ndarray, int]]) -> dict[int, np.ndarray]:
    """keyframe id -> its true pose (4, 4)."""
    return {
        int(i): truth[int(s)][0][truth[int(s)][1] + int(f)]
        for i, s, f in zip(kfs.ids, kfs.sessions, kfs.frame_index, strict=True)
    }


def _truth_of(kfs: Any, truth: dict[int, tuple[np.ndarray, int]]) -> np.ndarray:
    return np.array(
        [truth[int(s)][0][truth[int(s)][1] + int(f)][:3, 3] for s, f in zip(kfs.sessions, kfs.frame_index, strict=True)]
    )


def _odometry_step_errors(kfs: Any, gt: np.ndarray) -> dict[str, float]:
    """VO between consecutive keyframes against the truth: what the odometry sigmas should say."""
    from models.geometry import rotation_angle, se3_inverse, to_homogeneous

    raw = to_homogeneous(kfs.raw)
    order = np.argsort(kfs.frame_index)
    t_rel, r_deg = [], []
    for a, b in itertools.pairwise(order):
        est = se3_inverse(raw[a]) @ raw[b]
        truth = se3_inverse(gt[kfs.frame_index[a]]) @ gt[kfs.frame_index[b]]
        t_rel.append(np.linalg.norm(est[:3, 3] - truth[:3, 3]) / max(np.linalg.norm(truth[:3, 3]), 1e-6))
        r_deg.append(np.degrees(rotation_angle(est[:3, :3].T @ truth[:3, :3])))
    return {
        "translation_error_median_frac": round(float(np.median(t_rel)), 4),
        "translation_error_p90_frac": round(float(np.percentile(t_rel, 90)), 4),
        "rotation_error_median_deg": round(float(np.median(r_deg)), 4),
    }


def revisit_pairs(poses: np.ndarray, frames: np.ndarray) -> dict[int, int]:
    """Revisits among keyframes: row -> the row of the earlier pass it revisits.

    A revisit is a keyframe within 5 m of its nearest keyframe more than 100 frames earlier,
    facing the same way (forward axes within about 25 degrees). Shape: poses (N, 4, 4) true
    T_world_camera of the keyframes, frames (N,) their frame indices.
    """
    out = {}
    for r in range(len(frames)):
        earlier = np.flatnonzero(frames < frames[r] - 100)
        if len(earlier) == 0:
            continue
        d = np.linalg.norm(poses[earlier, :3, 3] - poses[r, :3, 3], axis=1)
        j = int(earlier[np.argmin(d)])
        if d.min() < 5.0 and poses[j, :3, 2] @ poses[r, :3, 2] > 0.9:
            out[r] = j
    return out


def loop_quality(kfs: Any, edges: list[Any], gt: np.ndarray) -> dict[str, Any]:
    """Precision of accepted loop edges and recall of revisits, against the truth."""
    from models.geometry import rotation_angle, se3_inverse, to_homogeneous

    frame = {int(k): int(f) for k, f in zip(kfs.ids, kfs.frame_index, strict=True)}
    revisits = {int(kfs.ids[r]) for r in revisit_pairs(gt[kfs.frame_index], kfs.frame_index)}
    loops = [e for e in edges if e.kind != "odometry" and e.status != "pending"]
    true_edges, errors = 0, []
    detected = set()
    for e in loops:
        a, b = frame[e.source_id], frame[e.target_id]
        truth = se3_inverse(gt[a]) @ gt[b]
        T = to_homogeneous(e.T)
        dt = float(np.linalg.norm(T[:3, 3] - truth[:3, 3]))
        dr = float(np.degrees(rotation_angle(T[:3, :3].T @ truth[:3, :3])))
        errors.append(dt)
        if dt <= 1.0 and dr <= 3.0:
            true_edges += 1
            detected.add(e.target_id)
    missed = sorted(frame[k] for k in revisits - detected)
    runs: list[list[int]] = []  # the missed revisits as runs of frames (a gap of 30 frames splits)
    for f in missed:
        if runs and f - runs[-1][1] <= 30:
            runs[-1][1] = f
        else:
            runs.append([f, f])
    return {
        "missed_revisit_frames": runs,
        "revisit_keyframes": len(revisits),
        "loop_edges": len(loops),
        "outlier_flagged": sum(e.status == "outlier" for e in loops),
        "precision": round(true_edges / len(loops), 4) if loops else None,
        "recall": round(len(detected & revisits) / len(revisits), 4) if revisits else None,
        "edge_error_median_m": round(float(np.median(errors)), 3) if errors else None,
        "edge_error_max_m": round(float(np.max(errors)), 3) if errors else None,
    }


def one_drive(h: Harness, base: Any, revisit: Any, query_stride: int) -> tuple[dict[str, Any], int]:
    from app.services.mapbuilder import MapBuilder

    map_id = h.map("one-drive")
    sid, seconds = h.upload(map_id, base, 0, len(base.image_paths), "A")
    gt = base.require_poses()
    kfs = h.keyframes(map_id)
    G = _truth_of(kfs, {sid: (gt, 0)})
    R0, t0, ate_before = _rigid(kfs.poses[:, :3, 3], G)
    step = _odometry_step_errors(kfs, gt)
    queries = range(5, len(revisit.image_paths), query_stride)
    kf_truth = _truth_poses(kfs, {sid: (gt, 0)})
    reloc_before = h.relocalize(map_id, revisit, queries, R0, t0, kf_truth)
    builder = MapBuilder(h.services)
    w0 = time.perf_counter()
    reports = builder.run_until_idle()
    worker_s = time.perf_counter() - w0
    kfs = h.keyframes(map_id)
    R1, t1, ate_after = _rigid(kfs.poses[:, :3, 3], G)
    reloc_after = h.relocalize(map_id, revisit, queries, R1, t1, kf_truth)
    out = {
        "frames": len(base.image_paths),
        "keyframes": len(kfs.ids),
        "ingest_frames_per_s": round(len(base.image_paths) / seconds, 1),
        "ate_before_m": round(ate_before, 2),
        "ate_after_m": round(ate_after, 2),
        "loops": loop_quality(kfs, h.edges(map_id), gt),
        "odometry_step": step,
        "worker_seconds": round(worker_s, 1),
        "worker_ms_per_keyframe": round(1000 * worker_s / len(kfs.ids), 1),
        "worker_jobs": len(reports),
        "optimisations": sum(r.optimised for r in reports),
        "optimise_seconds": round(sum(r.seconds.get("optimise", 0.0) for r in reports), 2),
        "verify_seconds": round(sum(r.seconds.get("verify", 0.0) for r in reports), 2),
        "reloc_second_drive_before": reloc_before,
        "reloc_second_drive_after": reloc_after,
    }
    return out, map_id


def two_vehicles(
    h: Harness,
    base: Any,
    second: Any,
    third: Any,
    query_stride: int,
    name: str = "two-vehicles",
    second_mount: dict[str, float] | None = None,
    first_mount: dict[str, float] | None = None,
) -> dict[str, Any]:
    from app.db import repositories as repo
    from app.services.mapbuilder import MapBuilder

    map_id = h.map(name)
    builder = MapBuilder(h.services)
    builder.start()  # as `atdn serve` runs it: during the uploads
    try:
        a, _ = h.upload(map_id, base, 0, 900, "A", first_mount)
        b, _ = h.upload(map_id, second, 600, 1500, "B", second_mount)
        t_last = time.perf_counter()
        aligned_after = None
        while time.perf_counter() - t_last < 600:
            with h.services.sessions() as db:
                if repo.get_session(db, session_id=b).aligned:
                    aligned_after = time.perf_counter() - t_last
                    break
            time.sleep(0.1)
        while True:  # let the worker finish the map before judging it
            with h.services.sessions() as db:
                lag = repo.builder_lag(db, map_id=map_id)
            if lag.pending_keyframes == 0 and lag.lease_owner is None:
                break
            time.sleep(0.2)
    finally:
        builder.stop()
    kfs = h.keyframes(map_id)
    truth = {a: (base.require_poses(), 0), b: (second.require_poses(), 600)}
    G = _truth_of(kfs, truth)
    _, _, ate_raw = _rigid(kfs.raw[:, :3, 3], G)
    R, t, ate = _rigid(kfs.poses[:, :3, 3], G)
    per_session, per_session_before = {}, {}
    for sid, name in ((a, "A"), (b, "B")):
        m = kfs.sessions == sid
        per_session[name] = round(_rigid(kfs.poses[m, :3, 3], G[m])[2], 2)
        per_session_before[name] = round(_rigid(kfs.raw[m, :3, 3], G[m])[2], 2)
    residual = kfs.poses[:, :3, 3] @ R.T + t - G
    axes = {k: round(float(v), 2) for k, v in zip("xyz", np.sqrt(np.mean(residual**2, axis=0)), strict=True)}
    reloc = h.relocalize(map_id, third, range(3, 1500, query_stride), R, t, _truth_poses(kfs, truth))
    turns = {}
    with h.services.sessions() as db:
        for sid, vehicle in ((a, "A"), (b, "B")):
            s = repo.get_session(db, session_id=sid)
            turns[vehicle] = {
                "source": s.mount_source,
                "yaw_deg": None if s.mount_yaw_deg is None else round(s.mount_yaw_deg, 3),
                "pitch_deg": None if s.mount_pitch_deg is None else round(s.mount_pitch_deg, 3),
                "since_index": s.mount_since_index,
                "pairs": s.mount_pairs,
            }
    return {
        "keyframes": len(kfs.ids),
        "turns": turns,
        "ate_before_m": round(ate_raw, 2),
        "ate_after_m": round(ate, 2),
        "ate_each_alone_m": per_session,
        "ate_each_alone_before_m": per_session_before,
        "rms_per_axis_m": axes,
        "truth_height_range_m": round(float(G[:, 1].max() - G[:, 1].min()), 1),
        "seconds_from_last_upload_to_aligned": None if aligned_after is None else round(aligned_after, 2),
        "reloc_third_drive": reloc,
    }


def ingest_cost(h: Harness, base: Any) -> dict[str, Any]:
    """Ingest frames/s of the same 480 frames with the worker thread off, on, off, on."""
    from app.services.mapbuilder import MapBuilder

    out: dict[str, list[float]] = {"off": [], "on": []}
    for k, mode in enumerate(("off", "on", "off", "on")):
        map_id = h.map(f"cost-{k}")
        builder = MapBuilder(h.services) if mode == "on" else None
        if builder:
            builder.start()
        try:
            # the first 480 frames hold no revisit of themselves: the worker verifies and stores
            # edges but, as on any street driven once, has nothing to optimise
            _, seconds = h.upload(map_id, base, 0, 480, "A")
        finally:
            if builder:
                builder.stop()
        out[mode].append(round(480 / seconds, 1))
    off, on = float(np.median(out["off"])), float(np.median(out["on"]))
    return {"frames_per_s": out, "median_off": off, "median_on": on, "slowdown": round(1 - on / off, 3)}


def _step(T: np.ndarray) -> tuple[float, float]:
    from models.geometry import rotation_angle

    return float(np.linalg.norm(T[:3, 3])), float(rotation_angle(T[:3, :3]))


def _solved(res: Any, kfs: Any, G: np.ndarray) -> dict[str, Any]:
    P = np.array([res.poses[int(k)][:3, 3] for k in kfs.ids])
    return {"ate_m": round(_rigid(P, G)[2], 2), "seconds": round(res.seconds, 3), "outliers": len(res.outlier_edges)}


def graph_choices(h: Harness, map_id: int, gt: np.ndarray) -> dict[str, Any]:
    """The one-drive graph solved every way: Pose3/Sim3, kernels, LM/iSAM2 (ATE after each)."""
    from app.services.mapbuilder import odometry_edge
    from models.geometry import to_homogeneous
    from models.posegraph import (
        GraphEdge,
        IncrementalPoseGraph,
        PoseGraphConfig,
        odometry_sigmas,
        optimise_pose_graph,
    )

    kfs = h.keyframes(map_id)
    raw = to_homogeneous(kfs.raw)
    G = gt[kfs.frame_index][:, :3, 3]
    order = np.lexsort((kfs.frame_index, kfs.sessions))
    odometry = [
        odometry_edge(int(kfs.ids[a]), int(kfs.ids[b]), raw[a], raw[b])
        for a, b in itertools.pairwise(order)
        if kfs.sessions[a] == kfs.sessions[b]
    ]
    firsts = {int(kfs.ids[r]) for r in order if r == order[kfs.sessions[order] == kfs.sessions[r]][0]}
    loops = [
        GraphEdge(e.kind, e.source_id, e.target_id, to_homogeneous(e.T), e.sigmas)
        for e in h.edges(map_id)
        if e.kind != "odometry" and e.status != "pending"
    ]
    initial = {int(k): raw[r] for r, k in enumerate(kfs.ids)}
    anchor = sorted(firsts)  # the first keyframe of each session
    # the sigmas the devkit's t_err would suggest (2 % of the step) against the measured 8 %
    overconfident = [
        GraphEdge(e.kind, e.source, e.target, e.T_source_target, odometry_sigmas(*_step(e.T_source_target)))
        for e in odometry
    ]
    out: dict[str, Any] = {"raw_ate_m": round(_rigid(raw[:, :3, 3], G)[2], 2), "batch": {}}
    for name, conf in (
        ("pose3_gnc", PoseGraphConfig(robust_kernel="gnc")),
        ("pose3_cauchy", PoseGraphConfig(robust_kernel="cauchy")),
        ("pose3_huber", PoseGraphConfig(robust_kernel="huber")),
        ("pose3_none", PoseGraphConfig(robust_kernel="none")),
        ("sim3_cauchy", PoseGraphConfig(robust_kernel="cauchy", similarity=True)),
        ("sim3_none", PoseGraphConfig(robust_kernel="none", similarity=True)),
    ):
        res = optimise_pose_graph(initial, odometry + loops, anchor, conf)
        out["batch"][name] = _solved(res, kfs, G)
    res = optimise_pose_graph(initial, overconfident + loops, anchor, PoseGraphConfig(robust_kernel="cauchy"))
    out["batch"]["pose3_cauchy_odometry_2pct"] = _solved(res, kfs, G)
    # one false loop let through: two keyframes half a drive apart claimed to be 1 m apart,
    # with the tight sigmas of a verified edge; what each kernel makes of it
    a, b = int(kfs.ids[order[len(order) // 10]]), int(kfs.ids[order[len(order) * 6 // 10]])
    T_false = np.eye(4)
    T_false[2, 3] = 1.0
    false = GraphEdge("loop", a, b, T_false, loops[0].sigmas if loops else np.full(6, 0.01))
    out["false_loop"] = {}
    for kernel in ("gnc", "cauchy", "huber", "none"):
        res = optimise_pose_graph(initial, odometry + loops + [false], anchor, PoseGraphConfig(robust_kernel=kernel))
        out["false_loop"][kernel] = {
            **_solved(res, kfs, G),
            "false_edge_flagged": len(odometry) + len(loops) in res.outlier_edges,
        }
    # iSAM2: keyframes arrive in id order, 32 at a time, each loop with its newer keyframe
    isam = IncrementalPoseGraph(PoseGraphConfig(robust_kernel="huber"))
    row = {int(k): r for r, k in enumerate(kfs.ids)}
    seen: set[int] = set()
    pending = sorted(odometry + loops, key=lambda e: max(e.source, e.target))
    updates, t_updates = 0, 0.0
    p = 0
    for start in range(0, len(kfs.ids), 32):
        ids = [int(k) for k in kfs.ids[start : start + 32]]
        new = {k: raw[row[k]] for k in ids}
        seen.update(ids)
        batch = []
        while p < len(pending) and max(pending[p].source, pending[p].target) in seen:
            batch.append(pending[p])
            p += 1
        t0 = time.perf_counter()
        isam.add(new, batch, [k for k in ids if k in firsts])
        t_updates += time.perf_counter() - t0
        updates += 1
    est = isam.estimate()
    P = np.array([est[int(k)][:3, 3] for k in kfs.ids])
    out["isam2_huber"] = {
        "ate_m": round(_rigid(P, G)[2], 2),
        "updates": updates,
        "ms_per_update": round(1000 * t_updates / updates, 1),
    }
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--database-url", default=None, help="default: a fresh SQLite file")
    parser.add_argument("--query-stride", type=int, default=10, help="relocalize every N-th frame of a pass")
    parser.add_argument(
        "--plain-flow",
        action="store_true",
        help="VO's rotation on the plain flow, without the warp pass (ATDN_VO_WARP_REFINE=false)",
    )
    parser.add_argument(
        "--road-once",
        action="store_true",
        help="VO's road plane picked once at the net's speed, not settled at its own scale (ATDN_VO_SETTLE_ROAD=false)",
    )
    parser.add_argument(
        "--keep-moving",
        action="store_true",
        help="VO's fit keeps the points no static point could be (ATDN_VO_REJECT_MOVING=false)",
    )
    parser.add_argument(
        "--parts",
        default="one,choices,two,cost",
        help="which experiments, comma-separated, of one (drive), choices (needs one), two (vehicles), cost, "
        "lane (two vehicles, B 2.6 m to the left: bench.reloc_conditions' other-lane render; not in the default), "
        "vehicle and narrow (two vehicles, B with bench.reloc_conditions' other vehicle's camera, 95 degrees "
        "wide, or its narrow vehicle's, 60 degrees, each with its mount height; narrow-first: the van first, "
        "B KITTI's camera; not in the default), and any of bench.reloc_conditions' conditions (morning, dusk, fog, "
        "winter, ...: two vehicles, B under that condition; not in the default)",
    )
    parser.add_argument(
        "--no-mount",
        action="store_true",
        help="B's camera declared with its height only, not its turn (as before 24 December, a fourteenth session)",
    )
    parser.add_argument(
        "--mount",
        choices=("declared", "estimated", "off"),
        default="declared",
        help="declared: B declares its turn and the service estimates the rest (A's); estimated: only the heights "
        "are declared, the service estimates every turn; off: no estimate (as before 24 December, a fifteenth "
        "session), B's turn declared unless --no-mount",
    )
    parser.add_argument(
        "--no-loop-equalize",
        action="store_true",
        help="the worker's loop pairs that find too few correspondences are not run again on equalized images "
        "(ATDN_LOOP_EQUALIZE=false, as before 24 December, a seventeenth session)",
    )
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "shared_map.json")
    parser.add_argument("--plot", type=Path, default=REPO / "runs" / "bench" / "shared_map.png")
    args = parser.parse_args(argv)
    set_threads(2)
    import logging

    logging.getLogger("app.index.manager").setLevel(logging.ERROR)

    from models.data.kitti import KittiSequence
    from models.train.default_weights import render_heldout

    names = [render_heldout(args.shared, args.work, photo_seed=p) for p in (None, 7, 8)]
    base, second, third = (KittiSequence.open(args.work, n) for n in names)
    tmp = Path(tempfile.mkdtemp(prefix="atdn-bench-shared-"))
    try:
        h = Harness(
            tmp,
            args.database_url,
            args.weights,
            warp_refine=not args.plain_flow,
            settle_road=not args.road_once,
            reject_moving=not args.keep_moving,
            mount_estimate=args.mount != "off" and not args.no_mount,
            loop_equalize=not args.no_loop_equalize,
        )
        parts = set(args.parts.split(","))
        if "choices" in parts and "one" not in parts:
            parser.error("--parts: choices needs one (it re-solves the one drive's graph)")
        drive = choices = pair = cost = lane = None
        if "one" in parts:
            print("1. one drive of the whole route", flush=True)
            drive, drive_map = one_drive(h, base, second, args.query_stride)
            print(json.dumps(drive, indent=1), flush=True)
        if "choices" in parts:
            print("4. pose-graph choices on that graph", flush=True)
            choices = graph_choices(h, drive_map, base.require_poses())
            print(json.dumps(choices, indent=1), flush=True)
        if "two" in parts:
            print("2. two vehicles", flush=True)
            pair = two_vehicles(h, base, second, third, args.query_stride // 2 or 1)
            print(json.dumps(pair, indent=1), flush=True)
        if "lane" in parts:
            from bench.reloc_conditions import VARIANTS, render_variant

            other = next(v for v in VARIANTS if v.label.startswith("other lane"))
            lane_seq = KittiSequence.open(args.work, render_variant(args.shared, args.work, other))
            print("2b. two vehicles, B in the lane to the left", flush=True)
            lane = two_vehicles(h, base, lane_seq, third, args.query_stride // 2 or 1, name="two-lanes")
            print(json.dumps(lane, indent=1), flush=True)
        rigs = {}
        for part, first_word in (
            ("vehicle", "other vehicle"),
            ("narrow", "narrow vehicle"),
            ("narrow-first", "narrow"),
        ):
            if part not in parts:
                continue
            from bench.reloc_conditions import VARIANTS, render_variant

            rig = next(v for v in VARIANTS if v.label.startswith(first_word))
            rig_seq = KittiSequence.open(args.work, render_variant(args.shared, args.work, rig))
            # as the vehicle declares its camera: its height, and its turn unless --no-mount
            mount = {"mount_height_m": rig.options["mount_height_m"]}
            if not args.no_mount and args.mount != "estimated":
                mount |= {
                    "mount_yaw_deg": rig.options["camera_yaw_deg"],
                    "mount_pitch_deg": rig.options["camera_pitch_deg"],
                }
            if part == "narrow-first":  # the van drives first, and the map is in its frame
                print(f"2c. two vehicles, A the {rig.label}, B KITTI's camera", flush=True)
                rigs[part] = two_vehicles(
                    h, rig_seq, second, third, args.query_stride // 2 or 1, name=f"two-{part}", first_mount=mount
                )
            else:
                print(f"2c. two vehicles, B the {rig.label}", flush=True)
                rigs[part] = two_vehicles(
                    h, base, rig_seq, third, args.query_stride // 2 or 1, name=f"two-{part}", second_mount=mount
                )
            print(json.dumps(rigs[part], indent=1), flush=True)
        from bench.reloc_conditions import CONDITION_VARIANTS, Variant, render_variant

        lit = {}  # B under another light or weather (bench.reloc_conditions' renders of it)
        for condition in (c for c in CONDITION_VARIANTS if c in parts):
            seq = KittiSequence.open(
                args.work, render_variant(args.shared, args.work, Variant(condition, {"condition": condition}))
            )
            print(f"2d. two vehicles, B at {condition}", flush=True)
            lit[condition] = two_vehicles(h, base, seq, third, args.query_stride // 2 or 1, name=f"two-{condition}")
            print(json.dumps(lit[condition], indent=1), flush=True)
        if "cost" in parts:
            print("3. ingest with the worker on and off", flush=True)
            cost = ingest_cost(h, base)
            print(json.dumps(cost, indent=1), flush=True)
        plotted = {"one", "two"} <= parts  # the plot shows both maps
        if plotted:
            plot_maps(h, args.plot, drive_map, base)
        h.services.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    write_json(
        args.json,
        {
            "command": command_line("bench.shared_map", argv),
            "machine": machine(),
            "database": "sqlite" if args.database_url is None else args.database_url.split("://")[0],
            "one_drive": drive,
            "two_vehicles": pair,
            "two_lanes": lane,
            "two_vehicles_other_camera": rigs.get("vehicle"),
            "two_vehicles_narrow_camera": rigs.get("narrow"),
            "two_vehicles_narrow_camera_first": rigs.get("narrow-first"),
            "two_vehicles_b_under_another_condition": lit or None,
            "ingest_cost": cost,
            "graph_choices": choices,
        },
    )
    print(f"wrote {args.json}" + (f" and {args.plot}" if plotted else ""))


def plot_maps(h: Harness, path: Path, drive_map: int, base: Any) -> None:
    """Bird's-eye view: the one-drive map before and after, and the two-vehicle map, beside the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from app.db import repositories as repo

    fig, axes = plt.subplots(1, 2, figsize=(14, 6.5))
    gt = base.require_poses()  # every pass of the route drives these same poses
    kfs = h.keyframes(drive_map)
    G = gt[kfs.frame_index][:, :3, 3]
    ax = axes[0]
    ax.plot(G[:, 0], G[:, 2], color="0.6", lw=3, label="truth")
    for label, P, colour in (
        ("VO alone", kfs.raw[:, :3, 3], "tab:red"),
        ("optimised", kfs.poses[:, :3, 3], "tab:blue"),
    ):
        R, t, rmse = _rigid(P, G)
        Q = P @ R.T + t
        ax.plot(Q[:, 0], Q[:, 2], color=colour, lw=1, label=f"{label} (ATE {rmse:.1f} m)")
    ax.set_title("one drive of the held-out KITTI-00 route")
    with h.services.sessions() as db:
        maps = {m.map.name: m.map.id for m in repo.list_maps(db)}
    ax = axes[1]
    pair = maps.get("two-vehicles")
    if pair is not None:
        kfs = h.keyframes(pair)
        sessions = sorted(set(kfs.sessions.tolist()))
        starts = {sessions[0]: 0, sessions[1]: 600}
        G = np.array([gt[starts[int(s)] + int(f)][:3, 3] for s, f in zip(kfs.sessions, kfs.frame_index, strict=True)])
        ax.plot(gt[:1500, 0, 3], gt[:1500, 2, 3], color="0.6", lw=3, label="truth (frames 0-1499)")
        R, t, _ = _rigid(kfs.poses[:, :3, 3], G)
        for s, colour, name in zip(sessions, ("tab:blue", "tab:orange"), ("A", "B"), strict=True):
            m = kfs.sessions == s
            raw = kfs.raw[m, :3, 3] @ R.T + t
            opt = kfs.poses[m, :3, 3] @ R.T + t
            ax.plot(raw[:, 0], raw[:, 2], color=colour, lw=0.8, ls="--", label=f"{name}, own frame (before)")
            ax.plot(opt[:, 0], opt[:, 2], color=colour, lw=1.2, label=f"{name}, aligned (after)")
        ax.set_title("two vehicles, B starting where A is midway")
    for ax in axes:
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
