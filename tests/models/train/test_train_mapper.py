import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from models.data.kitti import KITTI_00_INTRINSICS, write_calib, write_kitti_poses, write_times
from models.errors import ConfigError
from models.geometry import make_pose
from models.keyframes import KeyframeConfig
from models.mapper import MapperConfig, load_mapper, read_mapper_checkpoint, to_tensor
from models.reloc import load_reloc_head
from models.train.mapper import (
    KeyframeData,
    MapperTrainConfig,
    PhotometricAugment,
    ViewAugment,
    train_mapper,
    train_mapper_command,
    triplets,
)
from models.train.reloc_head import train_reloc_head_command
from tests.models.test_views import ray_scene

STEP_M = 0.5


def world_strip(seed: int, width: int, height: int = 128) -> np.ndarray:
    """A wide panorama of smooth random texture: the 'street' the camera slides along."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    for cell in (64, 16, 4):
        small = rng.random((max(2, height // cell), max(2, width // cell), 3)).astype(np.float32)
        img += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) / 3
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def make_drive(root: Path, seq: str = "00", n: int = 40, seed: int = 0, px_per_m: int = 40) -> np.ndarray:
    """A KITTI-layout drive at the service's 416x128: frame i shows the strip from i * 0.5 m."""
    d = root / "sequences" / seq
    (d / "image_2").mkdir(parents=True)
    strip = world_strip(seed, int(n * STEP_M * px_per_m) + 420)
    for i in range(n):
        x0 = round(i * STEP_M * px_per_m)
        cv2.imwrite(str(d / "image_2" / f"{i:06d}.png"), cv2.cvtColor(strip[:, x0 : x0 + 416], cv2.COLOR_RGB2BGR))
    write_calib(d / "calib.txt", KITTI_00_INTRINSICS.scaled(416, 128))
    write_times(d / "times.txt", np.arange(n) * 0.1)
    poses = make_pose(
        np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([np.zeros(n), np.zeros(n), np.arange(n) * STEP_M], 1)
    )
    write_kitti_poses(root / "poses" / f"{seq}.txt", poses)
    return poses


def tiny_conf(**kw) -> MapperTrainConfig:
    # keyframes every 1 m (every other frame), short triplets, the real architecture
    base = {
        "keyframes": KeyframeConfig(min_translation_m=1.0),
        "triplet_a": 1,
        "triplet_b": 3,
        "epochs": 4,
        "progress": False,
        "val_queries": 20,
        # full loss weights from the first step, so "the loss falls" compares like with like
        "warmup": 0.0,
    }
    base.update(kw)
    return MapperTrainConfig(**base)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    make_drive(root)
    out = root / "runs" / "mapper.pt"
    path = train_mapper(tiny_conf(), root, ["00"], out)
    return root, path


