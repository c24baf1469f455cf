"""``atdn synth``: render a drive into the KITTI odometry layout.

    OUT/sequences/<seq>/image_2/000000.png ...   PNG RGB frames
    OUT/sequences/<seq>/calib.txt                 KITTI-00 intrinsics scaled to the image size
    OUT/sequences/<seq>/times.txt                 i * 0.1 s (10 Hz)
    OUT/poses/<seq>.txt                           the cameras, one 3x4 T_world_camera per line

A condition (``conditions.CONDITIONS``: time of day, weather, season, traffic) renders the same
world along the same route under other circumstances; a camera rig (``conditions.CameraRig``)
drives it in another lane or from another vehicle. The pose file and calib.txt then hold the
pose and intrinsics of the camera that took each image.

The world is built once in the parent process; ``workers`` forked processes render chunks of
frames from it. Every file is written under a temporary name and renamed, and the pose file
is written last (and removed first), so a failed run never looks like a complete sequence.
"""

from __future__ import annotations

import multiprocessing
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from models.data.kitti import KITTI_00_INTRINSICS, read_kitti_poses, write_calib, write_kitti_poses, write_times
from models.data.synth.conditions import CameraRig, Condition, get_condition
from models.data.synth.ground import CAMERA_HEIGHT_M, GroundField
from models.data.synth.photometric import PhotometricModel
from models.data.synth.render import Renderer
from models.data.synth.routes import FRAME_DT_S, make_procedural_drive
from models.data.synth.world import World
from models.data.vibration import add_vibration
from models.errors import ConfigError

DEFAULT_FRAMES = 600
PNG_COMPRESSION = 1  # zlib level 1: most of the size saving of higher levels at a fraction of the time


@dataclass(frozen=True)
class RenderJob:
    """What the render workers need: the renderer (with its world), the poses, where to write."""

    renderer: Renderer
    poses: np.ndarray
    image_dir: Path
    photometric: PhotometricModel | None


# Set in the parent before forking: the workers inherit the built world instead of pickling it.
_JOB: RenderJob | None = None


