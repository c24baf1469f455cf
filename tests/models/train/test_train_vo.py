import math

import numpy as np
import pytest
import torch

from models.data.kitti import KittiSequence
from models.errors import ConfigError
from models.flow import FlowCache
from models.geometry import pose_to_vec, relative_pose
from models.train.vo import Stage, VOTrainConfig, WindowSampler, prepare_sequence, train_vo
from models.vo import VOConfig, load_vo_checkpoint
from tests.utils.drives import tiny_drive

TINY = VOConfig(image_width=128, image_height=64, channels=(8, 16, 16, 32, 32), hidden=32, flow="dis-fast")


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("vo-data")
    tiny_drive(root, "01", seed=11, frames=48, width=128, height=64)
    tiny_drive(root, "02", seed=12, frames=32, width=128, height=64)
    return root


def test_sampler_windows_match_ground_truth(drives, tmp_path):
    conf = VOTrainConfig(max_gap=3, reverse_share=0.5, mirror=False, static_share=0.0, progress=False)
    data = [prepare_sequence(drives, "01", TINY, [1, -1, 2, -2, 3, -3], FlowCache(tmp_path), False)]
    poses = KittiSequence.open(drives, "01").require_poses()
    sampler = WindowSampler(data, conf, np.random.default_rng(0))
    seen_reverse = seen_gap = False
    for _ in range(30):
        flows, targets, _ = sampler.window(4)
        assert flows.shape == (4, 2, 32, 64)
        # every target is the true relative pose of some consecutive pair with one gap
        matches = []
        for g in (1, 2, 3, -1, -2, -3):
            for a in range(len(poses)):
                b = a + g
                if 0 <= b < len(poses) and np.allclose(
                    pose_to_vec(relative_pose(poses[a], poses[b])), targets[0], atol=1e-5
                ):
                    matches.append((a, g))
        assert matches, "window target is not a ground-truth relative pose"
        a, g = matches[0]
        for k in range(1, 4):
            expected = pose_to_vec(relative_pose(poses[a + k * g], poses[a + (k + 1) * g]))
            np.testing.assert_allclose(targets[k], expected, atol=1e-5)
        seen_reverse |= g < 0
        seen_gap |= abs(g) > 1
    assert seen_reverse and seen_gap


def test_static_windows_are_near_zero_flow_with_identity_targets(drives, tmp_path):
    conf = VOTrainConfig(static_share=1.0, static_noise_px=0.05, mirror=False, progress=False)
    data = [prepare_sequence(drives, "01", TINY, [1, -1], FlowCache(tmp_path), False)]
    flows, targets, _ = WindowSampler(data, conf, np.random.default_rng(0)).window(3)
    assert flows.shape == (3, 2, 32, 64)
    np.testing.assert_array_equal(targets, np.zeros((3, 6), np.float32))
    assert 0.02 < float(flows.std()) < 0.1  # the stated sensor noise, not real motion


def test_tiny_training_run_lowers_the_loss(drives, tmp_path):
    torch.manual_seed(0)
    conf = VOTrainConfig(
        stages=(Stage(1.0, 1, 3), Stage(0.7, 2, 1)),
        max_gap=2,
        pairs_per_step=16,
        samples_per_epoch=160,
        lr_max=3e-3,
        progress=False,
    )
    out = tmp_path / "vo.pt"
    result = train_vo(drives, ["01"], "02", out, conf, TINY, cache_dir=tmp_path / "cache", meta={"note": "test"})
    losses = [h["train_loss"] for h in result.history]
    assert len(losses) == 4
    assert losses[2] < 0.7 * losses[0], losses
    model, meta = load_vo_checkpoint(out)
    assert model.config == TINY
    assert meta["note"] == "test"
    assert meta["training_data"]["train_sequences"] == ["01"]
    assert meta["training_data"]["flow"] == "dis-fast"
    # the drives are too short for a 100 m devkit segment, so validation has no figure
    assert all(math.isnan(h["val"]["t_err_percent"]) for h in result.history)
    log = (tmp_path / "vo.log.jsonl").read_text().splitlines()
    assert len(log) == 4


def test_bad_stage_config():
    with pytest.raises(ConfigError, match="invalid stage"):
        VOTrainConfig(stages=(Stage(1.5, 1, 1),)).validate()
