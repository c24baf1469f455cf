"""Accuracy floors of the bundled weights (models/weights) on a short held-out clip.

The clip is the start of the KITTI-00 route, rendered with the held-out world seed: no frame
of it was trained on. The floors sit well below what the weights measured on it (figures in
the comments, from ``python -m bench.vo_accuracy`` on the whole route and this clip), so they
catch a broken model or pipeline, not noise. This is an accuracy check, not a timing.
"""

from pathlib import Path

import numpy as np
import pytest

from models.data.kitti import KittiSequence, load_image, read_kitti_poses, write_kitti_poses
from models.data.synth.generate import generate_sequence
from models.geometry import trajectory_from_relative
from models.keyframes import select_keyframes
from models.mapper import embed_images, load_mapper
from models.metrics import segment_errors
from models.reloc import BruteForceIndex
from models.road import UnderCar
from models.speed import SpeedSmoother, SpeedTrack
from models.train.default_weights import HELDOUT_WORLD_SEED
from models.vo import VisualOdometry
from tests.utils.paths import require_kitti00
from tests.utils.service import weights_dir

CLIP = 260  # frames: about 200 m of the route


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> tuple[KittiSequence, np.ndarray]:
    root = require_kitti00()
    out = tmp_path_factory.mktemp("heldout")
    route = out / "route.txt"
    write_kitti_poses(route, read_kitti_poses(root / "KITTI_00_gt.txt")[:CLIP])
    generate_sequence(out, "00", route=route, seed=HELDOUT_WORLD_SEED, photometric=True, workers=2, progress=False)
    seq = KittiSequence.open(out, "00")
    return seq, np.stack([load_image(p) for p in seq.image_paths])


