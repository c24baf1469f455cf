import numpy as np
import pytest
import torch

from models import geometry as G
from models.data.kitti import KITTI_00_INTRINSICS
from models.errors import ConfigError, ShapeError, WeightsError
from models.losses import composition_loss, curriculum_loss, relative_pose_loss
from models.vo import (
    EssentialGate,
    PoseRegressor,
    VisualOdometry,
    VOConfig,
    fuse_with_essential,
    load_vo_checkpoint,
    mirror_flow,
    mirror_intrinsics,
    mirror_pose_vec,
    net_input,
    ray_channels,
    save_vo_checkpoint,
    weights_version,
)
from tests.utils.scenes import analytic_flow, street_depth

SMALL = VOConfig(image_width=128, image_height=64, channels=(8, 8, 16, 16, 16), hidden=16)
INTR = KITTI_00_INTRINSICS.scaled(416, 128)


def test_regressor_shapes_and_gradients():
    model = PoseRegressor(SMALL)
    x = torch.randn(3, 4, 32, 64, requires_grad=True)
    out = model(x)
    assert out.shape == (3, 6)
    out.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    with pytest.raises(ShapeError, match=r"expected \(B, 4, 32, 64\), got \(3, 2, 32, 64\)"):
        model(torch.randn(3, 2, 32, 64))


def test_config_rejects_sizes_the_net_cannot_take():
    with pytest.raises(ConfigError, match="multiple of 16"):
        VOConfig(image_width=420, image_height=128).validate()


def test_ray_channels_are_the_normalised_pixel_rays():
    rays = ray_channels(INTR, 208, 64)
    half = INTR.scaled(208, 64)
    assert rays.shape == (2, 64, 208)
    assert rays[0, 10, 50] == pytest.approx((50 - half.cx) / half.fx)
    assert rays[1, 40, 3] == pytest.approx((40 - half.cy) / half.fy)
    # the same ray at both resolutions: intrinsics scale consistently
    full = ray_channels(INTR, 416, 128)
    assert full[0, 0, 101] == pytest.approx(rays[0, 0, 50], abs=1.5 / INTR.fx)


def test_net_input_normalises_flow_by_focal_length():
    rays = torch.from_numpy(ray_channels(INTR, 208, 64))
    flow = torch.ones(2, 2, 64, 208)
    x = net_input(flow, rays, VOConfig())
    half = INTR.scaled(208, 64)
    assert x.shape == (2, 4, 64, 208)
    assert x[0, 0, 0, 0].item() == pytest.approx(VOConfig().flow_gain / half.fx, rel=1e-4)
    assert torch.equal(x[1, 2:], rays)


def test_mirror_of_analytic_flow_is_the_flow_of_the_mirrored_motion():
    intr = KITTI_00_INTRINSICS.scaled(416, 128)
    # a camera with its principal point centred, so that mirroring keeps the intrinsics
    intr_c = type(intr)(intr.fx, intr.fy, (intr.width - 1) / 2, intr.cy, intr.width, intr.height)
    assert mirror_intrinsics(intr_c) == intr_c
    depth = street_depth(416, 128, intr_c)
    v = np.array([0.1, -0.02, 0.9, 0.002, 0.03, -0.004])
    flow = torch.from_numpy(analytic_flow(depth, intr_c, G.vec_to_pose(v))[None])
    mirrored_v = mirror_pose_vec(torch.tensor(v)).numpy()
    expected = analytic_flow(depth[:, ::-1].copy(), intr_c, G.vec_to_pose(mirrored_v))
    np.testing.assert_allclose(mirror_flow(flow)[0].numpy(), expected, atol=1e-3)


