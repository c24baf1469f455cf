import dataclasses

import numpy as np
import pytest

from models.data.kitti import Intrinsics
from models.data.synth.conditions import CameraRig
from models.errors import ShapeError
from models.views import (
    CANONICAL_CAMERA,
    common_view,
    homography,
    is_canonical,
    mount_rotation,
    narrower_view,
    same_camera,
    to_camera,
)


def ray_scene(camera: Intrinsics, rotation: np.ndarray | None = None) -> np.ndarray:
    """One (1, H, W, 3) uint8 view of a world painted on the sphere of directions: each pixel's
    colour a smooth function of its ray in the world frame (``rotation``: camera -> world)."""
    r = np.eye(3) if rotation is None else rotation
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.K).T @ r.T
    x, y = rays[..., 0] / rays[..., 2], rays[..., 1] / rays[..., 2]
    img = np.stack([np.sin(4 * x), np.cos(5 * y + x), np.sin(3 * x * y + 2 * y)], -1)
    return ((img * 0.5 + 0.5) * 255).round().astype(np.uint8)[None]


def wider(camera: Intrinsics, fov_deg: float, centre_shift_px: float = 0.0) -> Intrinsics:
    """``camera`` with another field of view (as the renderer's rig has it) and its centre moved."""
    other = CameraRig(fov_deg=fov_deg).intrinsics(camera)
    return dataclasses.replace(other, cx=other.cx + centre_shift_px)


def test_a_wider_camera_is_resampled_to_what_the_canonical_one_sees():
    vehicle = wider(CANONICAL_CAMERA, 95.0, centre_shift_px=6.0)
    truth = ray_scene(CANONICAL_CAMERA).astype(np.float64)
    seen = ray_scene(vehicle)
    as_canonical = to_camera(seen, vehicle).astype(np.float64)
    assert as_canonical.shape == truth.shape
    # the wider view holds everything the canonical one sees: the whole frame agrees to
    # interpolation error, where the raw frame is another picture
    assert np.abs(as_canonical - truth).mean() < 1.5
    assert np.abs(seen.astype(np.float64) - truth).mean() > 20


def test_a_mount_turned_right_and_up_looks_right_and_up_along_the_car():
    # the camera's optical axis in the car's frame (x right, y down, z ahead)
    axis = mount_rotation(10.0, 0.0) @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(axis, [np.sin(np.radians(10.0)), 0.0, np.cos(np.radians(10.0))], atol=1e-12)
    axis = mount_rotation(0.0, 10.0) @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(axis, [0.0, -np.sin(np.radians(10.0)), np.cos(np.radians(10.0))], atol=1e-12)
    # yaw about the car's down axis after the pitch: the camera's x axis stays level
    turned = mount_rotation(4.0, -3.0)
    assert turned is not None
    assert abs((turned @ np.array([1.0, 0.0, 0.0]))[1]) < 1e-12
    np.testing.assert_allclose(turned @ turned.T, np.eye(3), atol=1e-12)
    assert mount_rotation(0.0, 0.0) is None
    np.testing.assert_array_equal(CameraRig().rotation(), np.eye(3))  # the renderer's rig, not turned


def test_a_camera_turned_on_its_car_is_turned_back_to_look_straight_ahead():
    # another vehicle: 95 degrees wide, turned 4 degrees right and 3 down on its car
    vehicle = wider(CANONICAL_CAMERA, 95.0)
    mount = mount_rotation(4.0, -3.0)
    assert mount is not None
    truth = ray_scene(CANONICAL_CAMERA).astype(np.float64)  # the car's straight ahead
    seen = ray_scene(vehicle, rotation=mount)
    turned_back = to_camera(seen, vehicle, mount=mount).astype(np.float64)
    only_resampled = to_camera(seen, vehicle).astype(np.float64)
    inner = (slice(8, -8), slice(16, -16))  # what a 95-degree lens turned by 4 degrees still sees
    assert np.abs(turned_back[0][inner] - truth[0][inner]).mean() < 1.5
    assert np.abs(only_resampled[0][inner] - truth[0][inner]).mean() > 10
    # the encoder's own camera, turned, is resampled too, where unturned it passes as it is
    same = ray_scene(CANONICAL_CAMERA, rotation=mount)
    assert (
        np.abs(to_camera(same, CANONICAL_CAMERA, mount=mount).astype(np.float64)[0][inner] - truth[0][inner]).mean()
        < 1.5
    )


