"""Factories of the client tests: small distinct PNG images, and a KITTI-format sequence folder."""

from __future__ import annotations

from pathlib import Path


def png_bytes(seed: int, width: int = 32, height: int = 24) -> bytes:
    import cv2
    import numpy as np

    image = np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


P2 = "P2: 7.0e+02 0 1.6e+01 4.4e+01 0 7.1e+02 1.2e+01 2.1e-01 0 0 1 2.7e-03"


def write_kitti_sequence(
    root: Path, sequence: str = "00", *, frames: int = 6, width: int = 32, height: int = 24
) -> Path:
    seq = root / "sequences" / sequence
    (seq / "image_2").mkdir(parents=True)
    for i in range(frames):
        (seq / "image_2" / f"{i:06d}.png").write_bytes(png_bytes(100 + i, width, height))
    (seq / "times.txt").write_text("".join(f"{0.1036 * i:.6e}\n" for i in range(frames)))
    zeros = " ".join(["0"] * 12)
    (seq / "calib.txt").write_text(f"P0: {zeros}\nP1: {zeros}\n{P2}\nP3: {zeros}\nTr: {zeros}\n")
    return seq
