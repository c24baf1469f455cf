"""The classical baselines the benchmarks stand our models beside: ORB VO, and thumbnail and HOG retrieval."""

import numpy as np
import pytest

from models.baselines import hog_descriptors, orb_odometry, thumbnail_descriptors
from models.data.kitti import KittiSequence, load_image
from models.errors import ShapeError
from models.geometry import relative_from_trajectory, rotation_angle
from tests.utils.drives import tiny_drive


def test_orb_odometry_follows_a_rendered_drive(tmp_path):
    tiny_drive(tmp_path, "01", seed=3, frames=40, width=416, height=128)
    seq = KittiSequence.open(tmp_path, "01")
    images = np.stack([load_image(p) for p in seq.image_paths])
    gt = seq.require_poses()
    result = orb_odometry(images, seq.intrinsics, gt)
    assert result.poses.shape == (40, 4, 4)
    np.testing.assert_allclose(result.poses[0], gt[0])
    # the scale is the ground truth's, so the path length matches; the direction is ORB's own
    steps = np.linalg.norm(np.diff(result.poses[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1), rtol=1e-6)
    assert result.failures < 4
    # frame to frame at 416x128 ORB has a few bad pairs (measured here: 5 of 39 off by > 60
    # degrees), but most steps point the true way and turn the true amount; a sign or
    # convention error would give cosines near -1 and rotations off by the whole turn
    est, true = relative_from_trajectory(result.poses), relative_from_trajectory(gt)
    cos = np.einsum("ni,ni->n", est[:, :3, 3], true[:, :3, 3]) / (
        np.linalg.norm(est[:, :3, 3], axis=1) * np.linalg.norm(true[:, :3, 3], axis=1)
    )
    assert np.median(cos) > 0.98 and np.mean(cos > 0.9) > 0.7
    rot_err = [np.degrees(rotation_angle(a[:3, :3].T @ b[:3, :3])) for a, b in zip(est, true, strict=True)]
    assert np.median(rot_err) < 0.3


def test_orb_odometry_survives_a_car_standing_still(tmp_path):
    """No parallax makes OpenCV's essential-matrix solver assert; that pair is a failure, not a crash."""
    tiny_drive(tmp_path, "01", seed=3, frames=2, width=416, height=128)
    seq = KittiSequence.open(tmp_path, "01")
    still = np.stack([load_image(seq.image_paths[0])] * 4)
    gt = np.repeat(seq.require_poses()[:1], 4, axis=0)
    gt[:, 2, 3] += np.arange(4) * 1e-3  # the ground truth creeps; the images do not
    result = orb_odometry(still, seq.intrinsics, gt)
    assert result.failures == 3
    assert np.isfinite(result.poses).all()


def test_thumbnails_are_zero_mean_unit_norm_and_exposure_blind():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 200, (128, 416, 3), np.uint8)
    brighter = np.clip(img.astype(np.int32) * 1.2 + 10, 0, 255).astype(np.uint8)
    d = thumbnail_descriptors(np.stack([img, brighter]))
    assert d.shape == (2, 320) and d.dtype == np.float32
    np.testing.assert_allclose(d.mean(1), 0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)
    assert float(d[0] @ d[1]) > 0.99


def test_hog_tells_places_apart_and_ignores_exposure_and_haze():
    """Two rendered frames of one street a few metres apart, and a frame far away: HOG puts
    the near pair closer, and neither a brighter exposure nor a uniform grey veil moves it."""
    from models.data.kitti import KITTI_00_INTRINSICS
    from models.data.synth import Renderer, World, make_procedural_drive

    poses, streets = make_procedural_drive(3, 300)
    world = World.build(poses, 3, streets=streets)
    r = Renderer(world, KITTI_00_INTRINSICS.scaled(208, 64))
    imgs = np.stack([r.render(poses[i]).image for i in (100, 102, 250)])
    brighter = np.clip(imgs[0].astype(np.int32) * 1.3 + 10, 0, 255).astype(np.uint8)
    veiled = (imgs[0] * 0.7 + 0.3 * 160).astype(np.uint8)
    d = hog_descriptors(np.concatenate([imgs, brighter[None], veiled[None]]))
    assert d.shape == (5, 3420) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)
    dist = np.linalg.norm(d[0] - d[1:], axis=1)  # to: 2 frames on, 150 frames on, brighter, veiled
    assert dist[0] < dist[1]
    assert dist[2] < 0.25 * dist[1] and dist[3] < 0.5 * dist[1]
    with pytest.raises(ShapeError, match="multiples of 8"):
        hog_descriptors(imgs, size=(100, 40))
