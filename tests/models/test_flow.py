import cv2
import numpy as np
import pytest
import torch

from models.errors import ConfigError, ShapeError, WeightsError
from models.flow import (
    FlowCache,
    FlowCacheKey,
    RAFTFlow,
    dataset_key,
    downsample_flow,
    forward_backward,
    make_flow,
    warp_refine,
)


def textured_pair(shift_x: int = 3, shift_y: int = 1, size=(96, 32), batch: int = 2):
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (size[1] + 20, size[0] + 20), np.uint8), (5, 5), 0)
    a = base[10 : 10 + size[1], 10 : 10 + size[0]]
    # image 2 sees the content moved by (-shift_x, -shift_y): flow is (-shift_x, -shift_y)
    b = base[10 + shift_y : 10 + shift_y + size[1], 10 + shift_x : 10 + shift_x + size[0]]
    return np.stack([a] * batch), np.stack([b] * batch)


@pytest.mark.parametrize(
    ("name", "kw"), [("dis", {"preset": "fast"}), ("dis", {"preset": "medium"}), ("farneback", {})]
)
def test_opencv_flow_recovers_a_shift(name, kw):
    a, b = textured_pair()
    flow = make_flow(name, **kw)(a, b)
    assert flow.shape == (2, 2, 32, 96)
    assert flow.dtype == np.float32
    inner = flow[:, :, 8:-8, 8:-8]
    assert np.median(inner[:, 0]) == pytest.approx(-3.0, abs=0.15)
    assert np.median(inner[:, 1]) == pytest.approx(-1.0, abs=0.15)


def test_rgb_and_grey_inputs_agree():
    a, b = textured_pair()
    rgb_a, rgb_b = np.repeat(a[..., None], 3, -1), np.repeat(b[..., None], 3, -1)
    flow = make_flow("dis", preset="fast")
    np.testing.assert_allclose(flow(rgb_a, rgb_b), flow(a, b), atol=1e-5)


def test_threaded_batch_equals_one_by_one():
    a, b = textured_pair(batch=6)
    a[3] = np.roll(a[3], 2, axis=1)
    f2 = make_flow("dis", preset="medium", threads=2)(a, b)
    f1 = np.concatenate([make_flow("dis", preset="medium", threads=1)(a[i : i + 1], b[i : i + 1]) for i in range(6)])
    np.testing.assert_allclose(f2, f1, atol=1e-6)


@pytest.mark.parametrize("batch", [1, 3])
def test_forward_backward_equals_the_two_directions_one_after_the_other(batch):
    a, b = textured_pair(batch=batch)
    flow = make_flow("dis", preset="fast")
    fwd, bwd = forward_backward(flow, a, b)
    np.testing.assert_array_equal(fwd, flow(a, b))
    np.testing.assert_array_equal(bwd, flow(b, a))
    assert np.median(bwd[:, 0, 8:-8, 8:-8]) == pytest.approx(3.0, abs=0.15)  # the shift, reversed


class _OneWayFlow:
    """An estimator without forward_backward (as RAFT): the helper falls back to two calls."""

    name, key = "one-way", "one-way"

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, images1, images2):
        self.calls += 1
        return make_flow("dis", preset="fast")(images1, images2)


def test_forward_backward_of_an_estimator_without_it_calls_it_twice():
    a, b = textured_pair()
    flow = _OneWayFlow()
    fwd, bwd = forward_backward(flow, a, b)
    assert flow.calls == 2 and np.median(fwd[:, 0, 8:-8, 8:-8]) == pytest.approx(-3.0, abs=0.15)
    assert np.median(bwd[:, 0, 8:-8, 8:-8]) == pytest.approx(3.0, abs=0.15)


def test_bad_inputs():
    a, b = textured_pair()
    with pytest.raises(ShapeError, match="uint8"):
        make_flow("dis")(a.astype(np.float32), b)
    with pytest.raises(ShapeError, match="differ in shape"):
        make_flow("dis")(a, b[:, :, :-1])
    with pytest.raises(ConfigError, match="unknown flow estimator 'gma'"):
        make_flow("gma")
    with pytest.raises(ConfigError, match="unknown DIS preset"):
        make_flow("dis", preset="slow")


def test_raft_without_weights_says_so():
    with pytest.raises(WeightsError, match="needs its weights as a local file"):
        make_flow("raft_small")
    with pytest.raises(WeightsError, match="not found"):
        RAFTFlow("raft_small", weights="/nonexistent/raft.pth")


