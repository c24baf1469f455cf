"""How a camera is turned on its car, read from the drive it tracks.

A car moves along its own forward axis: on a road, sideslip is a fraction of a degree. So the
direction of a camera's motion between consecutive frames, as the camera sees it, is its car's
straight ahead, whatever way the camera is turned. The median of that direction over a drive's
pairs tells the camera's yaw and pitch on its car; roll turns about that very axis and is not
told.

On a curve the chord between two frames points half-way between their headings, so each
pair's direction is turned back by half its rotation (:func:`heading_of_motion`).

The encoder's training drives are rendered with a camera that looks exactly along its motion
(the procedural routes of ``models.data.synth``), so a camera is turned back to look along its
car's motion (:func:`mount_from_heading`). KITTI's own camera is not: it sees its motion 1°
above its optical axis, a camera pitched 1° down on its car.

The estimate is only as good as the stretch of road it is taken over. On KITTI-00's true poses,
320 frames at a time, the median direction wanders by ±0.4° in yaw and 0.66-1.18° in pitch
(the car's pitch under braking, the road's camber and grade), against 0.05° / 1.02° over the
whole route (BENCHMARKS §12h).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.errors import ShapeError
from models.views import MAX_MOUNT_TURN_DEG

# pairs that turn more than this are left out: the half-turn correction is first order
MAX_PAIR_TURN_DEG = 1.0
# pairs that move less than this (the car stopped or crawling) have no direction to tell
MIN_PAIR_STEP_M = 0.2


@dataclass(frozen=True)
class Heading:
    """The median direction of a drive's motion in its camera's frame, in degrees, and how many
    pairs it is the median of."""

    yaw_deg: float
    pitch_deg: float
    pairs: int


def heading_of_motion(
    poses: np.ndarray, *, max_turn_deg: float = MAX_PAIR_TURN_DEG, min_step_m: float = MIN_PAIR_STEP_M
) -> Heading | None:
    """The median direction (yaw right, pitch up) in which a camera moves between consecutive
    frames, in the camera's frame (x right, y down, z ahead); None where no pair qualifies.

    Shape: ``poses`` (N, 4, 4) or (N, 3, 4), camera-to-world, consecutive frames of one drive.
    Each pair's translation is turned back by half its rotation, which puts a curve's chord on
    the car's heading; pairs turning more than ``max_turn_deg``, moving less than
    ``min_step_m``, or moving backwards (more than 90° off the optical axis: a car reversing)
    are left out.
    """
    from scipy.spatial.transform import Rotation

    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] not in ((4, 4), (3, 4)):
        raise ShapeError(f"heading_of_motion: expected poses of shape (N, 4, 4) or (N, 3, 4), got {p.shape}")
    if len(p) < 2:
        return None
    r, t = p[:, :3, :3], p[:, :3, 3]
    # each pair's motion in its first frame's camera: R_a^T (t_b - t_a), R_a^T R_b
    step = np.einsum("nji,nj->ni", r[:-1], t[1:] - t[:-1])
    turn = Rotation.from_matrix(np.einsum("nji,njk->nik", r[:-1], r[1:])).as_rotvec()
    length = np.linalg.norm(step, axis=1)
    keep = (length >= min_step_m) & (np.degrees(np.linalg.norm(turn, axis=1)) <= max_turn_deg) & (step[:, 2] > 0)
    if not keep.any():
        return None
    # the chord of a curve points along the heading half-way through it
    d = Rotation.from_rotvec(-turn[keep] / 2).apply(step[keep] / length[keep, None])
    yaw = np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    pitch = np.degrees(np.arctan2(-d[:, 1], np.hypot(d[:, 0], d[:, 2])))
    return Heading(float(np.median(yaw)), float(np.median(pitch)), int(keep.sum()))


def mount_from_heading(heading: Heading | tuple[float, float]) -> tuple[float, float]:
    """The (yaw, pitch) in degrees of ``models.views.mount_rotation`` of a camera whose motion
    points along ``heading`` (yaw right, pitch up, in its own frame): the turn that
    ``mount_rotation(yaw, pitch) @ d`` puts on the car's straight ahead (0, 0, 1), for d the
    heading's unit direction; clipped to ±MAX_MOUNT_TURN_DEG.

    The pitch about x first takes out d's down component, then the yaw about y its right one.
    """
    hy, hp = (heading.yaw_deg, heading.pitch_deg) if isinstance(heading, Heading) else heading
    y, p = np.radians(hy), np.radians(hp)
    d = np.array([np.sin(y) * np.cos(p), -np.sin(p), np.cos(y) * np.cos(p)])
    # Rx(pitch) d has y component d_y cos(pitch) - d_z sin(pitch): zero where tan(pitch) = d_y / d_z
    pitch = np.arctan2(d[1], d[2])
    ahead = np.sin(pitch) * d[1] + np.cos(pitch) * d[2]
    # Ry(yaw) adds yaw to the angle atan2(x, z); the straight ahead's is 0
    yaw = -np.arctan2(d[0], ahead)
    lim = MAX_MOUNT_TURN_DEG
    return float(np.clip(np.degrees(yaw), -lim, lim)), float(np.clip(np.degrees(pitch), -lim, lim))
