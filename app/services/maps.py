"""Maps, sessions, keyframes and trajectories: the read/write operations around ingest.

Each function takes the services and keyword arguments and returns plain data shaped like
the API contract; each owns its transaction.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any, Literal

import numpy as np

from app.core.errors import InvalidInput
from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import DriveSession, Keyframe
from app.services.container import Services
from app.services.images import decode_image
from models.data.kitti import format_kitti_poses, format_tum_trajectory
from models.geometry import interpolate_corrections, se3_inverse, to_homogeneous
from models.unionfind import UnionFind


def pose12(pose: np.ndarray) -> list[float]:
    """(3, 4) or (4, 4) -> the API's 12 floats, row-major."""
    return [float(v) for v in np.asarray(pose)[:3, :4].reshape(12)]


def session_components(sessions: list[tuple[int, bool]], links: list[tuple[int, int]]) -> list[list[int]]:
    """Sessions grouped by the inter-session edges that join them, the main component first.

    ``sessions`` are (id, aligned) pairs. The main component holds the aligned sessions (the
    map frame); the others follow by their oldest session.
    """
    uf = UnionFind(sid for sid, _ in sessions)
    known = set(uf.parent)
    for a, b in links:
        if a in known and b in known:
            uf.union(a, b)
    groups = uf.groups()
    aligned = {sid for sid, ok in sessions if ok}
    return sorted(groups, key=lambda g: (not (set(g) & aligned), g[0]))


def _components(db: Any, map_id: int) -> list[list[int]]:
    """The map's components over the sessions that hold keyframes (an empty session is no place)."""
    placed = repo.sessions_with_keyframes(db, map_id=map_id)
    drives = [d for d in repo.list_sessions(db, map_id=map_id) if d.id in placed]
    return session_components([(d.id, bool(d.aligned)) for d in drives], repo.session_links(db, map_id=map_id))


def graph_fields(db: Any, map_id: int) -> dict[str, Any]:
    comps = _components(db, map_id)
    return {
        "components": len(comps),
        "loop_edges": repo.graph_counts(db, map_id=map_id).loop_edges,
        "worker_lag_keyframes": repo.builder_lag(db, map_id=map_id).pending_keyframes,
    }


def map_out(summary: repo.MapSummary, graph: dict[str, Any]) -> dict[str, Any]:
    m = summary.map
    return {
        **graph,
        "revision": m.revision,
        "optimised_at": m.optimised_at,
        "id": m.id,
        "name": m.name,
        "description": m.description,
        "created_at": m.created_at,
        "session_count": summary.session_count,
        "frame_count": summary.frame_count,
        "keyframe_count": summary.keyframe_count,
        "encoder_version": m.encoder_version,
    }


def camera_out(s: DriveSession) -> dict[str, Any]:
    """A session's camera as the API and the exports spell it."""
    return {
        "fx": s.fx,
        "fy": s.fy,
        "cx": s.cx,
        "cy": s.cy,
        "width": s.width,
        "height": s.height,
        "mount_height_m": s.mount_height_m,
        "mount_yaw_deg": s.mount_yaw_deg,
        "mount_pitch_deg": s.mount_pitch_deg,
    }


def mount_out(s: DriveSession) -> dict[str, Any]:
    """Where a session camera's turn (``camera.mount_yaw_deg`` and ``mount_pitch_deg``) comes from,
    as the API and the exports spell it."""
    return {"mount_source": s.mount_source, "mount_since_index": s.mount_since_index, "mount_pairs": s.mount_pairs}


def session_out(summary: repo.SessionSummary) -> dict[str, Any]:
    s: DriveSession = summary.session
    return {
        "id": s.id,
        "map_id": s.map_id,
        "vehicle_id": s.vehicle_id,
        "camera": camera_out(s),
        **mount_out(s),
        "frame_count": summary.frame_count,
        "keyframe_count": summary.keyframe_count,
        "next_index": s.next_index,
        "created_at": s.created_at,
        "aligned": bool(s.aligned),
    }


def keyframe_out(k: Keyframe) -> dict[str, Any]:
    return {
        "id": k.id,
        "session_id": k.session_id,
        "frame_index": k.frame_index,
        "timestamp": k.timestamp,
        "pose": pose12(k.pose),
        "pose_session": pose12(k.pose_session),
    }


def create_map(services: Services, *, name: str, description: str = "", encoder_version: str | None = None) -> dict:
    version = encoder_version or services.pipeline.default_encoder_version
    with services.sessions() as db:
        begin_write(db)
        row = repo.create_map(db, name=name.strip(), description=description, encoder_version=version)
        db.commit()
        return map_out(repo.get_map_summary(db, map_id=row.id), graph_fields(db, row.id))


def list_maps(
    services: Services, *, offset: int = 0, limit: int = 100, only: Collection[int] | None = None
) -> dict[str, Any]:
    """A page of maps (of ``only`` these, if given: a vehicle key's); ``count`` is all of them."""
    with services.sessions() as db:
        page = repo.list_maps(db, offset=offset, limit=limit, map_ids=only)
        data = [map_out(s, graph_fields(db, s.map.id)) for s in page]
        return {"data": data, "count": repo.count_maps(db, map_ids=only)}


def count_maps(services: Services) -> int:
    with services.sessions() as db:
        return repo.count_maps(db)


def get_map(services: Services, *, map_id: int) -> dict[str, Any]:
    with services.sessions() as db:
        return map_out(repo.get_map_summary(db, map_id=map_id), graph_fields(db, map_id))


def delete_map(services: Services, *, map_id: int) -> None:
    with services.sessions() as db:
        begin_write(db)
        repo.delete_map(db, map_id=map_id)
        db.commit()
    services.index.drop(map_id)
    from app.services.relocalize import heads_of  # relocalize imports this module

    heads_of(services).drop(map_id)


