"""Decoding uploaded images safely.

The header is read first (dimensions and format, without decoding the pixels), so that a
decompression bomb — a small file that declares a huge image — is refused before any memory
is spent on it. Only PNG and JPEG are accepted.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from app.core.errors import InvalidInput, PayloadTooLarge

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"


def image_format(data: bytes) -> str | None:
    if data.startswith(PNG_MAGIC):
        return "png"
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    return None


def image_size(data: bytes, fmt: str) -> tuple[int, int] | None:
    """(width, height) from the PNG IHDR or the JPEG SOF header, without decoding; None if absent."""
    if fmt == "png":
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 7 : i + 9], "big"), int.from_bytes(data[i + 5 : i + 7], "big")
        i += 2 + length
    return None


def decode_image(data: bytes, *, name: str, max_pixels: int, expect_size: tuple[int, int] | None = None) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB. ``name`` says which upload, in every error.

    Raises InvalidInput (not an image, corrupt, wrong size) or PayloadTooLarge (too many pixels).
    """
    import cv2

    fmt = image_format(data)
    if fmt is None:
        raise InvalidInput(f"{name}: not a PNG or JPEG image")
    size = image_size(data, fmt)
    if size is None or min(size) < 1:
        raise InvalidInput(f"{name}: corrupt {fmt.upper()} header")
    width, height = size
    if width * height > max_pixels:
        raise PayloadTooLarge(f"{name}: {width}x{height} is more than the {max_pixels} pixels allowed")
    if expect_size is not None and (width, height) != expect_size:
        raise InvalidInput(
            f"{name}: image is {width}x{height} but the session's camera is {expect_size[0]}x{expect_size[1]}"
        )
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.shape[:2] != (height, width):
        raise InvalidInput(f"{name}: corrupt {fmt.upper()} data")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise InvalidInput("JPEG encoding failed")
    return buf.tobytes()


def encode_png(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes (lossless: the VO tail frame must not lose detail)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise InvalidInput("PNG encoding failed")
    return buf.tobytes()


def check_total(size: int, limit: int, what: str) -> None:
    if size > limit:
        raise PayloadTooLarge(f"{what} is {size} bytes, more than the {limit} allowed")


class DecodedImages:
    """The last ``capacity`` keyframe images decoded, by keyframe id (least recently used out).

    A keyframe's image never changes and its id is never reused (``app.db.models``), so an
    entry can be stale only once its keyframe is deleted, and then nothing asks for it. The
    arrays are read-only: a caller that changed one would change it for the next caller.
    Relocalization's refinement reads the nearest keyframe's image on every query; a query that
    comes back to a keyframe read before skips its database read and decode, 1.2 ms (BENCHMARKS
    §11h). How often a fleet's queries come back to one keyframe was not measured.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = max(0, int(capacity))
        self._images: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, keyframe_id: int, load: Callable[[], np.ndarray]) -> np.ndarray:
        """The image of ``keyframe_id``, from ``load()`` (outside the lock) if not held."""
        key = int(keyframe_id)
        with self._lock:
            image = self._images.get(key)
            if image is not None:
                self._images.move_to_end(key)
                self.hits += 1
                return image
            self.misses += 1
        image = load()
        image.setflags(write=False)
        if self.capacity:
            with self._lock:
                self._images[key] = image
                self._images.move_to_end(key)
                while len(self._images) > self.capacity:
                    self._images.popitem(last=False)
        return image

    def __len__(self) -> int:
        with self._lock:
            return len(self._images)
