"""Tiny synthetic drives for tests: the real renderer, at small sizes."""

from __future__ import annotations

from pathlib import Path

from models.data.synth.generate import generate_sequence


def tiny_drive(root: Path, sequence: str, *, seed: int, frames: int, width: int = 128, height: int = 64) -> Path:
    """Render a short procedural drive into ``root`` (KITTI layout); returns the sequence folder."""
    return generate_sequence(
        root,
        sequence,
        frames=frames,
        width=width,
        height=height,
        seed=seed,
        photometric=True,
        workers=1,
        progress=False,
    )