def create_session(services: Services, *, map_id: int, vehicle_id: str, camera: dict[str, Any]) -> dict[str, Any]:
    with services.sessions() as db:
        begin_write(db)
        row = repo.create_session(db, map_id=map_id, vehicle_id=vehicle_id, **camera)
        db.commit()
        return session_out(repo.get_session_summary(db, session_id=row.id))


def get_session(services: Services, *, session_id: int) -> dict[str, Any]:
    with services.sessions() as db:
        return session_out(repo.get_session_summary(db, session_id=session_id))


def session_page(services: Services, *, map_id: int, offset: int, limit: int) -> dict[str, Any]:
    """A page of a map's sessions by id; ``count`` is the map's number of sessions in all."""
    with services.sessions() as db:
        total = repo.get_map_summary(db, map_id=map_id).session_count
        data = [session_out(s) for s in repo.session_page(db, map_id=map_id, offset=offset, limit=limit)]
    return {"data": data, "count": total}


TrajectoryFormat = Literal["kitti", "tum", "json"]


def map_frame_trajectory(db: Any, *, session_id: int) -> tuple[repo.Trajectory, np.ndarray, bool, int]:
    """A session's frames with their poses in the map frame (N, 4, 4), its ``aligned``, the revision.

    Frames follow their keyframes: each frame's raw VO pose is moved by its keyframes'
    correction (optimised pose times inverse raw pose), interpolated between the two keyframes
    around it; frames after the last keyframe take the session's ``T_map_session``.
    """
    traj = repo.session_trajectory(db, session_id=session_id)
    drive = repo.get_session(db, session_id=session_id)
    revision = int(repo.get_map(db, map_id=drive.map_id).revision)
    if not len(traj):
        return traj, np.zeros((0, 4, 4)), bool(drive.aligned), revision
    kfs = repo.session_keyframe_poses(db, session_id=session_id)
    corrections = to_homogeneous(kfs.poses) @ se3_inverse(to_homogeneous(kfs.raw)) if len(kfs.frame_index) else None
    C = interpolate_corrections(
        traj.index,
        kfs.frame_index,
        corrections if corrections is not None else np.zeros((0, 4, 4)),
        to_homogeneous(traj.T_map_session),
    )
    return traj, C @ to_homogeneous(traj.pose), bool(drive.aligned), revision


def trajectory(services: Services, *, session_id: int, fmt: TrajectoryFormat) -> str | dict[str, Any]:
    """Every frame's pose in the map frame (the session's own while unaligned): KITTI, TUM or JSON."""
    if fmt not in ("kitti", "tum", "json"):
        raise InvalidInput(f"unknown trajectory format {fmt!r}; use kitti, tum or json")
    with services.sessions() as db:
        traj, poses, aligned, revision = map_frame_trajectory(db, session_id=session_id)
    if fmt == "json":
        frames = [
            {"index": int(i), "timestamp": float(t), "pose": pose12(p)}
            for i, t, p in zip(traj.index, traj.timestamp, poses, strict=True)
        ]
        return {"session_id": session_id, "aligned": aligned, "revision": revision, "frames": frames}
    if fmt == "kitti":
        return format_kitti_poses(poses) if len(traj) else ""
    return format_tum_trajectory(traj.timestamp, poses) if len(traj) else ""


def graph(services: Services, *, map_id: int) -> dict[str, Any]:
    """The map's pose graph: keyframes as nodes, every stored edge, and the components."""
    with services.sessions() as db:
        map_row = repo.get_map(db, map_id=map_id)
        comps = _components(db, map_id)
        kfs = repo.graph_keyframes(db, map_id=map_id)
        edges = repo.graph_edges(db, map_id=map_id)
        nodes = [
            {"id": int(k), "session_id": int(s), "frame_index": int(f), "pose": pose12(p)}
            for k, s, f, p in zip(kfs.ids, kfs.sessions, kfs.frame_index, kfs.poses, strict=True)
        ]
        return {
            "map_id": map_id,
            "revision": int(map_row.revision),
            "components": comps,
            "nodes": nodes,
            "edges": [
                {
                    "id": e.id,
                    "kind": e.kind,
                    "status": e.status,
                    "source": e.source_id,
                    "target": e.target_id,
                    "T": pose12(e.T),
                    "sigmas": [float(v) for v in e.sigmas],
                    "stats": e.stats,
                }
                for e in edges
            ],
        }


def keyframe_page(services: Services, *, map_id: int, offset: int, limit: int) -> dict[str, Any]:
    """A page of a map's keyframes by id; ``count`` is the map's number of keyframes in all."""
    with services.sessions() as db:
        total = repo.get_map_summary(db, map_id=map_id).keyframe_count
        data = [keyframe_out(k) for k in repo.keyframe_page(db, map_id=map_id, offset=offset, limit=limit)]
    return {"data": data, "count": total}


def keyframe_image(services: Services, *, keyframe_id: int) -> bytes:
    with services.sessions() as db:
        return bytes(repo.get_keyframe(db, keyframe_id=keyframe_id).image_jpeg)


def decoded_keyframe_image(services: Services, keyframe_id: int) -> np.ndarray:
    """A keyframe's stored image, decoded: (H, W, 3) uint8 RGB at the pipeline's size, read-only
    (what relocalization's refinement and loop verification compare a query with); the last
    ``Settings.keyframe_image_cache`` of them are kept decoded."""
    width, height = services.pipeline.image_size

    def load() -> np.ndarray:
        jpeg = keyframe_image(services, keyframe_id=keyframe_id)
        return decode_image(jpeg, name=f"keyframe {keyframe_id}", max_pixels=width * height)

    return services.keyframe_images.get(keyframe_id, load)