def _errors(gt: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    seg = segment_errors(gt, est, lengths_m=(50.0, 100.0))
    return float(np.mean(seg.t_err) * 100), float(np.degrees(np.mean(seg.r_err_rad)))


# measured on this clip (50 and 100 m segments): net 18.7 %, 0.065 deg/m; geometric 1.26 %, 0.0045 deg/m
# (23 December: the warp pass, the road under the car and the settled road plane)
@pytest.mark.parametrize(("mode", "t_max", "r_max"), [("net", 25.0, 0.1), ("geometric", 10.0, 0.05)])
def test_vo_accuracy_floor(clip, mode: str, t_max: float, r_max: float) -> None:
    seq, images = clip
    vo = VisualOdometry.from_checkpoint(Path(weights_dir()) / "vo.pt", mode=mode)  # type: ignore[arg-type]
    traj = vo.run(images, seq.intrinsics, times=seq.times)
    t_err, r_err = _errors(seq.require_poses(), traj)
    print(f"{mode}: t_err {t_err:.2f} %, r_err {r_err:.4f} deg/m")
    assert t_err < t_max, (t_err, r_err)
    assert r_err < r_max, (t_err, r_err)


def test_smoothed_scale_beats_each_pairs_own_on_the_clip(clip) -> None:
    """Geometric VO along the drive (models.speed) against the same VO pair by pair, judged by the
    true step lengths; the clip goes through in batches of 32 with its timestamps, as the service
    sends it."""
    seq, images = clip
    gt = seq.require_poses()
    true = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    errors = {}
    for label, smoother in (("smoothed", SpeedSmoother()), ("per pair", None)):
        vo = VisualOdometry.from_checkpoint(Path(weights_dir()) / "vo.pt", mode="geometric", smoother=smoother)
        traj = vo.run(images, seq.intrinsics, times=seq.times)
        steps = np.linalg.norm(np.diff(traj[:, :3, 3], axis=0), axis=1)
        errors[label] = float(np.median(np.abs(np.log(steps / true))))
    print(f"median step-length error: {errors}")
    assert errors["smoothed"] < 0.8 * errors["per pair"], errors


def test_the_road_under_the_car_measures_steps_better_than_the_plane_ahead(clip) -> None:
    """Geometric VO with each step measured again on the road under the car (models.road)
    against the same VO with the road plane ahead only, both smoothed, judged by the true step
    lengths; batches of 32 with timestamps, as the service sends them."""
    seq, images = clip
    gt = seq.require_poses()
    true = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    errors = {}
    for label, under_car in (("under the car", UnderCar()), ("plane ahead", None)):
        vo = VisualOdometry.from_checkpoint(Path(weights_dir()) / "vo.pt", mode="geometric", under_car=under_car)
        traj = vo.run(images, seq.intrinsics, times=seq.times)
        steps = np.linalg.norm(np.diff(traj[:, :3, 3], axis=0), axis=1)
        errors[label] = float(np.median(np.abs(np.log(steps / true))))
    print(f"median step-length error: {errors}")
    assert errors["under the car"] < 0.8 * errors["plane ahead"], errors


def test_the_warp_pass_makes_the_rotations_steadier_on_the_clip(clip) -> None:
    """Geometric VO with its epipolar fit on warp-refined flow (models.flow.warp_refine) against
    the plain flow, judged per step by the true rotation. Measured on this clip: spread 16.3 ->
    13.3 mdeg, r_err 0.0058 -> 0.0045 deg/m."""
    from models.geometry import so3_log

    seq, images = clip
    gt = seq.require_poses()
    true_rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    spread, r_errs = {}, {}
    for warp in (False, True):
        vo = VisualOdometry.from_checkpoint(Path(weights_dir()) / "vo.pt", mode="geometric", warp_refine=warp)
        traj = vo.run(images, seq.intrinsics, times=seq.times)
        rel = np.linalg.inv(traj[:-1]) @ traj[1:]
        err = np.array([so3_log(g[:3, :3].T @ r[:3, :3]) for r, g in zip(rel, true_rel, strict=True)])
        spread[warp] = float(np.sqrt(np.sum(np.var(err, axis=0))))
        r_errs[warp] = _errors(gt, traj)[1]
    print(f"rotation spread (rad): {spread}, r_err: {r_errs}")
    assert spread[True] < 0.9 * spread[False], spread
    assert r_errs[True] < r_errs[False], r_errs


def test_a_drive_resumed_from_its_stored_track_continues_exactly(clip) -> None:
    """The service keeps a drive's track (speeds and road memory) as bytes between batches and
    across restarts: resuming from the bytes must give the poses of one uninterrupted run."""
    seq, images = clip
    n = 100
    times = np.asarray(seq.times, dtype=np.float64)[:n]
    vo = VisualOdometry.from_checkpoint(Path(weights_dir()) / "vo.pt", mode="geometric")
    whole = vo.run(images[:n], seq.intrinsics, batch=16, times=times)
    rel, track = [], None
    for s in range(0, n - 1, 16):
        e = min(n - 1, s + 16)
        r, track = vo.estimate_drive(images[s:e], images[s + 1 : e + 1], seq.intrinsics, times[s : e + 1], track)
        assert len(track.road) > 0
        track = SpeedTrack.from_bytes(track.to_bytes())
        rel.append(r)
    np.testing.assert_allclose(trajectory_from_relative(np.concatenate(rel)), whole, atol=1e-6)


def test_mapper_recognises_places_floor(clip) -> None:
    """Measured: recall@1 within 5 m of 1.0 on this clip."""
    seq, images = clip
    poses = seq.require_poses()
    encoder = load_mapper(Path(weights_dir()) / "mapper.pt")
    emb = embed_images(encoder, images)
    kf = select_keyframes(poses)
    queries = np.setdiff1d(np.arange(len(poses)), kf)
    _, ids = BruteForceIndex(emb[kf]).search(emb[queries], 1)
    hit = np.linalg.norm(poses[kf[ids[:, 0]], :3, 3] - poses[queries, :3, 3], axis=1) <= 5.0
    print(f"mapper recall@1 within 5 m: {hit.mean():.3f}")
    assert hit.mean() > 0.8, hit.mean()


def test_mapper_recognises_places_in_winter_floor(clip, tmp_path) -> None:
    """The same clip rendered in winter (bare trees, snow at the roadside), matched against the
    base clip's keyframes. Measured on this clip: 0.915 for the cross-condition mapper, 0.362 for
    the one trained on one condition (on the whole route: 0.774 and 0.145, BENCHMARKS §12)."""
    seq, images = clip
    poses = seq.require_poses()
    route = tmp_path / "route.txt"
    write_kitti_poses(route, poses)
    generate_sequence(
        tmp_path,
        "winter",
        route=route,
        seed=HELDOUT_WORLD_SEED,
        photometric=True,
        photo_seed=3001,
        condition="winter",
        workers=2,
        progress=False,
    )
    winter = KittiSequence.open(tmp_path, "winter")
    winter_images = np.stack([load_image(p) for p in winter.image_paths])
    encoder = load_mapper(Path(weights_dir()) / "mapper.pt")
    kf = select_keyframes(poses)
    _, ids = BruteForceIndex(embed_images(encoder, images[kf])).search(embed_images(encoder, winter_images), 1)
    hit = np.linalg.norm(poses[kf[ids[:, 0]], :3, 3] - winter.require_poses()[:, :3, 3], axis=1) <= 5.0
    print(f"mapper recall@1 within 5 m in winter: {hit.mean():.3f}")
    assert hit.mean() > 0.75, hit.mean()


def test_on_another_vehicles_camera_the_nets_speeds_are_scaled_to_the_road(tmp_path: Path) -> None:
    """The net learned its speeds from KITTI's camera; on another vehicle's (95 degrees wide,
    1.95 m up, turned 4 and pitched -3 degrees) it reads about twice the true length, and the
    road at that prior is found on few pairs, so the net's length stood everywhere and the
    drive came out twice as long. Scaled to the road's lengths measured with no prior
    (``VisualOdometry._net_gain``), the steps come out right. Measured on frames 600-999 of the
    held-out route: the median step 2.09 -> 1.005 times the truth, t_err 78.5 -> 1.14 %."""
    root = require_kitti00()
    route = tmp_path / "route.txt"
    write_kitti_poses(route, read_kitti_poses(root / "KITTI_00_gt.txt")[600:700])
    generate_sequence(
        tmp_path,
        "00",
        route=route,
        seed=HELDOUT_WORLD_SEED,
        photometric=True,
        workers=2,
        progress=False,
        camera_yaw_deg=4.0,
        camera_pitch_deg=-3.0,
        mount_height_m=1.95,
        fov_deg=95.0,
    )
    seq = KittiSequence.open(tmp_path, "00")
    images = np.stack([load_image(p) for p in seq.image_paths])
    gt = seq.require_poses()
    true = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    times = np.asarray(seq.times, dtype=np.float64)
    ratio, calibrated, gains = {}, {}, {}
    for calibrate in (False, True):
        vo = VisualOdometry.from_checkpoint(
            Path(weights_dir()) / "vo.pt", mode="geometric", camera_height_m=1.95, calibrate_speed=calibrate
        )
        steps, track, kept = [], None, []
        for s in range(0, len(images) - 1, 32):  # as the service sends it, the track kept as bytes between
            e = min(len(images) - 1, s + 32)
            rel, track = vo.estimate_drive(images[s:e], images[s + 1 : e + 1], seq.intrinsics, times[s : e + 1], track)
            track = SpeedTrack.from_bytes(track.to_bytes())
            steps.append(np.linalg.norm(rel[:, :3, 3], axis=1))
            kept.append(track.net_gain)
        ratio[calibrate] = float(np.median(np.concatenate(steps) / true))
        calibrated[calibrate], gains[calibrate] = vo.stats.calibrated, kept
    print(f"median step / truth: {ratio}, batches calibrated: {calibrated}, gains kept: {gains}")
    assert ratio[False] > 1.5, "the premise: the bundled net is far off this camera's speeds"
    assert abs(ratio[True] - 1.0) < 0.08, ratio
    assert gains[False] == [None] * 4 and calibrated[False] == 0
    # the first batch finds the gain; the drive keeps it, and the later batches start from it
    assert all(g is not None and 0.35 < g < 0.75 for g in gains[True]), gains
    assert 1 <= calibrated[True] < 4, calibrated
