"""One image seen through another camera at the same place: a homography.

A camera that turns about its centre, or changes its focal length, sees the same rays: the
pixel ``p`` of camera B (intrinsics ``K_b``, rotated by ``R`` from camera A) shows what A's
pixel ``K_a R K_b⁻¹ p`` shows. Only what A never saw (beyond its border, where B is wider or
turned) is missing, and is filled with A's border pixels, repeated outwards. Repeated, a
border's local contrast is flat, where a reflection would make up a mirrored street; a
narrow lens's queries scored 0.549 against 0.326 for it (BENCHMARKS §12e). A change of mounting *height* moves the
camera, which no homography undoes; it is left to training.

The mapper's encoder flattens its last feature map, so it is sensitive to where things lie in
the frame: another vehicle's field of view (95 degrees against KITTI's 81) moves everything
towards the centre by a fifth. :func:`to_camera` undoes that exactly when the query's
intrinsics are known, by resampling every image to :data:`CANONICAL_CAMERA` (the camera the
encoder was trained with) before it is embedded.

That leaves a narrower lens's frame with a margin it never saw, which the encoder matches
poorly (a 60° lens: 0.549 recall@1 within 5 m, BENCHMARKS §12e). :func:`common_view` is the
other way round: the field of view that both of two cameras see, so that the map's keyframes
can be seen through a narrow query's own lens, and the query as it was taken (0.953, §12f).
"""

from __future__ import annotations

import numpy as np

from models.data.kitti import KITTI_00_INTRINSICS, Intrinsics
from models.errors import ShapeError

# What the bundled encoder was trained on: KITTI's left colour camera at the service's
# 416x128 (the synthetic drives are rendered with it)
CANONICAL_CAMERA = KITTI_00_INTRINSICS.scaled(416, 128)
# a camera turned further than this on its car (yaw or pitch) is not a road camera
MAX_MOUNT_TURN_DEG = 30.0
# focal lengths within this share, and principal points within this many pixels, count as
# the same camera: no resampling
_SAME_FOCAL = 0.005
_SAME_CENTRE_PX = 0.5


# a query's view of the map is worth its own embeddings only where it leaves out more than
# this share of the encoder camera's frame (a 70° lens leaves out 30 %, a 60° one 48 %)
_VIEW_MIN_LOST_AREA = 0.05


def homography(src: Intrinsics, dst: Intrinsics, rotation: np.ndarray | None = None) -> np.ndarray:
    """The 3x3 map from ``dst``'s pixels to ``src``'s: ``K_src R K_dst⁻¹``, where ``rotation``
    (3x3, default identity) turns ``dst``'s camera frame into ``src``'s."""
    r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise ShapeError(f"homography: rotation must be 3x3, got {r.shape}")
    return src.K @ r @ np.linalg.inv(dst.K)


def same_camera(a: Intrinsics, b: Intrinsics) -> bool:
    """Whether two cameras at the same image size differ too little to resample between."""
    if (a.width, a.height) != (b.width, b.height):
        return False
    focal = max(abs(a.fx / b.fx - 1.0), abs(a.fy / b.fy - 1.0))
    return focal < _SAME_FOCAL and max(abs(a.cx - b.cx), abs(a.cy - b.cy)) < _SAME_CENTRE_PX


def is_canonical(camera: Intrinsics) -> bool:
    """Whether images of ``camera`` reach the encoder unchanged (:func:`to_camera`)."""
    return same_camera(camera.scaled(CANONICAL_CAMERA.width, CANONICAL_CAMERA.height), CANONICAL_CAMERA)


def mount_rotation(yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> np.ndarray | None:
    """R_car_camera (3x3) of a camera turned on its car by ``yaw_deg`` (to the right, about the
    car's down axis) and then ``pitch_deg`` (up, about the camera's x axis), in the camera
    convention of x right, y down, z ahead; None for a camera that looks straight ahead."""
    if yaw_deg == 0.0 and pitch_deg == 0.0:
        return None
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    yaw = np.array([[np.cos(y), 0.0, np.sin(y)], [0.0, 1.0, 0.0], [-np.sin(y), 0.0, np.cos(y)]])
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), -np.sin(p)], [0.0, np.sin(p), np.cos(p)]])
    return yaw @ pitch


