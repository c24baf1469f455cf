"""Reading a KITTI-format folder on the vehicle side: what is parsed, and what is refused."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from clients import Camera, SequenceFormatError
from clients.kitti import image_size, read_kitti_sequence
from tests.clients.factories import write_kitti_sequence


def test_reads_images_times_and_p2_intrinsics(tmp_path):
    seq = write_kitti_sequence(tmp_path, frames=5, width=40, height=30)
    (seq / "image_2" / "notes.txt").write_text("ignored")
    s = read_kitti_sequence(seq)
    assert [p.name for p in s.image_paths] == [f"{i:06d}.png" for i in range(5)]
    assert s.timestamps[3] == pytest.approx(0.3108)
    assert s.camera == Camera(fx=700.0, fy=710.0, cx=16.0, cy=12.0, width=40, height=30)


@pytest.mark.parametrize(("ext", "params"), [(".png", []), (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90])])
def test_image_size_from_headers(tmp_path, ext, params):
    image = np.zeros((37, 53, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(ext, image, params)
    assert ok
    path = tmp_path / f"x{ext}"
    path.write_bytes(buf.tobytes())
    assert image_size(path) == (53, 37)
    path.write_bytes(b"GIF89a....")
    with pytest.raises(SequenceFormatError, match="not a PNG or JPEG"):
        image_size(path)


def _break(seq, what):
    if what == "folder":
        return seq.parent / "99", "sequence folder not found"
    if what == "image_2":
        for p in (seq / "image_2").iterdir():
            p.unlink()
        (seq / "image_2").rmdir()
        return seq / "image_2", "image folder not found"
    if what == "empty":
        for p in (seq / "image_2").iterdir():
            p.unlink()
        return seq / "image_2", "no PNG or JPEG images"
    if what == "times":
        (seq / "times.txt").unlink()
        return seq / "times.txt", "timestamps file not found"
    if what == "times_count":
        (seq / "times.txt").write_text("0.0\n0.1\n")
        return seq / "times.txt", "2 timestamps for 4 images"
    if what == "times_nan":
        (seq / "times.txt").write_text("0.0\nabc\n0.2\n0.3\n")
        return seq / "times.txt:2", "not a number: 'abc'"
    if what == "calib":
        (seq / "calib.txt").unlink()
        return seq / "calib.txt", "calibration file not found"
    if what == "no_p2":
        (seq / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\n")
        return seq / "calib.txt", "no P2 line (found P0)"
    if what == "p2_short":
        (seq / "calib.txt").write_text("P0: 1\nP2: " + " ".join(["1"] * 11) + "\n")
        return seq / "calib.txt:2", "P2 has 11 numbers, expected 12"
    if what == "p2_text":
        (seq / "calib.txt").write_text("P2: " + " ".join(["x"] * 12) + "\n")
        return seq / "calib.txt:1", "not a number in P2"
    if what == "garbage":
        (seq / "calib.txt").write_text("hello world\n")
        return seq / "calib.txt:1", "expected 'NAME: 12 numbers'"
    raise AssertionError(what)


@pytest.mark.parametrize(
    "what",
    [
        "folder",
        "image_2",
        "empty",
        "times",
        "times_count",
        "times_nan",
        "calib",
        "no_p2",
        "p2_short",
        "p2_text",
        "garbage",
    ],
)
def test_problems_name_the_file(tmp_path, what):
    seq = write_kitti_sequence(tmp_path, frames=4)
    path, problem = _break(seq, what)
    with pytest.raises(SequenceFormatError) as info:
        read_kitti_sequence(seq if what != "folder" else path)
    assert str(info.value) == f"{path}: {problem}"
