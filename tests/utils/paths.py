"""Where the shared data lives: ../shared beside the repository root, read at run time."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED = REPO_ROOT.parent / "shared"
KITTI00 = SHARED / "data" / "kitti00"


def require_kitti00() -> Path:
    """The KITTI-00 folder, or a visible skip when this checkout has no ../shared/data."""
    if not (KITTI00 / "KITTI_00_gt.txt").is_file():
        pytest.skip(f"shared KITTI-00 data not found at {KITTI00}")
    return KITTI00