def route_poses(route: Path | None, frames: int | None, seed: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """The poses to drive and the side streets around them: the first ``frames`` of a KITTI pose
    file (no side streets known), or a procedural drive."""
    if frames is not None and frames < 1:
        raise ConfigError(f"frames must be at least 1, got {frames}")
    if route is None:
        return make_procedural_drive(seed, DEFAULT_FRAMES if frames is None else frames)
    poses = read_kitti_poses(route)
    if frames is not None and frames > len(poses):
        raise ConfigError(f"frames={frames} is more than the {len(poses)} poses in {route}")
    return (poses if frames is None else poses[:frames]), []


def generate_sequence(
    out: Path,
    sequence: str = "00",
    *,
    route: Path | None = None,
    frames: int | None = None,
    width: int = 416,
    height: int = 128,
    seed: int = 0,
    photometric: bool = False,
    photo_seed: int | None = None,
    workers: int = 2,
    progress: bool = True,
    vibration: bool = False,
    condition: str | Condition = "base",
    lateral_offset_m: float = 0.0,
    camera_yaw_deg: float = 0.0,
    camera_pitch_deg: float = 0.0,
    mount_height_m: float = CAMERA_HEIGHT_M,
    fov_deg: float | None = None,
) -> Path:
    """Render a drive into out/sequences/<sequence>/{image_2/000000.png..., calib.txt, times.txt} and
    out/poses/<sequence>.txt; returns the sequence folder.

    ``route=None`` drives a procedural route from ``seed`` (``frames`` poses, default 600);
    otherwise the poses of that KITTI pose file (its first ``frames``, or all), exactly, except
    where its passes disagree in height: there the camera rides on the road (:func:`ride_on_ground`).
    ``seed`` fixes the world (buildings, textures, colours, procedural route); ``photo_seed``
    (default: ``seed``) fixes only the exposure and noise of ``photometric``. ``vibration``
    shakes a procedural route's camera the way KITTI's does (``models.data.vibration``); a
    given route is driven as it is.

    ``condition`` (a name of ``CONDITIONS`` or a ``Condition``) renders the same world under
    another light, weather, season or traffic. ``lateral_offset_m`` (to the right),
    ``camera_yaw_deg`` (right), ``camera_pitch_deg`` (up), ``mount_height_m`` (above the road)
    and ``fov_deg`` (horizontal) place the camera as ``CameraRig`` says; the route itself, and
    so the world, stay as they are.
    """
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", sequence) or sequence in (".", ".."):
        raise ConfigError(f"sequence name {sequence!r} must be a plain folder name such as 00")
    renderer, poses = drive_renderer(
        route=route,
        frames=frames,
        width=width,
        height=height,
        seed=seed,
        vibration=vibration,
        condition=condition,
        lateral_offset_m=lateral_offset_m,
        camera_yaw_deg=camera_yaw_deg,
        camera_pitch_deg=camera_pitch_deg,
        mount_height_m=mount_height_m,
        fov_deg=fov_deg,
    )
    intr = renderer.intr
    photo = (
        PhotometricModel.for_sequence(seed if photo_seed is None else photo_seed, len(poses)) if photometric else None
    )

    out = Path(out)
    seq_dir = out / "sequences" / sequence
    image_dir = seq_dir / "image_2"
    image_dir.mkdir(parents=True, exist_ok=True)
    pose_file = out / "poses" / f"{sequence}.txt"
    pose_file.unlink(missing_ok=True)
    _remove_stale_frames(image_dir, len(poses))

    job = RenderJob(renderer=renderer, poses=poses, image_dir=image_dir, photometric=photo)
    render_frames(job, workers=workers, progress=progress, desc=f"synth {sequence}")

    write_calib(seq_dir / "calib.txt", intr)
    write_times(seq_dir / "times.txt", np.arange(len(poses)) * FRAME_DT_S)
    write_kitti_poses(pose_file, poses)
    return seq_dir


def drive_renderer(
    *,
    route: Path | None = None,
    frames: int | None = None,
    width: int = 416,
    height: int = 128,
    seed: int = 0,
    vibration: bool = False,
    condition: str | Condition = "base",
    lateral_offset_m: float = 0.0,
    camera_yaw_deg: float = 0.0,
    camera_pitch_deg: float = 0.0,
    mount_height_m: float = CAMERA_HEIGHT_M,
    fov_deg: float | None = None,
) -> tuple[Renderer, np.ndarray]:
    """The renderer of the drive :func:`generate_sequence` renders with the same arguments, and
    its camera poses (N, 4, 4), frame ``i`` at ``i * FRAME_DT_S`` seconds: for a frame's other
    truths (its depth, its moving objects) without writing the drive."""
    if width < 1 or height < 1:
        raise ConfigError(f"image size must be positive, got {width}x{height}")
    cond = get_condition(condition) if isinstance(condition, str) else condition
    rig = CameraRig(
        lateral_offset_m=lateral_offset_m,
        yaw_deg=camera_yaw_deg,
        pitch_deg=camera_pitch_deg,
        height_m=mount_height_m,
        fov_deg=fov_deg,
    )
    poses, streets = route_poses(route, frames, seed)
    if vibration and route is None:
        poses = add_vibration(poses, seed)
    intr = rig.intrinsics(KITTI_00_INTRINSICS.scaled(width, height))
    world = World.build(poses, seed, streets=streets, condition=cond, camera_xz=rig.camera_xz(poses))
    if route is not None:
        poses = ride_on_ground(poses, world)
    poses = rig.apply(poses, world)
    return Renderer(world, intr, rig=rig), poses


def ride_on_ground(
    poses: np.ndarray, world: World | GroundField, free_m: float = 0.01, blend_m: float = 0.02
) -> np.ndarray:
    """The poses with each camera moved vertically to ride ``CAMERA_HEIGHT_M`` above the world's road.

    A camera on a car keeps its height above the road. Real ground truth breaks that where it
    revisits a street: KITTI-00's passes disagree in height by up to 0.8 m, and no one road lies
    under both (``ground._revisit_conflict``), so rendered as given the camera would ride 1.0 to
    2.5 m above the road there, and every monocular scale cue (the net's, the road plane's) would
    see a scene scaled by that much. Where the world meets the route within ``free_m`` the pose
    is kept exactly; past that the vertical offset is taken over, blended in over ``blend_m``.
    The pose file records the poses rendered, so the ground truth is what the images show.
    """
    c = poses[:, :3, 3]
    delta = world.ground_y(c[:, 0], c[:, 2]) - CAMERA_HEIGHT_M - c[:, 1]
    weight = np.clip((np.abs(delta) - free_m) / blend_m, 0.0, 1.0)
    out = poses.copy()
    out[:, 1, 3] += weight * delta
    return out


def _remove_stale_frames(image_dir: Path, frames: int) -> None:
    """Drop frames of an earlier, longer run (and temporary files) so the folder holds exactly ``frames``."""
    for p in image_dir.iterdir():
        m = re.fullmatch(r"(\d{6})\.png", p.name)
        if (m and int(m.group(1)) >= frames) or p.name.endswith(".tmp"):
            p.unlink()


def render_frames(job: RenderJob, *, workers: int = 2, progress: bool = True, desc: str = "synth") -> None:
    """Render and write every frame of ``job``, in ``workers`` forked processes when more than one."""
    from tqdm import tqdm

    n = len(job.poses)
    with tqdm(total=n, desc=desc, unit="frame", disable=not progress) as bar:
        if workers == 1 or n < 4:
            for i in range(n):
                _write_frame(job, i)
                bar.update(1)
            return
        global _JOB
        _JOB = job
        # One process per core already, so OpenCV's own threads would only contend; and its
        # thread pool must be off *before* the fork: a child that inherits a pool whose threads
        # it does not have deadlocks on its first parallel call.
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            chunk = max(1, min(25, -(-n // (4 * workers))))
            ranges = [(a, min(a + chunk, n)) for a in range(0, n, chunk)]
            ctx = multiprocessing.get_context("fork")
            with ctx.Pool(workers) as pool:
                for done in pool.imap_unordered(_render_range, ranges):
                    bar.update(done)
        finally:
            _JOB = None
            cv2.setNumThreads(threads)


def _render_range(bounds: tuple[int, int]) -> int:
    assert _JOB is not None, "worker started without a job"
    for i in range(*bounds):
        _write_frame(_JOB, i)
    return bounds[1] - bounds[0]


def _write_frame(job: RenderJob, i: int) -> None:
    result = job.renderer.render(job.poses[i], time_s=i * FRAME_DT_S)
    image = job.photometric.apply(result.radiance, i) if job.photometric is not None else result.image
    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    )
    if not ok:
        raise RuntimeError(f"PNG encoding failed for frame {i}")
    path = job.image_dir / f"{i:06d}.png"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)
