from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from models import geometry as G
from models.data.kitti import (
    KITTI_00_INTRINSICS,
    FramePairDataset,
    KittiSequence,
    frame_pairs,
    intrinsics_from_calib,
    read_calib,
    read_kitti_poses,
    read_tum_trajectory,
    write_calib,
    write_kitti_poses,
    write_times,
    write_tum_trajectory,
)
from models.errors import DataFormatError
from tests.utils.paths import require_kitti00


def random_trajectory(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rel = np.stack([G.make_pose(G.so3_exp(rng.normal(size=3) * 0.02), [0.0, 0.0, 1.0]) for _ in range(n - 1)])
    return G.trajectory_from_relative(rel)


def make_sequence(root: Path, seq: str = "03", n: int = 6, size=(64, 24)) -> np.ndarray:
    seq_dir = root / "sequences" / seq
    (seq_dir / "image_2").mkdir(parents=True)
    rng = np.random.default_rng(1)
    for i in range(n):
        cv2.imwrite(str(seq_dir / "image_2" / f"{i:06d}.png"), rng.integers(0, 255, (size[1], size[0], 3), np.uint8))
    write_calib(seq_dir / "calib.txt", KITTI_00_INTRINSICS.scaled(*size))
    write_times(seq_dir / "times.txt", np.arange(n) * 0.1)
    poses = random_trajectory(n)
    write_kitti_poses(root / "poses" / f"{seq}.txt", poses)
    return poses


def test_pose_file_round_trip(tmp_path):
    poses = random_trajectory(20)
    path = write_kitti_poses(tmp_path / "p.txt", poses)
    assert len(path.read_text().splitlines()) == 20
    assert all(len(line.split()) == 12 for line in path.read_text().splitlines())
    np.testing.assert_allclose(read_kitti_poses(path), poses, atol=1e-8)


def test_pose_file_wrong_columns_names_file_and_line(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataFormatError, match=r"bad\.txt:2: expected 12 numbers, found 11"):
        read_kitti_poses(path)


def test_pose_file_not_a_number(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 x\n")
    with pytest.raises(DataFormatError, match=r"bad\.txt:1: not a number"):
        read_kitti_poses(path)


def test_tum_round_trip(tmp_path):
    poses = random_trajectory(15, seed=4)
    stamps = np.arange(15) * 0.1 + 1000.0
    path = write_tum_trajectory(tmp_path / "t.tum", stamps, poses)
    first = path.read_text().splitlines()[0].split()
    assert len(first) == 8
    ts, back = read_tum_trajectory(path)
    np.testing.assert_allclose(ts, stamps, atol=1e-6)
    np.testing.assert_allclose(back, poses, atol=1e-7)


def test_calib_written_like_kitti(tmp_path):
    intr = KITTI_00_INTRINSICS.scaled(416, 128)
    path = write_calib(tmp_path / "calib.txt", intr)
    calib = read_calib(path)
    assert set(calib) == {"P0", "P1", "P2", "P3", "Tr"}
    # P1 carries the stereo baseline as -fx * b in its 4th column, like KITTI
    assert calib["P1"][0, 3] == pytest.approx(-intr.fx * 0.5371)
    back = intrinsics_from_calib(path, 416, 128)
    assert back.fx == pytest.approx(intr.fx)
    assert (back.cx, back.cy) == pytest.approx((intr.cx, intr.cy))


def test_intrinsics_scaling_keeps_the_principal_ray():
    intr = KITTI_00_INTRINSICS.scaled(416, 128)
    assert intr.fx == pytest.approx(718.856 * 416 / 1241)
    # the pixel centre convention: pixel (cx, cy) maps to the same normalised ray
    assert (intr.cx + 0.5) / 416 == pytest.approx((607.1928 + 0.5) / 1241)


def test_sequence_reader(tmp_path):
    poses = make_sequence(tmp_path)
    seq = KittiSequence.open(tmp_path, "03")
    assert len(seq) == 6
    assert seq.intrinsics.width == 64 and seq.intrinsics.height == 24
    assert seq.intrinsics.fx == pytest.approx(KITTI_00_INTRINSICS.scaled(64, 24).fx)
    np.testing.assert_allclose(seq.require_poses(), poses, atol=1e-8)


def test_missing_sequence_folder(tmp_path):
    with pytest.raises(DataFormatError, match=r"sequences/07: sequence folder not found"):
        KittiSequence.open(tmp_path, "07")


def test_image_count_differs_from_poses(tmp_path):
    make_sequence(tmp_path)
    pose_file = tmp_path / "poses" / "03.txt"
    pose_file.write_text("\n".join(pose_file.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(DataFormatError, match=r"03\.txt: 5 poses for 6 images"):
        KittiSequence.open(tmp_path, "03")


def test_times_count_differs_from_images(tmp_path):
    make_sequence(tmp_path)
    write_times(tmp_path / "sequences" / "03" / "times.txt", [0.0, 0.1])
    with pytest.raises(DataFormatError, match=r"times\.txt: 2 timestamps for 6 images"):
        KittiSequence.open(tmp_path, "03")


def test_sequence_without_poses_reads(tmp_path):
    make_sequence(tmp_path)
    (tmp_path / "poses" / "03.txt").unlink()
    seq = KittiSequence.open(tmp_path, "03")
    assert seq.poses is None
    with pytest.raises(DataFormatError, match="ground-truth poses not found"):
        seq.require_poses()


def test_frame_pairs_with_gaps_and_reverse():
    pairs = frame_pairs(5, gaps=(1, 3), reverse=True)
    assert (0, 1) in pairs and (3, 4) in pairs and (1, 4) in pairs and (4, 1) in pairs
    assert len(pairs) == 2 * (4 + 2)


def test_frame_pair_dataset_items(tmp_path):
    poses = make_sequence(tmp_path, n=6)
    ds = FramePairDataset(tmp_path, ["03"], gaps=(1, 2), size=(32, 12), reverse=True)
    assert len(ds) == 2 * (5 + 4)
    item = ds[6]  # (1, 3) with gap 2
    assert (item["i"], item["j"]) == (1, 3)
    assert item["image1"].shape == (3, 12, 32) and item["image1"].dtype == torch.float32
    np.testing.assert_allclose(item["rel_pose"].numpy(), G.relative_pose(poses[1], poses[3]), atol=1e-6)
    back = ds[len(ds) // 2 + 6]
    assert (back["i"], back["j"]) == (3, 1)
    np.testing.assert_allclose(back["rel_pose"].numpy(), G.relative_pose(poses[3], poses[1]), atol=1e-6)
    fx = KITTI_00_INTRINSICS.scaled(32, 12).fx
    assert item["intrinsics"][0].item() == pytest.approx(fx, rel=1e-6)
    loader = torch.utils.data.DataLoader(ds, batch_size=4)
    batch = next(iter(loader))
    assert batch["image2"].shape == (4, 3, 12, 32)


def test_reads_the_real_kitti00_ground_truth():
    root = require_kitti00()
    poses = read_kitti_poses(root / "KITTI_00_gt.txt")
    assert poses.shape == (4541, 4, 4)
    assert G.path_lengths(poses)[-1] == pytest.approx(3724, abs=5)
