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
"""

from __future__ import annotations

import numpy as np

from models.data.kitti import KITTI_00_INTRINSICS, Intrinsics
from models.errors import ShapeError

# What the bundled encoder was trained on: KITTI's left colour camera at the service's
# 416x128 (the synthetic drives are rendered with it)
CANONICAL_CAMERA = KITTI_00_INTRINSICS.scaled(416, 128)
# focal lengths within this share, and principal points within this many pixels, count as
# the same camera: no resampling
_SAME_FOCAL = 0.005
_SAME_CENTRE_PX = 0.5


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


def to_camera(images: np.ndarray, src: Intrinsics, dst: Intrinsics = CANONICAL_CAMERA) -> np.ndarray:
    """RGB uint8 images (N, H, W, 3) taken with ``src`` as ``dst`` would see them from the same
    place and orientation (bilinear; what ``src`` did not see repeats its border pixels).

    ``src`` is rescaled to the images' size first (intrinsics describe a camera at one size);
    the output has ``dst``'s size. Images from ``dst`` itself come back unchanged.
    """
    import cv2

    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise ShapeError(f"to_camera: expected (N, H, W, 3) uint8 RGB images, got {arr.shape} {arr.dtype}")
    h, w = arr.shape[1:3]
    if (src.width, src.height) != (w, h):
        src = src.scaled(w, h)
    if same_camera(src, dst):
        return arr
    m = homography(src, dst)
    size = (dst.width, dst.height)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP  # m maps the output's pixels to the input's
    return np.stack([cv2.warpPerspective(img, m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE) for img in arr])