def test_training_run_loss_falls_and_checkpoint_is_complete(trained):
    root, path = trained
    assert path == root / "runs" / "mapper.pt" and path.is_file()
    assert (root / "runs" / "mapper.last.pt").is_file()
    log = [json.loads(line) for line in (root / "runs" / "mapper.log.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log] == [1, 2, 3, 4]
    train_loss = [e["train"]["loss"] for e in log]
    assert train_loss[-1] < train_loss[0], train_loss
    assert log[-1]["train"]["recon"] < log[0]["train"]["recon"]
    assert all(np.isfinite(e["train"][k]) for e in log for k in ("recon", "kl", "edl"))
    assert log[-1]["lr"] == pytest.approx(1e-5, rel=1e-3)  # cosine annealing ran to its floor

    model = load_mapper(path)
    meta = model.metadata
    assert meta["training_data"]["keyframes"] == {"00": 20}
    assert meta["training_data"]["pose_source"] == {"00": "ground truth"}
    assert meta["training_data"]["triplets"] == 17
    assert meta["training_data"]["val_queries"] == {"00": 20}
    assert meta["seed"] == 0 and 1 <= meta["epochs"] <= 4
    assert 0.0 <= meta["val"]["recall_at_1"] <= 1.0
    assert {"true_match_ratio_median", "true_match_z_median", "true_match_accepted"} <= set(meta["val"])
    assert meta["train_config"]["triplet_b"] == 3
    assert meta["version"] == read_mapper_checkpoint(path).version


def test_fine_tuning_keeps_the_checkpoint_architecture(trained, tmp_path):
    root, path = trained
    base = load_mapper(path)
    out = tmp_path / "tuned.pt"
    other = MapperConfig(latent_dim=16, channels=(8, 16, 16, 32))  # must be ignored: the checkpoint wins
    train_mapper(tiny_conf(model=other, epochs=1), root, ["00"], out, init=path)
    tuned = load_mapper(out)
    assert tuned.config == base.config
    assert tuned.metadata["init"] == {"path": str(path), "version": base.metadata["version"]}
    last = load_mapper(tmp_path / "tuned.last.pt")
    assert last.metadata["version"] != base.metadata["version"]  # it did train
    # the starting point was scored too, so a worse fine-tune never replaces the map
    log = [json.loads(line) for line in (tmp_path / "tuned.log.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log] == [1]


def test_pose_file_replaces_ground_truth(trained, tmp_path):
    root, _ = trained
    vo = make_pose(np.broadcast_to(np.eye(3), (40, 3, 3)), np.stack([np.zeros(40), np.zeros(40), np.arange(40.0)], 1))
    pose_file = write_kitti_poses(tmp_path / "vo.txt", vo)  # 1 m a frame: every frame is a keyframe
    out = train_mapper(tiny_conf(epochs=0), root, ["00"], tmp_path / "m.pt", pose_files={"00": pose_file})
    meta = load_mapper(out).metadata
    assert meta["training_data"]["keyframes"] == {"00": 40}
    assert meta["training_data"]["pose_source"] == {"00": "file:vo.txt"}
    assert meta["training_data"]["val_queries"] == {"00": 0}  # no non-keyframes left to query
    with pytest.raises(ConfigError, match="not trained on"):
        train_mapper(tiny_conf(epochs=0), root, ["00"], tmp_path / "x.pt", pose_files={"07": pose_file})


def test_held_out_validation_sequence(trained, tmp_path):
    root, _ = trained
    make_drive(root, "01", n=24, seed=5)
    out = train_mapper(tiny_conf(epochs=0, val_sequences=("01",)), root, ["00"], tmp_path / "m.pt")
    meta = load_mapper(out).metadata
    assert meta["training_data"]["val_queries"] == {"01": 12}
    assert meta["training_data"]["val_sequences"] == ["01"]


def test_too_few_keyframes_is_a_config_error(trained, tmp_path):
    root, _ = trained
    with pytest.raises(ConfigError, match=r"\{'00': 20\} keyframes, each needs more than b=30"):
        train_mapper(tiny_conf(triplet_b=30), root, ["00"], tmp_path / "m.pt")
    with pytest.raises(ConfigError, match="0 < a < b"):
        train_mapper(tiny_conf(triplet_a=3, triplet_b=3), root, ["00"], tmp_path / "m.pt")


def test_triplets_stay_inside_each_sequence():
    def kd(name: str, k: int) -> KeyframeData:
        return KeyframeData(name, np.arange(k), np.zeros((k, 2, 2, 3), np.uint8), np.zeros((k, 3)), "gt")

    rows = triplets([kd("a", 5), kd("b", 4)], 1, 3)
    assert rows.tolist() == [[0, 0, 1, 3], [0, 1, 2, 4], [1, 0, 1, 3]]


def test_photometric_augment():
    x = torch.rand(6, 3, 16, 24, generator=torch.Generator().manual_seed(0)) * 0.5 + 0.25
    aug = PhotometricAugment()
    a1 = aug(x, torch.Generator().manual_seed(3))
    a2 = aug(x, torch.Generator().manual_seed(3))
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)  # seeded: reproducible training
    assert float(a1.min()) >= 0.0 and float(a1.max()) <= 1.0
    assert float((a1 - x).abs().mean()) > 0.02
    assert float(a1.mean((1, 2, 3)).std()) > 0.01  # exposure differs image to image
    blur = PhotometricAugment(gain=(1, 1), gamma=(1, 1), channel_gain=0, bias=0, noise_std=(0, 0), blur_prob=1.0)
    b = blur(x, torch.Generator().manual_seed(0))
    assert float(b.diff(dim=-1).abs().mean()) < 0.8 * float(x.diff(dim=-1).abs().mean())
    torch.testing.assert_close(b.mean(), x.mean(), atol=1e-2, rtol=0)


def test_typer_commands(trained, tmp_path):
    root, _ = trained
    app = typer.Typer()
    app.command("mapper")(train_mapper_command)
    app.command("reloc-head")(train_reloc_head_command)
    runner = CliRunner()
    ckpt = tmp_path / "cli_mapper.pt"
    res = runner.invoke(
        app,
        [
            *("mapper", "--data", str(root), "--sequences", "00", "--out", str(ckpt), "--epochs", "0"),
            *("--triplet-a", "1", "--triplet-b", "3", "--kf-translation-m", "1.0", "--no-variational"),
        ],
    )
    assert res.exit_code == 0, res.output
    mapper = load_mapper(ckpt)
    assert mapper.config.variational is False
    assert mapper.metadata["version"] in res.output

    head_path = tmp_path / "head.pt"
    res = runner.invoke(
        app,
        [
            *("reloc-head", "--data", str(root), "--sequence", "00", "--mapper", str(ckpt), "--out", str(head_path)),
            *("--steps", "20", "--kf-translation-m", "1.0"),
        ],
    )
    assert res.exit_code == 0, res.output
    head = load_reloc_head(head_path)
    assert head.metadata["mapper_version"] == mapper.metadata["version"]
    assert head.metadata["training_data"]["keyframe_frames"] == list(range(0, 40, 2))
    assert head.config.embedding_dim == 128


def _variant_drive(root: Path, base: str, name: str, n: int = 40, shift_m: float = 0.0) -> None:
    """Another render of ``base``'s drive: the same frames, darker and bluer (another light), its
    camera ``shift_m`` to the side (another lane)."""
    src, d = root / "sequences" / base, root / "sequences" / name
    (d / "image_2").mkdir(parents=True)
    for i in range(n):
        img = cv2.imread(str(src / "image_2" / f"{i:06d}.png")).astype(np.float32)
        img = img * np.array([0.9, 0.55, 0.45])  # BGR: the blue channel keeps the most
        cv2.imwrite(str(d / "image_2" / f"{i:06d}.png"), img.astype(np.uint8))
    write_calib(d / "calib.txt", KITTI_00_INTRINSICS.scaled(416, 128))
    write_times(d / "times.txt", np.arange(n) * 0.1)
    poses = make_pose(
        np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([np.full(n, shift_m), np.zeros(n), np.arange(n) * STEP_M], 1)
    )
    write_kitti_poses(root / "poses" / f"{name}.txt", poses)


def test_variants_feed_the_encoder_other_views_of_the_same_keyframes(tmp_path):
    from models.train.mapper import _triplet_batch, _variant_inputs, load_keyframes

    make_drive(tmp_path)
    _variant_drive(tmp_path, "00", "00_dusk")
    _variant_drive(tmp_path, "00", "00_lane", shift_m=2.6)
    conf = tiny_conf()
    data = load_keyframes(tmp_path, "00", conf, with_queries=True, variants=["00_dusk", "00_lane"])
    plain = load_keyframes(tmp_path, "00", conf, with_queries=True)
    assert data.variant_images is not None and data.variant_positions is not None
    assert data.variant_images.shape == (2, *data.images.shape)
    # the lane's keyframes are where its camera was, 2.6 m to the side of the same frames
    np.testing.assert_allclose(data.variant_positions[1] - data.positions, np.tile([2.6, 0, 0], (len(data.frames), 1)))
    # the variants' views of the query frames join the validation queries
    assert len(data.query_images) == 3 * len(plain.query_images) == len(data.query_positions)

    rows = triplets([data], 1, 3)
    rng = np.random.default_rng(0)
    x, pos = _variant_inputs([data], rows, 0.6, rng, "cpu")
    clean, clean_pos = _triplet_batch([data], rows, "cpu")
    replaced = (x - clean).abs().flatten(1).amax(1) > 0
    share = float(replaced.float().mean())
    assert 0.45 < share < 0.75, share  # about 60 % from a variant
    moved = (pos - clean_pos).norm(dim=1) > 1.0
    assert bool(moved.any()) and bool((moved <= replaced).all())  # only a variant's view moves
    x_none, _ = _variant_inputs([data], rows, 0.0, rng, "cpu")
    torch.testing.assert_close(x_none, clean)
    assert _variant_inputs([plain], rows, 0.6, rng, "cpu") is None


def test_the_place_loss_sees_each_first_keyframe_again_and_ignores_its_neighbours(tmp_path):
    from models.train.mapper import _place_ignore, _second_views, _triplet_batch, load_keyframes

    make_drive(tmp_path)
    make_drive(tmp_path, "01")
    _variant_drive(tmp_path, "00", "00_dusk")
    conf = tiny_conf()
    data = [load_keyframes(tmp_path, "00", conf, variants=["00_dusk"]), load_keyframes(tmp_path, "01", conf)]
    rows = np.array([[0, 0, 1, 3], [1, 0, 1, 3], [0, 2, 3, 5]])
    second = _second_views(data, rows, np.random.default_rng(0), "cpu")
    clean, _ = _triplet_batch(data, rows, "cpu")
    assert second.shape == (3, *clean.shape[1:])
    # drive 00's first keyframes are seen through its only variant; drive 01 has none
    torch.testing.assert_close(second[0], to_tensor(data[0].variant_images[0, 0:1])[0])
    torch.testing.assert_close(second[1], clean[1])
    torch.testing.assert_close(second[2], to_tensor(data[0].variant_images[0, 2:3])[0])
    gap = float(np.linalg.norm(data[0].positions[1] - data[0].positions[0]))  # one keyframe apart
    ignore = _place_ignore(data, rows, radius_m=2.5 * gap, device="cpu").numpy()
    assert ignore.shape == (3, 9) and not ignore[np.arange(3), np.arange(3)].any()  # never its own view

    # row 0 (drive 00, keyframe 0): keyframes 1 and 2 of drive 00 are near, 3 and 5 are not, and
    # drive 01's keyframes at the same coordinates are another place
    def near(row: int) -> set[tuple[int, int]]:  # (drive, keyframe) of the entries ignored for a row
        return {(int(rows[j % 3, 0]), int(rows[j % 3, 1 + j // 3])) for j in np.flatnonzero(ignore[row])}

    assert near(0) == {(0, 1), (0, 2)}
    assert near(1) == {(1, 1)}  # its own drive's neighbour; drive 00's keyframe 1 stays a negative


def test_training_with_variants_records_them_and_refuses_strangers(tmp_path):
    make_drive(tmp_path)
    _variant_drive(tmp_path, "00", "00_dusk")
    out = tmp_path / "m.pt"
    train_mapper(tiny_conf(epochs=2), tmp_path, ["00"], out, variants={"00": ["00_dusk"]})
    meta = read_mapper_checkpoint(out).metadata
    assert meta["training_data"]["variants"] == {"00": ["00_dusk"]}
    log = [json.loads(line) for line in out.with_name("m.log.jsonl").read_text().splitlines()]
    assert all(entry["train"]["place"] > 0 for entry in log)  # the cross-view place loss ran
    # with its weight at zero it does not run
    plain = tmp_path / "p.pt"
    train_mapper(tiny_conf(epochs=1, lambda_place=0.0), tmp_path, ["00"], plain, variants={"00": ["00_dusk"]})
    assert json.loads(plain.with_name("p.log.jsonl").read_text().splitlines()[0])["train"]["place"] == 0.0
    with pytest.raises(ConfigError, match="neither trained nor validated"):
        train_mapper(tiny_conf(epochs=1), tmp_path, ["00"], out, variants={"07": ["00_dusk"]})


def test_occluders_paint_flat_boxes_in_the_chosen_images():
    x = torch.full((64, 3, 32, 64), 0.5)
    gen = torch.Generator().manual_seed(0)
    y = PhotometricAugment(
        gain=(1.0, 1.0),
        gamma=(1.0, 1.0),
        channel_gain=0.0,
        bias=0.0,
        noise_std=(0.0, 0.0),
        blur_prob=0.0,
        occlusion_prob=0.5,
        occluders=1,
    )(x, gen)
    changed = (y != x).any(1)  # (B, H, W)
    hit = changed.flatten(1).any(1)
    assert 0.3 < float(hit.float().mean()) < 0.7
    for img, mask in zip(y[hit], changed[hit], strict=True):
        rows, cols = mask.any(1).nonzero(), mask.any(0).nonzero()
        box = mask[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
        assert bool(box.all())  # one solid rectangle
        assert rows.min() >= 32 * 0.3 - 1  # occluders stand on the street, not in the sky
        assert len(torch.unique(img[:, mask].T, dim=0)) == 1  # of one flat colour


def test_the_veil_pulls_chosen_images_towards_one_grey():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.random((64, 3, 16, 32)).astype(np.float32))
    plain = {"gain": (1.0, 1.0), "gamma": (1.0, 1.0), "channel_gain": 0.0, "bias": 0.0, "noise_std": (0.0, 0.0)}
    y = PhotometricAugment(**plain, blur_prob=0.0, veil_prob=0.5, veil_contrast=(0.5, 0.5))(
        x, torch.Generator().manual_seed(0)
    )
    veiled = (y - x).flatten(1).abs().amax(1) > 1e-6
    assert 0.3 < float(veiled.float().mean()) < 0.7
    # y = c x + (1 - c) g: the spread halves, and every pixel of an image moves towards one grey
    spread = y[veiled].flatten(1).std(1) / x[veiled].flatten(1).std(1)
    torch.testing.assert_close(spread, torch.full_like(spread, 0.5), atol=1e-4, rtol=0)
    grey = (y[veiled] - 0.5 * x[veiled]) / 0.5
    assert float((grey.flatten(1).amax(1) - grey.flatten(1).amin(1)).max()) < 1e-4
    torch.testing.assert_close(y[~veiled], x[~veiled])


def _turned(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R_y(yaw) R_x(pitch) R_z(roll), degrees, in the camera frame (x right, y down, z ahead)."""
    y, p, r = np.radians([yaw, pitch, roll])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return ry @ rx @ rz


def test_the_view_augment_shows_what_a_turned_and_zoomed_camera_would_see():
    from models.data.kitti import Intrinsics

    aug = ViewAugment(prob=1.0)
    w, h = 208, 64
    fx = w / (2 * aug.tan_half_fov)
    camera = Intrinsics(fx, fx, (w - 1) / 2, (h - 1) / 2, w, h)  # ViewAugment's: centred, square pixels
    x = to_tensor(ray_scene(camera))
    cases = [(4.0, -2.0, 1.0, 1.0), (0.0, 0.0, 0.0, 1.12), (-5.0, 2.5, -1.5, 1.1)]
    for yaw, pitch, roll, scale in cases:
        y = aug.warp(x, *(torch.tensor([v]) for v in (yaw, pitch, roll, scale)))
        zoomed = Intrinsics(fx * scale, fx * scale, camera.cx, camera.cy, w, h)
        truth = to_tensor(ray_scene(zoomed, _turned(yaw, pitch, roll)))
        # inside what the original saw (a zoom-in sees nothing new; a turn loses a margin)
        inner = (..., slice(h // 5, h - h // 5), slice(w // 6, w - w // 6))
        err, change = (float((a[inner] - truth[inner]).abs().mean()) for a in (y, x))
        assert err < 0.004 and change > 4 * err, (yaw, pitch, roll, scale)  # the test sees the change
    # no change at all is the identity
    same = aug.warp(x, *(torch.tensor([v]) for v in (0.0, 0.0, 0.0, 1.0)))
    torch.testing.assert_close(same, x, atol=1e-5, rtol=0)


def test_a_zoomed_out_view_fills_its_margin_as_the_services_resampling_does():
    from models.data.kitti import Intrinsics
    from models.views import to_camera

    w, h = 208, 64
    tan_h = ViewAugment().tan_half_fov
    fx = w / (2 * tan_h)
    camera = Intrinsics(fx, fx, (w - 1) / 2, (h - 1) / 2, w, h)
    x = to_tensor(ray_scene(camera))
    scale = torch.tensor([0.7])  # a wider view: the original fills its central 0.7
    zero = torch.tensor([0.0])
    border = ViewAugment(padding="border").warp(x, zero, zero, zero, scale)
    mirror = ViewAugment(padding="reflection").warp(x, zero, zero, zero, scale)
    # what the service makes of a lens narrower than the encoder's by as much: the same rays in
    # the middle, the same margin around them
    wide = Intrinsics(fx * 0.7, fx * 0.7, camera.cx, camera.cy, w, h)
    served = to_tensor(to_camera(ray_scene(camera), camera, wide))
    margin = (..., slice(h // 4, h - h // 4), slice(0, int(0.1 * w)))
    assert float((border[margin] - served[margin]).abs().mean()) < 0.02
    assert float((mirror[margin] - served[margin]).abs().mean()) > 0.05  # the test tells them apart
    with pytest.raises(ConfigError, match="padding"):
        MapperTrainConfig(view=ViewAugment(padding="zeros")).validate()


def test_the_view_augment_turns_its_share_of_the_images_and_no_more():
    x = torch.rand((200, 3, 16, 48), generator=torch.Generator().manual_seed(1))
    y = ViewAugment(prob=0.4)(x, torch.Generator().manual_seed(0))
    moved = (y - x).flatten(1).abs().amax(1) > 1e-4
    assert 0.3 < float(moved.float().mean()) < 0.5
    torch.testing.assert_close(y[~moved], x[~moved])
    assert ViewAugment()(x, torch.Generator()) is x  # off by default
    with pytest.raises(ConfigError, match="view augmentation"):
        MapperTrainConfig(view=ViewAugment(prob=1.5)).validate()
    with pytest.raises(ConfigError, match="focal_scale"):
        MapperTrainConfig(view=ViewAugment(focal_scale=(1.2, 0.9))).validate()


def test_a_variant_from_a_wider_camera_is_loaded_as_the_encoders_camera_sees_it(tmp_path):
    from models.data.synth.conditions import CameraRig
    from models.mapper import resize_images
    from models.train.mapper import load_keyframes
    from models.views import to_camera

    make_drive(tmp_path)
    _variant_drive(tmp_path, "00", "00_rig")
    wide = CameraRig(fov_deg=95).intrinsics(KITTI_00_INTRINSICS.scaled(416, 128))
    write_calib(tmp_path / "sequences" / "00_rig" / "calib.txt", wide)
    conf = tiny_conf()
    data = load_keyframes(tmp_path, "00", conf, variants=["00_rig"])
    assert data.variant_images is not None
    for j, f in enumerate(data.frames[:3]):
        raw = cv2.cvtColor(
            cv2.imread(str(tmp_path / "sequences" / "00_rig" / "image_2" / f"{f:06d}.png")), cv2.COLOR_BGR2RGB
        )
        expected = resize_images(to_camera(raw[None], wide), conf.model)[0]
        np.testing.assert_array_equal(data.variant_images[0, j], expected)
        assert np.abs(data.variant_images[0, j].astype(int) - resize_images(raw, conf.model)[0]).mean() > 5
    # the drive of our own camera comes in as it is
    base = cv2.cvtColor(
        cv2.imread(str(tmp_path / "sequences" / "00" / "image_2" / f"{data.frames[0]:06d}.png")), cv2.COLOR_BGR2RGB
    )
    np.testing.assert_array_equal(data.images[0], resize_images(base, conf.model)[0])