def test_raft_runs_with_random_weights_from_a_file(tmp_path):
    from models.flow import _import_torchvision_raft

    raft_small, _ = _import_torchvision_raft()
    torch.manual_seed(0)
    path = tmp_path / "raft_small_random.pth"
    torch.save(raft_small(weights=None).state_dict(), path)
    est = make_flow("raft_small", weights=path)
    # RAFT's correlation pyramid needs at least 128 px on each side
    a, b = textured_pair(size=(128, 128), batch=1)
    flow = est(a, b)
    assert flow.shape == (1, 2, 128, 128)
    assert np.isfinite(flow).all()
    assert est.key.startswith("raft_small-")
    with pytest.raises(ShapeError, match="multiples of 8"):
        est(a[:, :30], b[:, :30])
    (tmp_path / "garbage.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="not a raft_small state_dict"):
        make_flow("raft_small", weights=tmp_path / "garbage.pth")


def test_downsample_flow_averages_and_rescales():
    flow = np.ones((1, 2, 4, 8), np.float32) * 4.0
    flow[0, 0, :2, :2] = 8.0
    out = downsample_flow(flow, 2)
    assert out.shape == (1, 2, 2, 4)
    assert out[0, 0, 0, 0] == pytest.approx(4.0)  # mean 8 px at half resolution
    assert out[0, 1, 1, 1] == pytest.approx(2.0)


@pytest.mark.parametrize("factor", [2, 4])
def test_downsample_flow_is_the_block_mean_of_every_block(factor):
    rng = np.random.default_rng(factor)
    flow = (rng.normal(size=(3, 2, 16, 24)) * 7).astype(np.float32)
    out = downsample_flow(flow, factor)
    b, c, y, x = 2, 1, 1, 3  # one block, spelled out
    block = flow[b, c, y * factor : (y + 1) * factor, x * factor : (x + 1) * factor]
    assert out[b, c, y, x] == pytest.approx(float(block.mean()) / factor, abs=1e-6)
    blocks = flow.reshape(3, 2, 16 // factor, factor, 24 // factor, factor).astype(np.float64)
    np.testing.assert_allclose(out, blocks.mean(axis=(3, 5)) / factor, atol=1e-5)
    assert out.dtype == np.float32


def test_flow_cache_keys_and_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.integers(0, 255, (40, 120), np.uint8), (5, 5), 0)
    images = np.stack([np.roll(base, k, axis=1)[4:36, 4:100] for k in range(5)])
    cache = FlowCache(tmp_path / "cache")
    key = FlowCacheKey(dataset_key(tmp_path / "data"), "00", "dis-fast", 48, 16)
    est = make_flow("dis", preset="fast")
    fwd = cache.build(key, 2, images, est, downsample=2)
    back = cache.build(key, -2, images, est, downsample=2)
    assert fwd.shape == (3, 2, 16, 48)
    assert fwd.dtype == np.float16
    # frame k+2 is frame k rolled 2 px right: forward flow +2 px (1 px at half size), backward -1
    assert np.median(fwd[:, 0, 4:-4, 4:-4]) == pytest.approx(1.0, abs=0.1)
    assert np.median(back[:, 0, 4:-4, 4:-4]) == pytest.approx(-1.0, abs=0.1)
    files = sorted(p.name for p in key.folder(tmp_path / "cache").iterdir())
    assert files == ["pairs_g+2.npy", "pairs_g-2.npy"]
    # a second build loads from disk and never calls the estimator
    again = cache.build(key, 2, images, lambda *_: pytest.fail("recomputed"), downsample=2)
    np.testing.assert_array_equal(np.asarray(again), np.asarray(fwd))
    other = FlowCacheKey(key.dataset, "00", "farneback", 48, 16)
    assert cache.load(other, 2) is None
    assert dataset_key(tmp_path / "data") != dataset_key(tmp_path / "data2")


def zoomed_pair(zoom: float = 1.02, size=(208, 64)):
    """A textured image and the same image zoomed about its centre (as driving forward looks),
    with the exact flow that takes a pixel of the first to the second."""
    rng = np.random.default_rng(1)
    w, h = size
    base = cv2.GaussianBlur(rng.integers(0, 255, (h, w), np.uint8), (0, 0), 1.2)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    # image 2 at x shows image 1 at c + (x - c) / zoom; so image 1's pixel p moves to c + zoom (p - c)
    b = cv2.remap(base, cx + (xs - cx) / zoom, cy + (ys - cy) / zoom, cv2.INTER_CUBIC)
    truth = np.stack([(zoom - 1) * (xs - cx), (zoom - 1) * (ys - cy)])
    return base[None], b[None], truth


def test_fine_dis_is_more_accurate_than_the_presets_that_stop_short_of_full_resolution():
    a, b, truth = zoomed_pair()
    errors = {}
    for preset in ("medium", "fine"):
        flow = make_flow("dis", preset=preset)(a, b)[0]
        errors[preset] = float(np.sqrt(np.mean((flow - truth)[:, 8:-8, 8:-8] ** 2)))
    assert errors["fine"] < 0.7 * errors["medium"], errors


def test_check_flow_key_names_what_is_wrong():
    from models.flow import check_flow_key, flow_from_key

    for key in ("dis-fine", "dis-medium", "farneback", "raft_small"):
        check_flow_key(key)
    for key in ("dis-fine", "dis-ultrafast", "farneback"):
        assert flow_from_key(key).key == key  # the inverse of .key
    with pytest.raises(ConfigError, match="unknown DIS preset in 'dis-slow'"):
        check_flow_key("dis-slow")
    with pytest.raises(ConfigError, match="unknown flow estimator 'gma'"):
        check_flow_key("gma")


@pytest.mark.parametrize(("dx", "dy"), [(0.25, 0.25), (0.3, -0.2), (1.25, 0.75)])
def test_a_warp_pass_takes_out_most_of_dis_sub_pixel_bias(dx, dy):
    """A fine texture moved by a known sub-pixel shift: DIS alone is off by about 0.04 px on
    average, in the direction of the fractional part; after one warp pass, under a third of it,
    both ways."""
    rng = np.random.default_rng(0)
    base = cv2.normalize(
        cv2.GaussianBlur(rng.integers(0, 255, (160, 448), np.uint8), (0, 0), 1.5), None, 0, 255, cv2.NORM_MINMAX
    )
    moved = cv2.warpAffine(
        base.astype(np.float32),
        np.float32([[1, 0, dx], [0, 1, dy]]),
        (448, 160),
        flags=cv2.INTER_CUBIC,
        borderMode=cv2.BORDER_REFLECT,
    )  # the content moves by (+dx, +dy)
    a = base[16:144, 16:432][None]
    b = np.clip(np.rint(moved), 0, 255).astype(np.uint8)[16:144, 16:432][None]
    flow = make_flow("dis", preset="fine")
    fwd, bwd = forward_backward(flow, a, b)
    rf, rb = warp_refine(flow, a, b, fwd, bwd)
    truth = np.array([dx, dy])

    def bias(f, sign):
        return np.abs(f[0, :, 8:-8, 8:-8].mean(axis=(1, 2)) - sign * truth)

    assert bias(fwd, 1).max() > 0.01  # the test has a bias to take out
    assert np.all(bias(rf, 1) < 0.3 * bias(fwd, 1)), (bias(fwd, 1), bias(rf, 1))
    assert np.all(bias(rb, -1) < 0.3 * bias(bwd, -1)), (bias(bwd, -1), bias(rb, -1))
    assert rf.shape == fwd.shape and rf.dtype == np.float32


def test_where_the_flow_leaves_image_2_the_warp_pass_leaves_the_first_pass_alone():
    """Driving ahead, the flow near the left and right edges leaves the frame: image 2 has no
    pixel there. A mirrored border makes up content, and DIS carries its residual inward, to
    the points the fit reads. With image 1's own pixels there instead, the refined flow near
    the edges is closer to the truth than with the mirror, and than the first pass."""
    rng = np.random.default_rng(0)
    H, W, s = 128, 416, 1.03
    base = cv2.normalize(
        cv2.GaussianBlur(rng.integers(0, 255, (H, W), np.uint8), (0, 0), 1.5), None, 0, 255, cv2.NORM_MINMAX
    )
    cx, cy = (W - 1) / 2, (H - 1) / 2
    zoom = np.float32([[s, 0, (1 - s) * cx], [0, s, (1 - s) * cy]])  # x2 = s (x1 - c) + c
    a = base[None]
    moved = cv2.warpAffine(base.astype(np.float32), zoom, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    b = np.clip(np.rint(moved), 0, 255).astype(np.uint8)[None]
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    truth = np.stack([(s - 1) * (xs - cx), (s - 1) * (ys - cy)])
    flow = make_flow("dis", preset="fine")
    fwd, bwd = forward_backward(flow, a, b)
    rf, _ = warp_refine(flow, a, b, fwd, bwd)
    # the warp pass as it was, with a mirrored border
    w2 = cv2.remap(b[0], xs + fwd[0, 0], ys + fwd[0, 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    w1 = cv2.remap(a[0], xs + bwd[0, 0], ys + bwd[0, 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    mirrored = fwd[0] + flow(np.concatenate([a, b]), np.stack([w2, w1]))[0]
    # near the left and right edges, where the true flow still lands inside image 2
    lands = (xs + truth[0] >= 0) & (xs + truth[0] <= W - 1)
    band = lands & ((xs < 24) | (xs > W - 25)) & (ys > 20) & (ys < H - 20)

    def error(f):
        return float(np.linalg.norm(f - truth, axis=0)[band].mean())

    assert error(rf[0]) < 0.85 * error(mirrored), (error(rf[0]), error(mirrored))
    assert error(rf[0]) < 0.85 * error(fwd[0]), (error(rf[0]), error(fwd[0]))


def test_a_fork_computes_the_same_flow_on_threads_of_its_own():
    """The service's relocalization queries run on a fork of VO's flow, so that they do not
    queue behind an upload batch's pairs: the same settings, the same flow, another pool."""
    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur(rng.integers(0, 255, (64, 160), np.uint8), (5, 5), 0)
    a = np.stack([base, base])
    b = np.stack([np.roll(base, 2, axis=1), np.roll(base, 1, axis=0)])
    for flow in (make_flow("dis", preset="fine"), make_flow("farneback")):
        fork = flow.fork()  # type: ignore[attr-defined]
        assert fork.key == flow.key and fork is not flow
        np.testing.assert_array_equal(fork(a, b), flow(a, b))
        assert fork._pool is not None and fork._pool is not flow._pool  # type: ignore[attr-defined]