def test_checkpoint_round_trip(tmp_path):
    model = PoseRegressor(SMALL)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    model.eval()
    path = save_vo_checkpoint(tmp_path / "vo.pt", model, {"training_data": {"sequences": ["01"]}})
    back, meta = load_vo_checkpoint(path)
    assert back.config == SMALL
    assert meta["training_data"]["sequences"] == ["01"]
    x = torch.randn(2, 4, 32, 64)
    with torch.no_grad():
        torch.testing.assert_close(back(x), model(x))
    assert weights_version(back) == weights_version(model)
    (tmp_path / "bad.pt").write_bytes(b"junk")
    with pytest.raises(WeightsError, match="not a readable torch checkpoint"):
        load_vo_checkpoint(tmp_path / "bad.pt")
    torch.save({"kind": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="not a VO checkpoint"):
        load_vo_checkpoint(tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="not found"):
        load_vo_checkpoint(tmp_path / "missing.pt")
    torch.save({"kind": torch.load(path, weights_only=True)["kind"], "config": {}}, tmp_path / "hollow.pt")
    with pytest.raises(WeightsError, match="malformed VO checkpoint"):
        load_vo_checkpoint(tmp_path / "hollow.pt")


def test_geometric_fusion_takes_the_road_scale_only_near_the_nets():
    v_net = np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])
    geo = (G.so3_exp(np.array([0.0, 0.01, 0.0])), np.array([0.0, 0.0, 1.0]), 0.9)
    gate = EssentialGate(max_scale_ratio=1.6)
    T, _ = fuse_with_essential(v_net, geo, "geometric", gate, scale_m=1.3)
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(1.3)
    T, _ = fuse_with_essential(v_net, geo, "geometric", gate, scale_m=2.0)  # implausible: the net's
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(1.0)
    T, _ = fuse_with_essential(v_net, geo, "hybrid", gate, scale_m=1.3)  # hybrid keeps the net's
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(1.0)


def test_fusion_modes_and_gate():
    v_net = np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])
    R_geo = G.so3_exp(np.array([0.0, 0.012, 0.0]))
    d_geo = np.array([0.06, 0.0, 1.0]) / np.linalg.norm([0.06, 0.0, 1.0])
    gate = EssentialGate()
    T, used = fuse_with_essential(v_net, (R_geo, d_geo, 0.9), "hybrid", gate)
    assert used
    np.testing.assert_allclose(T[:3, :3], R_geo)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 1.0])
    T, used = fuse_with_essential(v_net, (R_geo, d_geo, 0.9), "geometric", gate)
    np.testing.assert_allclose(T[:3, 3], d_geo * 1.0)
    # too few inliers, a rotation far from the net's, standing still: the net's answer stands
    for geo, vec in [
        ((R_geo, d_geo, 0.2), v_net),
        ((G.so3_exp(np.array([0.0, 0.2, 0.0])), d_geo, 0.9), v_net),
        ((R_geo, d_geo, 0.9), v_net * np.array([0, 0, 0.01, 1, 1, 1])),
    ]:
        T, used = fuse_with_essential(vec, geo, "hybrid", gate)
        assert not used
        np.testing.assert_allclose(T, G.vec_to_pose(vec))
    # the geometry's axis must agree with the net's, its sign need not: the fit takes the sign
    # from the points in front of the cameras, where the net is the one that can be fooled
    T, used = fuse_with_essential(-v_net * np.array([1, 1, 1, -1, -1, -1]), (R_geo, d_geo, 0.9), "geometric", gate)
    assert used
    np.testing.assert_allclose(T[:3, 3], d_geo * 1.0)
    side = np.array([1.0, 0.0, 0.3]) / np.linalg.norm([1.0, 0.0, 0.3])
    _, used = fuse_with_essential(v_net, (R_geo, side, 0.9), "geometric", gate)
    assert not used  # another axis altogether


def test_visual_odometry_end_to_end_shapes():
    model = PoseRegressor(SMALL).eval()
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (4, 64, 128, 3), np.uint8)
    vo = VisualOdometry(model, mode="hybrid")
    intr = KITTI_00_INTRINSICS.scaled(128, 64)
    rel = vo.estimate(imgs[:3], imgs[1:], intr)
    assert rel.shape == (3, 4, 4)
    np.testing.assert_allclose(rel[:, 3], [[0, 0, 0, 1]] * 3)
    traj = vo.run(imgs, intr, batch=2)
    assert traj.shape == (4, 4, 4)
    np.testing.assert_allclose(traj[0], np.eye(4))
    assert vo.stats.pairs == 6
    with pytest.raises(ShapeError, match="images must be 128x64"):
        vo.estimate(imgs[:, :32], imgs[:, :32], intr)
    with pytest.raises(ConfigError, match="unknown VO mode"):
        VisualOdometry(model, mode="magic")  # type: ignore[arg-type]