def test_a_narrower_camera_fills_the_centre_exactly_and_repeats_its_border_in_the_rest():
    tele = wider(CANONICAL_CAMERA, 70.0)
    seen = ray_scene(tele)
    out = to_camera(seen, tele).astype(np.float64)
    truth = ray_scene(CANONICAL_CAMERA).astype(np.float64)
    # the tele camera saw the central 0.82 of the canonical frame's width
    h, w = truth.shape[1:3]
    inner = (slice(None), slice(h // 8, h - h // 8), slice(w // 8, w - w // 8))
    assert np.abs(out[inner] - truth[inner]).mean() < 1.5
    assert np.isfinite(out).all() and out.shape == truth.shape
    # beyond what it saw, each row holds the colour of the tele frame's edge at that height: a
    # focal change keeps rows as rows, so the whole margin of a row is one colour (a reflection
    # would mirror the street into it)
    margin = int(0.08 * w)
    rows = slice(h // 4, h - h // 4)
    left = out[0, rows, :margin]
    assert np.ptp(left, axis=1).max() <= 1.0
    y = tele.cy + (np.arange(h)[rows] - CANONICAL_CAMERA.cy) * tele.fy / CANONICAL_CAMERA.fy
    edge = np.stack([np.interp(y, np.arange(h), seen[0, :, 0, c].astype(np.float64)) for c in range(3)], -1)
    assert np.abs(left[:, 0] - edge).max() <= 2.0


def test_the_same_camera_at_another_size_passes_unchanged():
    full = Intrinsics(718.856, 718.856, 607.1928, 185.2157, 1241, 376)  # KITTI's, as a vehicle sends it
    images = ray_scene(CANONICAL_CAMERA)
    assert to_camera(images, full) is images
    assert is_canonical(full) and not is_canonical(wider(full, 95.0))
    assert same_camera(CANONICAL_CAMERA, CANONICAL_CAMERA)
    assert not same_camera(CANONICAL_CAMERA, CANONICAL_CAMERA.scaled(208, 64))


def test_the_homography_maps_pixels_through_the_rotation():
    yaw = np.radians(5.0)
    rot = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    m = homography(CANONICAL_CAMERA, CANONICAL_CAMERA, rot)
    # the principal point of the turned camera looks along its optical axis, which the original
    # sees at fx tan(yaw) right of its own principal point
    p = m @ np.array([CANONICAL_CAMERA.cx, CANONICAL_CAMERA.cy, 1.0])
    assert p[0] / p[2] == pytest.approx(CANONICAL_CAMERA.cx + CANONICAL_CAMERA.fx * np.tan(yaw))
    assert p[1] / p[2] == pytest.approx(CANONICAL_CAMERA.cy)
    with pytest.raises(ShapeError, match="3x3"):
        homography(CANONICAL_CAMERA, CANONICAL_CAMERA, np.eye(4))


def test_to_camera_refuses_what_is_not_rgb_uint8():
    with pytest.raises(ShapeError, match="uint8 RGB"):
        to_camera(np.zeros((1, 8, 8, 3), np.float32), CANONICAL_CAMERA)
    with pytest.raises(ShapeError, match="uint8 RGB"):
        to_camera(np.zeros((8, 8, 3), np.uint8), CANONICAL_CAMERA)


def test_the_common_view_of_two_cameras_is_what_both_of_them_see():
    tele, wide = wider(CANONICAL_CAMERA, 60.0), wider(CANONICAL_CAMERA, 95.0)
    # one inside the other: the inner one, at the first one's size
    assert same_camera(common_view(CANONICAL_CAMERA, tele), tele)
    assert same_camera(common_view(CANONICAL_CAMERA, wide), CANONICAL_CAMERA)
    assert same_camera(common_view(CANONICAL_CAMERA, tele.scaled(832, 256)), tele)
    # one turned sideways (its centre moved): each edge the nearer-in of the two
    shifted = dataclasses.replace(CANONICAL_CAMERA, cx=CANONICAL_CAMERA.cx + 30.0)
    view = common_view(CANONICAL_CAMERA, shifted)
    truth = ray_scene(view).astype(np.float64)
    for camera in (CANONICAL_CAMERA, shifted):
        # both see all of the view: resampled from either, the whole frame agrees
        assert np.abs(to_camera(ray_scene(camera), camera, view).astype(np.float64) - truth).mean() < 1.5
    assert view.fx > CANONICAL_CAMERA.fx and abs(view.fy - CANONICAL_CAMERA.fy) < 1e-6  # narrower across only


def test_only_a_lens_that_leaves_out_enough_of_the_encoders_frame_has_a_view_of_its_own():
    assert narrower_view(CANONICAL_CAMERA) is None
    assert narrower_view(wider(CANONICAL_CAMERA, 95.0)) is None
    assert narrower_view(dataclasses.replace(CANONICAL_CAMERA, cx=CANONICAL_CAMERA.cx + 2.0)) is None  # 1 %
    tele = wider(CANONICAL_CAMERA, 60.0).scaled(1241, 376)  # as a client sends it, at its own size
    view = narrower_view(tele)
    assert view is not None and same_camera(view, tele.scaled(416, 128))
