"""Maps, sessions, keyframes and trajectories: the read/write operations around ingest.

Each function takes the services and keyword arguments and returns plain data shaped like
the API contract; each owns its transaction.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from app.core.errors import InvalidInput
from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import DriveSession, Keyframe
from app.services.container import Services
from models.data.kitti import format_kitti_poses, format_tum_trajectory
from models.geometry import to_homogeneous


def pose12(pose: np.ndarray) -> list[float]:
    """(3, 4) or (4, 4) -> the API's 12 floats, row-major."""
    return [float(v) for v in np.asarray(pose)[:3, :4].reshape(12)]


def map_out(summary: repo.MapSummary) -> dict[str, Any]:
    m = summary.map
    return {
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
    }


def session_out(summary: repo.SessionSummary) -> dict[str, Any]:
    s: DriveSession = summary.session
    return {
        "id": s.id,
        "map_id": s.map_id,
        "vehicle_id": s.vehicle_id,
        "camera": camera_out(s),
        "frame_count": summary.frame_count,
        "keyframe_count": summary.keyframe_count,
        "next_index": s.next_index,
        "created_at": s.created_at,
    }


def keyframe_out(k: Keyframe) -> dict[str, Any]:
    return {
        "id": k.id,
        "session_id": k.session_id,
        "frame_index": k.frame_index,
        "timestamp": k.timestamp,
        "pose": pose12(k.pose),
    }


def create_map(services: Services, *, name: str, description: str = "", encoder_version: str | None = None) -> dict:
    version = encoder_version or services.pipeline.default_encoder_version
    with services.sessions() as db:
        begin_write(db)
        row = repo.create_map(db, name=name.strip(), description=description, encoder_version=version)
        db.commit()
        return map_out(repo.get_map_summary(db, map_id=row.id))


def list_maps(services: Services, *, offset: int = 0, limit: int = 100) -> dict[str, Any]:
    """A page of maps; ``count`` is the number of maps in all, for paging."""
    with services.sessions() as db:
        data = [map_out(s) for s in repo.list_maps(db, offset=offset, limit=limit)]
        return {"data": data, "count": repo.count_maps(db)}


def count_maps(services: Services) -> int:
    with services.sessions() as db:
        return repo.count_maps(db)


def get_map(services: Services, *, map_id: int) -> dict[str, Any]:
    with services.sessions() as db:
        return map_out(repo.get_map_summary(db, map_id=map_id))


def delete_map(services: Services, *, map_id: int) -> None:
    with services.sessions() as db:
        begin_write(db)
        repo.delete_map(db, map_id=map_id)
        db.commit()
    services.index.drop(map_id)


def create_session(services: Services, *, map_id: int, vehicle_id: str, camera: dict[str, Any]) -> dict[str, Any]:
    with services.sessions() as db:
        begin_write(db)
        row = repo.create_session(db, map_id=map_id, vehicle_id=vehicle_id, **camera)
        db.commit()
        return session_out(repo.get_session_summary(db, session_id=row.id))


def get_session(services: Services, *, session_id: int) -> dict[str, Any]:
    with services.sessions() as db:
        return session_out(repo.get_session_summary(db, session_id=session_id))


TrajectoryFormat = Literal["kitti", "tum", "json"]


def trajectory(services: Services, *, session_id: int, fmt: TrajectoryFormat) -> str | dict[str, Any]:
    """Every frame's session-frame pose, as KITTI text, TUM text or JSON."""
    with services.sessions() as db:
        traj = repo.session_trajectory(db, session_id=session_id)
    if fmt == "json":
        frames = [
            {"index": int(i), "timestamp": float(t), "pose": pose12(p)}
            for i, t, p in zip(traj.index, traj.timestamp, traj.pose, strict=True)
        ]
        return {"session_id": session_id, "frames": frames}
    poses = to_homogeneous(traj.pose) if len(traj) else np.zeros((0, 4, 4))
    if fmt == "kitti":
        return format_kitti_poses(poses) if len(traj) else ""
    if fmt == "tum":
        return format_tum_trajectory(traj.timestamp, poses) if len(traj) else ""
    raise InvalidInput(f"unknown trajectory format {fmt!r}; use kitti, tum or json")


def keyframe_page(services: Services, *, map_id: int, offset: int, limit: int) -> dict[str, Any]:
    """A page of a map's keyframes by id; ``count`` is the map's number of keyframes in all."""
    with services.sessions() as db:
        total = repo.get_map_summary(db, map_id=map_id).keyframe_count
        data = [keyframe_out(k) for k in repo.keyframe_page(db, map_id=map_id, offset=offset, limit=limit)]
    return {"data": data, "count": total}


def keyframe_image(services: Services, *, keyframe_id: int) -> bytes:
    with services.sessions() as db:
        return bytes(repo.get_keyframe(db, keyframe_id=keyframe_id).image_jpeg)
