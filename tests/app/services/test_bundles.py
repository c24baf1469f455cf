"""The COLMAP text model of the export, read back by pycolmap: camera scaling, pixel convention, poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.services.bundles import colmap_text_model
from models import geometry as G
from tests.utils.db import random_pose


def _read(tmp: Path, files: dict[str, str]):  # type: ignore[no-untyped-def]
    import pycolmap

    assert sorted(files) == ["cameras.txt", "images.txt", "points3D.txt"]
    for name, text in files.items():
        (tmp / name).write_text(text)
    model = pycolmap.Reconstruction()
    model.read_text(str(tmp))
    return model


def test_cameras_are_scaled_to_the_stored_images_per_session(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    kitti = {"fx": 718.856, "fy": 718.856, "cx": 607.1928, "cy": 185.2157, "width": 1241, "height": 376}
    small = {"fx": 240.0, "fy": 241.0, "cx": 208.0, "cy": 64.0, "width": 416, "height": 128}
    sessions = [{"id": 11, "camera": kitti}, {"id": 12, "camera": small}]
    poses = [random_pose(rng) for _ in range(3)]
    keyframes = [
        {"id": 5, "session_id": 11, "pose": poses[0].reshape(12).tolist()},
        {"id": 6, "session_id": 11, "pose": poses[1].reshape(12).tolist()},
        {"id": 9, "session_id": 12, "pose": poses[2].reshape(12).tolist()},
    ]
    model = _read(tmp_path, colmap_text_model(sessions, keyframes, {5: (416, 128), 6: (416, 128), 9: (416, 128)}))

    assert model.num_cameras() == 2
    by_image = {img.image_id: model.cameras[img.camera_id] for img in model.images.values()}
    assert by_image[5].camera_id == by_image[6].camera_id != by_image[9].camera_id
    big = by_image[5]
    assert (big.width, big.height) == (416, 128)
    sx, sy = 416 / 1241, 128 / 376
    # scaled with pixel centres at integers (ours), then moved to COLMAP's half-pixel origin
    want = [718.856 * sx, 718.856 * sy, (607.1928 + 0.5) * sx, (185.2157 + 0.5) * sy]
    np.testing.assert_allclose(big.params, want, rtol=1e-12)
    np.testing.assert_allclose(by_image[9].params, [240.0, 241.0, 208.5, 64.5], rtol=1e-12)
    for kf, pose in zip(keyframes, poses, strict=True):
        img = model.images[kf["id"]]
        assert img.name == f"{kf['id']}.jpg"
        world_from_cam = G.to_homogeneous(pose)
        np.testing.assert_allclose(img.cam_from_world().matrix(), G.se3_inverse(world_from_cam)[:3], atol=1e-9)
        # a point in front of the camera projects where the pinhole model of the session says
        p_cam = np.array([0.7, -0.2, 12.0])
        p_world = world_from_cam[:3, :3] @ p_cam + world_from_cam[:3, 3]
        fx, fy, cx, cy = model.cameras[img.camera_id].params
        np.testing.assert_allclose(img.project_point(p_world), [fx * 0.7 / 12 + cx, fy * -0.2 / 12 + cy], atol=1e-6)


def test_a_session_with_images_of_two_sizes_gets_two_cameras(tmp_path: Path) -> None:
    cam = {"fx": 240.0, "fy": 240.0, "cx": 207.5, "cy": 63.5, "width": 416, "height": 128}
    pose = np.eye(4)[:3].reshape(12).tolist()
    keyframes = [{"id": 1, "session_id": 1, "pose": pose}, {"id": 2, "session_id": 1, "pose": pose}]
    model = _read(tmp_path, colmap_text_model([{"id": 1, "camera": cam}], keyframes, {1: (416, 128), 2: (208, 64)}))
    sizes = sorted((c.width, c.height) for c in model.cameras.values())
    assert sizes == [(208, 64), (416, 128)]
    half = next(c for c in model.cameras.values() if c.width == 208)
    np.testing.assert_allclose(half.params, [120.0, 120.0, 104.0, 32.0], rtol=1e-12)