def test_mirror_tta_is_exactly_mirror_symmetric():
    """With TTA the estimate of a mirrored pair is the mirrored estimate, whatever the weights."""
    torch.manual_seed(3)
    model = PoseRegressor(SMALL).eval()
    intr = KITTI_00_INTRINSICS.scaled(128, 64)
    intr_c = type(intr)(intr.fx, intr.fy, (intr.width - 1) / 2, intr.cy, intr.width, intr.height)
    vo = VisualOdometry(model, mirror_tta=True)
    flow = torch.randn(2, 2, 32, 64)
    a = vo.predict_vec(flow.numpy(), intr_c)
    b = vo.predict_vec(mirror_flow(flow).numpy(), intr_c)
    np.testing.assert_allclose(mirror_pose_vec(torch.from_numpy(b)).numpy(), a, atol=1e-5)


# ------------------------------------------------------------------ losses against the geometry module


def test_relative_loss_zero_at_target_and_weights_rotation():
    t = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.01, 0.0]])
    assert relative_pose_loss(t, t).item() == 0.0
    dr = t + torch.tensor([[0, 0, 0, 0, 0.01, 0]])
    dt = t + torch.tensor([[0, 0, 0.01, 0, 0, 0]])
    assert relative_pose_loss(dr, t, rot_weight=100.0).item() == pytest.approx(
        100 * relative_pose_loss(dt, t).item(), rel=1e-5
    )


def test_composition_loss_matches_composed_geometry():
    rng = np.random.default_rng(5)
    target = rng.normal(size=(2, 4, 6)) * [0.05, 0.02, 0.5, 0.01, 0.02, 0.01]
    pred = target + rng.normal(size=target.shape) * 0.01
    loss = composition_loss(torch.tensor(pred), torch.tensor(target), rot_weight=7.0).item()
    expected = []
    for b in range(2):
        cp = G.trajectory_from_relative(G.vec_to_pose(pred[b]))[1:]
        ct = G.trajectory_from_relative(G.vec_to_pose(target[b]))[1:]
        err = G.pose_to_vec(G.se3_inverse(ct) @ cp)
        expected.extend((err[:, :3] ** 2).sum(1) + 7.0 * (err[:, 3:] ** 2).sum(1))
    assert loss == pytest.approx(np.mean(expected), rel=1e-6)


def test_composition_loss_sees_drift_that_relative_loss_averages_away():
    # alternating +/- errors cancel in the composition but not per pair
    target = torch.zeros(1, 4, 6)
    target[..., 2] = 1.0
    wiggle = torch.tensor([1.0, -1.0, 1.0, -1.0]).view(1, 4, 1) * torch.tensor([0.1, 0, 0, 0, 0, 0])
    assert composition_loss(target + wiggle, target) < relative_pose_loss(target + wiggle, target)
    bias = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.01, 0.0]).expand(1, 4, 6)
    # a constant yaw bias grows along the window: composition punishes it more
    assert composition_loss(target + bias, target) > relative_pose_loss(target + bias, target)


def test_curriculum_loss_blends_and_checks_alpha():
    rng = np.random.default_rng(6)
    t = torch.tensor(rng.normal(size=(2, 3, 6)) * 0.1)
    p = t + 0.01
    mixed = curriculum_loss(p, t, 0.3)
    assert mixed.item() == pytest.approx(0.3 * relative_pose_loss(p, t).item() + 0.7 * composition_loss(p, t).item())
    with pytest.raises(ValueError, match="alpha"):
        curriculum_loss(p, t, 1.5)
