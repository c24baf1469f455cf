"""Reading a KITTI-format sequence folder on the vehicle, and uploading it as one session.

    NN/image_2/000000.png ...   the left colour camera, frame i is the i-th file in name order
    NN/times.txt                one timestamp in seconds per image
    NN/calib.txt                ``P2: 12 numbers``, the 3x4 projection matrix of image_2

Parsed here without numpy or OpenCV (the client knows only HTTP): image sizes come from the
PNG/JPEG headers. Every problem is a ``SequenceFormatError`` naming the file.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

from clients.client import MapClient
from clients.exceptions import InputError, SequenceFormatError
from clients.schemas import Camera, Map, Session, UploadSummary

__all__ = [
    "KittiSequence",
    "KittiUpload",
    "image_size",
    "read_calib_camera",
    "read_kitti_sequence",
    "read_times",
    "upload_kitti_sequence",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
# JPEG start-of-frame markers carry the size; C4 (DHT), C8 (JPG) and CC (DAC) are not frames.
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class KittiSequence:
    path: Path
    image_paths: tuple[Path, ...]
    timestamps: tuple[float, ...]
    camera: Camera

    def __len__(self) -> int:
        return len(self.image_paths)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG, read from its header."""
    try:
        with path.open("rb") as fh:
            head = fh.read(1 << 16)
    except OSError as exc:
        raise SequenceFormatError(path, f"cannot read image ({exc.strerror})") from exc
    if head.startswith(b"\x89PNG\r\n\x1a\n") and head[12:16] == b"IHDR":
        width, height = struct.unpack(">II", head[16:24])
        return width, height
    if head.startswith(b"\xff\xd8"):
        pos = 2
        while pos + 9 <= len(head):
            if head[pos] != 0xFF:
                break
            marker = head[pos + 1]
            if marker == 0xFF:  # fill byte
                pos += 1
                continue
            (length,) = struct.unpack(">H", head[pos + 2 : pos + 4])
            if marker in _JPEG_SOF:
                height, width = struct.unpack(">HH", head[pos + 5 : pos + 9])
                return width, height
            pos += 2 + length
    raise SequenceFormatError(path, "not a PNG or JPEG image (or its size is not in the first 64 KiB)")


def read_times(path: Path) -> tuple[float, ...]:
    """times.txt: one timestamp in seconds per line (blank lines ignored)."""
    if not path.is_file():
        raise SequenceFormatError(path, "timestamps file not found")
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            value = float(line.split()[0])
        except ValueError:
            raise SequenceFormatError(path, f"not a number: {line.strip()!r:.40}", line=lineno) from None
        if not math.isfinite(value):
            raise SequenceFormatError(path, f"timestamp is not finite: {line.strip()!r:.40}", line=lineno)
        out.append(value)
    return tuple(out)


def read_calib_camera(path: Path, *, width: int, height: int, key: str = "P2") -> Camera:
    """The pinhole intrinsics in calib.txt's ``key`` line (fx = P[0,0], fy = P[1,1], cx = P[0,2], cy = P[1,2])."""
    if not path.is_file():
        raise SequenceFormatError(path, "calibration file not found")
    found = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        name, sep, rest = line.partition(":")
        if not sep:
            if line.strip():
                raise SequenceFormatError(path, "expected 'NAME: 12 numbers'", line=lineno)
            continue
        found.append(name.strip())
        if name.strip() != key:
            continue
        parts = rest.split()
        if len(parts) != 12:
            raise SequenceFormatError(path, f"{key} has {len(parts)} numbers, expected 12", line=lineno)
        try:
            P = [float(p) for p in parts]
        except ValueError:
            raise SequenceFormatError(path, f"not a number in {key}", line=lineno) from None
        fx, cx, fy, cy = P[0], P[2], P[5], P[6]
        if not (fx > 0 and fy > 0 and all(math.isfinite(v) for v in (fx, fy, cx, cy))):
            raise SequenceFormatError(path, f"{key} has no valid focal length (fx={fx}, fy={fy})", line=lineno)
        return Camera(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height)
    raise SequenceFormatError(path, f"no {key} line (found {', '.join(found) or 'none'})")


def read_kitti_sequence(seq_dir: str | Path, *, camera: str = "image_2") -> KittiSequence:
    """Check and read a KITTI-format sequence folder (``ROOT/sequences/NN``)."""
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise SequenceFormatError(seq_dir, "sequence folder not found")
    image_dir = seq_dir / camera
    if not image_dir.is_dir():
        raise SequenceFormatError(image_dir, "image folder not found")
    images = tuple(sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
    if not images:
        raise SequenceFormatError(image_dir, "no PNG or JPEG images")
    times = read_times(seq_dir / "times.txt")
    if len(times) != len(images):
        raise SequenceFormatError(seq_dir / "times.txt", f"{len(times)} timestamps for {len(images)} images")
    width, height = image_size(images[0])
    cam = read_calib_camera(seq_dir / "calib.txt", width=width, height=height)
    return KittiSequence(path=seq_dir, image_paths=images, timestamps=times, camera=cam)


@dataclass(frozen=True)
class KittiUpload:
    map: Map
    session: Session
    summary: UploadSummary


def upload_kitti_sequence(
    client: MapClient,
    seq_dir: str | Path,
    *,
    map_name_or_id: str | int,
    vehicle_id: str,
    batch_size: int = 16,
    session_id: int | None = None,
    progress: bool = True,
) -> KittiUpload:
    """Upload a KITTI-format folder: the map is found (or created by name), then a new session
    is created, or ``session_id``'s is resumed at its ``next_index``."""
    sequence = read_kitti_sequence(seq_dir)
    the_map = client.resolve_map(map_name_or_id, create=True)
    if session_id is None:
        session = client.create_session(the_map.id, vehicle_id=vehicle_id, camera=sequence.camera)
    else:
        session = client.get_session(session_id)
        if session.map_id != the_map.id:
            raise InputError(f"session {session_id} belongs to map {session.map_id}, not to map {the_map.id}")
    summary = client.upload_sequence(
        session,
        sequence.image_paths,
        batch_size=batch_size,
        timestamps=sequence.timestamps,
        progress=progress,
    )
    return KittiUpload(map=the_map, session=session, summary=summary)