def to_camera(
    images: np.ndarray, src: Intrinsics, dst: Intrinsics = CANONICAL_CAMERA, mount: np.ndarray | None = None
) -> np.ndarray:
    """RGB uint8 images (N, H, W, 3) taken with ``src`` as ``dst`` would see them from the same
    place (bilinear; what ``src`` did not see repeats its border pixels).

    ``mount`` (R_car_camera, :func:`mount_rotation`) is how ``src`` is turned on its car; ``dst``
    then looks straight ahead along the car, so that a camera mounted 4° to the right sees the
    street as the encoder's camera does (the other vehicle's recall@1 within 5 m 0.808 -> 0.997,
    BENCHMARKS §12g). Without it ``dst`` has ``src``'s orientation. ``src`` is rescaled to the
    images' size first (intrinsics describe a camera at one size); the output has ``dst``'s
    size. Images from ``dst`` itself, not turned, come back unchanged.
    """
    import cv2

    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise ShapeError(f"to_camera: expected (N, H, W, 3) uint8 RGB images, got {arr.shape} {arr.dtype}")
    h, w = arr.shape[1:3]
    if (src.width, src.height) != (w, h):
        src = src.scaled(w, h)
    if mount is None and same_camera(src, dst):
        return arr
    # dst looks along the car: its rays, in src's frame, are R_car_camera^T times its own
    m = homography(src, dst, None if mount is None else np.asarray(mount, dtype=np.float64).T)
    size = (dst.width, dst.height)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP  # m maps the output's pixels to the input's
    return np.stack([cv2.warpPerspective(img, m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE) for img in arr])


def _extent(camera: Intrinsics) -> np.ndarray:
    """The tangents of a camera's field of view to its left, right, top and bottom edges."""
    w, h = camera.width, camera.height
    # the frame's edges lie half a pixel outside its outermost pixel centres
    return np.array(
        [
            (camera.cx + 0.5) / camera.fx,
            (w - 0.5 - camera.cx) / camera.fx,
            (camera.cy + 0.5) / camera.fy,
            (h - 0.5 - camera.cy) / camera.fy,
        ]
    )


def common_view(a: Intrinsics, b: Intrinsics) -> Intrinsics:
    """The camera, at ``a``'s image size, that sees what both ``a`` and ``b`` see from the same
    place and orientation: each edge of its frame is the nearer-in of the two's.

    Where ``b``'s field of view holds ``a``'s, it is ``a``; where ``a``'s holds ``b``'s, it is ``b``
    at ``a``'s size. A view narrower on one axis only has another aspect (fx != fy).
    """
    ea, eb = _extent(a), _extent(b)
    if np.any(ea <= 0) or np.any(eb <= 0):
        raise ShapeError(f"common_view: a camera whose principal point lies outside its frame: {a}, {b}")
    left, right, top, bottom = np.minimum(ea, eb)
    fx, fy = a.width / (left + right), a.height / (top + bottom)
    return Intrinsics(
        fx=float(fx), fy=float(fy), cx=float(left * fx - 0.5), cy=float(top * fy - 0.5), width=a.width, height=a.height
    )


def narrower_view(camera: Intrinsics, of: Intrinsics = CANONICAL_CAMERA) -> Intrinsics | None:
    """The view that ``camera`` (a query's lens) and ``of`` (the encoder's) both see, at ``of``'s
    size, where it leaves out enough of ``of``'s frame to be matched in it
    (:data:`_VIEW_MIN_LOST_AREA`); else None, and the query is matched through ``of``."""
    view = common_view(of, camera.scaled(of.width, of.height))
    ev, eo = _extent(view), _extent(of)
    seen = (ev[0] + ev[1]) * (ev[2] + ev[3]) / ((eo[0] + eo[1]) * (eo[2] + eo[3]))
    return view if 1.0 - seen > _VIEW_MIN_LOST_AREA else None
