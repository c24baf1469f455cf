"""Conditions of the renderer and the camera rig: each condition changes what it says it does,
the base condition changes nothing, the rig's poses and intrinsics are the ones written.

Small renders (208x64) of one sunny procedural world, built once for the module.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from models.data.kitti import KITTI_00_INTRINSICS, KittiSequence, load_image, read_calib, read_kitti_poses
from models.data.synth.conditions import BASE, CONDITIONS, CameraRig, Condition, get_condition
from models.data.synth.generate import drive_renderer, generate_sequence
from models.data.synth.ground import CAMERA_HEIGHT_M, ST_SUN
from models.data.synth.render import Renderer, RenderResult
from models.data.synth.routes import FRAME_DT_S, make_procedural_drive
from models.data.synth.street import Material
from models.data.synth.world import World
from models.errors import ConfigError

SEED = 1  # a sunny world (its sky draws no overcast): shadows to soften
SIZE = (208, 64)
FRAMES = 120
INTR = KITTI_00_INTRINSICS.scaled(*SIZE)


@pytest.fixture(scope="module")
def drive() -> tuple[np.ndarray, World]:
    route, streets = make_procedural_drive(SEED, FRAMES)
    return route, World.build(route, SEED, streets=streets)


_WORLDS: dict[tuple[int, Condition], World] = {}


def _world(base: World, condition: Condition | str) -> World:
    """``base`` under ``condition``, built once per module."""
    cond = get_condition(condition) if isinstance(condition, str) else condition
    key = (id(base), cond)
    if key not in _WORLDS:
        _WORLDS[key] = base.with_condition(cond)
    return _WORLDS[key]


def _render(
    drive: tuple[np.ndarray, World], condition: Condition | str, frame: int, time_s: float | None = None
) -> RenderResult:
    route, base = drive
    t = frame * FRAME_DT_S if time_s is None else time_s
    return Renderer(_world(base, condition), INTR).render(route[frame], time_s=t)


def _grey(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


# --------------------------------------------------------------------------- base


def test_base_condition_changes_nothing(drive: tuple[np.ndarray, World], tmp_path: Path) -> None:
    route, base = drive
    assert base.with_condition(BASE) is base
    assert base.with_condition(Condition(name="renamed base")) is base
    assert get_condition("base").is_base
    plain = Renderer(base, INTR).render(route[40]).image
    streets = make_procedural_drive(SEED, FRAMES)[1]
    again = World.build(route, SEED, streets=streets, condition=BASE)
    assert np.array_equal(plain, Renderer(again, INTR).render(route[40]).image)
    # the files too, named or left out, and with the rig's defaults spelled out
    a = generate_sequence(tmp_path / "a", frames=3, width=64, height=32, seed=2, workers=1, progress=False)
    b = generate_sequence(
        tmp_path / "b",
        frames=3,
        width=64,
        height=32,
        seed=2,
        workers=1,
        progress=False,
        condition="base",
        lateral_offset_m=0.0,
        camera_yaw_deg=0.0,
        camera_pitch_deg=0.0,
        mount_height_m=CAMERA_HEIGHT_M,
    )
    for rel in ("image_2/000000.png", "image_2/000002.png", "calib.txt", "times.txt", "../../poses/00.txt"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


@pytest.mark.parametrize("name", [n for n in CONDITIONS if n != "base"])
def test_every_condition_renders_a_different_image_of_the_same_street(
    drive: tuple[np.ndarray, World], name: str
) -> None:
    base, cond = _render(drive, "base", 40), _render(drive, name, 40)
    assert cond.image.shape == base.image.shape and np.isfinite(cond.radiance).all()
    assert np.abs(cond.image.astype(int) - base.image.astype(int)).mean() > 1.0
    # the same world: the buildings stand where they stood (traffic may hide a few of them)
    building = base.material == Material.BUILDING
    assert (cond.material[building] == Material.BUILDING).mean() > 0.9


# --------------------------------------------------------------------------- light and weather


def _local_contrast(result: RenderResult, mask: np.ndarray) -> float:
    """Mean |difference| of the radiance's grey between horizontal neighbours both in ``mask``."""
    grey = result.radiance @ np.array([0.299, 0.587, 0.114], np.float32)
    pair = mask[:, 1:] & mask[:, :-1]
    return float(np.abs(np.diff(grey, axis=1))[pair].mean())


def test_fog_lowers_contrast_with_distance(drive: tuple[np.ndarray, World]) -> None:
    """Measured over frames 0-110: contrast beyond 100 m falls to 0.26-0.49 of the base's,
    within 8 m it stays at 0.92-1.29 of it."""
    for frame in (10, 60, 110):
        base, fog = _render(drive, "base", frame), _render(drive, "fog", frame)
        far = np.isfinite(base.depth) & (base.depth > 100.0)
        near = base.depth < 8.0
        assert far.sum() > 50 and near.sum() > 100
        far_ratio = _local_contrast(fog, far) / _local_contrast(base, far)
        near_ratio = _local_contrast(fog, near) / _local_contrast(base, near)
        assert far_ratio < 0.55 and near_ratio > 0.8, (frame, far_ratio, near_ratio)


def test_dusk_is_dark_and_the_headlights_light_the_road_ahead(drive: tuple[np.ndarray, World]) -> None:
    """Measured over frames 0-110: dusk's mean grey is 0.25-0.43 of the base's (0.16 without any
    lamp); the headlights make the road 4-15 m ahead 1.6-3.2 times as bright."""
    dusk = get_condition("dusk")
    W = SIZE[0]
    ratios = []
    for frame in (10, 100, 60):
        base, night = _render(drive, "base", frame), _render(drive, dusk, frame)
        dark = _render(drive, dataclasses.replace(dusk, headlights=0.0), frame)
        ratios.append(_grey(night.image).mean() / _grey(base.image).mean())
        cols = np.zeros(night.depth.shape, bool)
        cols[:, W // 3 : 2 * W // 3] = True
        road = np.isin(night.material, [Material.ROAD, Material.MARKING])
        ahead = cols & road & (night.depth > 4) & (night.depth < 15)
        assert ahead.sum() > 100
        assert _grey(night.image)[ahead].mean() > 1.3 * _grey(dark.image)[ahead].mean()
    # the street lights are lit: they light the ground around them, and their heads glow
    unlit = _render(drive, dataclasses.replace(dusk, street_lights=0.0), 60)
    ground = np.isin(night.material, [Material.ROAD, Material.MARKING, Material.SIDEWALK, Material.CURB])
    assert _grey(night.image)[ground].mean() > 1.2 * _grey(unlit.image)[ground].mean()
    poles = night.material == Material.POLE
    assert night.image[poles].max() > unlit.image[poles].max() + 40
    assert max(ratios) < 0.55 and np.mean(ratios) < 0.45, ratios


def test_overcast_softens_the_shadows(drive: tuple[np.ndarray, World]) -> None:
    """Lit over shadowed road, under the base world's shadow map: 1.67-1.85 in sunlight (frames
    30 and 110), 1.04-1.15 under the overcast sky."""
    route, world = drive
    for frame in (30, 110):
        base, grey = _render(drive, "base", frame), _render(drive, "overcast", frame)
        T = route[frame]
        v, u = np.nonzero(base.material == Material.ROAD)
        rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(len(u))], 1)
        pts = T[:3, 3] + (rays * base.depth[v, u][:, None]) @ T[:3, :3].T
        sun = world.ground.street_at(pts[:, 0], pts[:, 2])[:, ST_SUN]
        lit, shade = sun > 0.95, sun < 0.05
        assert lit.sum() > 100 and shade.sum() > 100, "no shadows on the road to compare"

        contrast = [
            abs(float(np.log(g[lit].mean() / g[shade].mean())))
            for g in (_grey(base.image)[v, u], _grey(grey.image)[v, u])
        ]
        assert contrast[0] > np.log(1.5)
        assert contrast[1] < 0.4 * contrast[0]
    # and the sky is a flat grey: little colour, little spread
    sky = ~np.isfinite(grey.depth)
    rgb = grey.image[sky].astype(float)
    assert (rgb.max(1) - rgb.min(1)).mean() < 12 and rgb.std(0).max() < 0.5 * base.image[sky].std(0).max()


def test_morning_and_evening_move_the_sun_and_warm_the_light(drive: tuple[np.ndarray, World]) -> None:
    _, base_world = drive
    base = _render(drive, "base", 40)
    for name in ("morning", "evening"):
        world = _world(base_world, name)
        assert np.degrees(np.arcsin(-world.sky.sun[1])) == pytest.approx(CONDITIONS[name].sun_elevation_deg)
        # the shadows are baked again for the new sun
        assert not np.array_equal(world.ground.street[..., ST_SUN], base_world.ground.street[..., ST_SUN])
        np.testing.assert_array_equal(world.ground.height, base_world.ground.height)
    solid = np.isfinite(base.depth)

    def warmth(image: np.ndarray) -> float:
        rgb = image[solid].astype(float) + 1.0
        return float((rgb[:, 0] / rgb[:, 2]).mean())

    assert warmth(_render(drive, "evening", 40).image) > 1.15 * warmth(base.image)


def test_rain_wets_the_road_and_falls_from_frame_to_frame(drive: tuple[np.ndarray, World]) -> None:
    """Measured: the road 3-8 m ahead is 0.76-0.86 of the base's grey (frames 0-100), the far
    road, which mirrors the sky, about as bright; the whole image has 0.55-0.67 of its contrast."""
    for frame in (10, 40):
        base, rain = _render(drive, "base", frame), _render(drive, "rain", frame)
        road = (base.material == Material.ROAD) & (base.depth > 3.0) & (base.depth < 10.0)
        assert road.sum() > 200
        assert _grey(rain.image)[road].mean() < 0.9 * _grey(base.image)[road].mean()
        assert _grey(rain.image).std() < 0.75 * _grey(base.image).std()
    # the streaks are the frame's own: another time, other streaks; the same time, the same
    later = _render(drive, "rain", 40, time_s=40 * FRAME_DT_S + 0.1)
    assert np.abs(later.image.astype(int) - rain.image.astype(int)).max() > 10
    assert np.array_equal(_render(drive, "rain", 40).image, rain.image)
    assert np.array_equal(_render(drive, "base", 40, time_s=9.0).image, base.image)


# --------------------------------------------------------------------------- seasons


def _green_excess(rgb: np.ndarray) -> float:
    """Mean of G - (R + B) / 2 over (N, 3) pixels, in levels."""
    rgb = rgb.astype(float)
    return float((rgb[:, 1] - 0.5 * (rgb[:, 0] + rgb[:, 2])).mean())


def test_winter_whitens_the_roadside_and_bares_the_trees(drive: tuple[np.ndarray, World]) -> None:
    """Measured over frames 0-110: verge and sidewalk 1.23-1.82 times as bright as the base's, the
    grass no longer green; 53-64 % of the tree pixels are left (the rest is sky and houses seen
    through the twigs)."""
    for frame in (10, 100):
        base, winter = _render(drive, "base", frame), _render(drive, "winter", frame)
        verge = np.isin(base.material, [Material.GRASS, Material.SIDEWALK]) & (base.depth < 40.0)
        assert verge.sum() > 300
        assert _grey(winter.image)[verge].mean() > 1.2 * _grey(base.image)[verge].mean()
        # the grass is white, not green
        grass = base.material == Material.GRASS
        assert _green_excess(base.image[grass]) > 4.0 and _green_excess(winter.image[grass]) < 1.0
        # the road itself is cleared: it changes far less than the verge
        road = (base.material == Material.ROAD) & (base.depth < 15.0)
        assert _grey(winter.image)[road].mean() < 0.8 * _grey(winter.image)[verge].mean()
        trees = (base.material == Material.TREE).sum()
        assert trees > 500 and (winter.material == Material.TREE).sum() < 0.75 * trees


def test_autumn_colours_the_foliage(drive: tuple[np.ndarray, World]) -> None:
    """Measured over frames 0-110: red over green of the crowns 1.0-1.19 in autumn, 0.70-0.80 in summer."""
    for frame in (10, 60):
        base, autumn = _render(drive, "base", frame), _render(drive, "autumn", frame)
        crowns = (base.material == Material.TREE) & (autumn.material == Material.TREE)
        assert crowns.sum() > 500
        summer, fall = base.image[crowns].astype(float), autumn.image[crowns].astype(float)
        assert fall[:, 0].mean() / fall[:, 1].mean() > 1.3 * summer[:, 0].mean() / summer[:, 1].mean()


# --------------------------------------------------------------------------- traffic


def test_traffic_moves_parked_cars_and_drives_past(drive: tuple[np.ndarray, World]) -> None:
    route, base_world = drive
    world = _world(base_world, "traffic")
    kinds = [o.kind for o in base_world.objects]
    cars = [o for o in base_world.objects if o.kind == "car"]
    kept = [o for o in world.objects if o.kind == "car"]
    assert 0 < len(kept) < len(cars)
    # everything else stays put, in order
    assert [o.kind for o in world.objects if o.kind != "car"] == [k for k in kinds if k != "car"]
    others = [o for o in base_world.objects if o.kind != "car"]
    for a, b in zip(others, [o for o in world.objects if o.kind != "car"], strict=True):
        np.testing.assert_array_equal(a.footprint, b.footprint)
        np.testing.assert_array_equal(
            base_world.primitives.centre[list(a.primitives)], world.primitives.centre[list(b.primitives)]
        )
    old_centres = np.array([o.footprint.mean(0) for o in cars])
    moved = [np.linalg.norm(old_centres - o.footprint.mean(0), axis=1).min() for o in kept]
    assert max(moved) > 0.7 and min(moved) < 1e-9  # some moved along the curb, some did not

    traffic = world.traffic
    assert traffic is not None
    assert set(np.unique(traffic.kind)) == {0, 1}  # cars and pedestrians
    # positions are a function of time: the same time twice is the same, a frame later a short step
    a, b = traffic.primitives_at(4.0), traffic.primitives_at(4.0)
    np.testing.assert_array_equal(a.centre, b.centre)
    ids0, x0, z0, *_ = traffic.positions_at(4.0)
    ids1, x1, z1, *_ = traffic.positions_at(4.0 + FRAME_DT_S)
    both, i0, i1 = np.intersect1d(ids0, ids1, return_indices=True)
    assert len(both) > 10
    step = np.hypot(x1[i1] - x0[i0], z1[i1] - z0[i0])
    speed = traffic.lanes.speed[traffic.lane[both]]
    np.testing.assert_allclose(step, speed * FRAME_DT_S, rtol=0.05, atol=0.01)
    # nothing comes within reach of the camera car
    cams = route[:, [0, 2], 3]
    for i in range(0, FRAMES, 3):
        _, x, z, _, _ = traffic.positions_at(i * FRAME_DT_S)
        if len(x):
            assert np.hypot(x - cams[i, 0], z - cams[i, 1]).min() > 1.8

    # the render: moving objects appear, the static background agrees
    seen_person = False
    for frame in (40, 70):
        plain, busy = _render(drive, "base", frame), _render(drive, "traffic", frame)
        differs = np.abs(plain.image.astype(int) - busy.image.astype(int)).max(2) > 8
        assert 0.005 < differs.mean() < 0.5
        static = (plain.material == Material.BUILDING) & (busy.material == Material.BUILDING)
        assert (~differs[static]).mean() > 0.95
        seen_person |= bool((busy.material == Material.PERSON).any())
        # the truth of what moves: the pedestrians, cars where the base has none, nothing static
        assert not plain.moving.any() and busy.moving.any()
        assert busy.moving[busy.material == Material.PERSON].all()
        assert not busy.moving[static].any() and not busy.moving[busy.material == Material.SKY].any()
        later = Renderer(world, INTR).render(route[frame], time_s=frame * FRAME_DT_S + 1.0)
        assert not np.array_equal(later.image, busy.image)  # same camera, a second later: traffic moved
    assert seen_person


def test_conditions_combine_and_every_worker_renders_the_same_frames(tmp_path: Path) -> None:
    both = get_condition("dusk+traffic")
    assert both.name == "dusk+traffic" and both.traffic and both.headlights == 1.0
    assert both.sun_colour == CONDITIONS["dusk"].sun_colour and not both.is_base
    rainy = get_condition("winter+rain")
    assert rainy.snow == 1.0 and rainy.wet == 1.0 and rainy.ambient == CONDITIONS["rain"].ambient  # the later wins
    with pytest.raises(ConfigError, match="'hail'"):
        get_condition("rain+hail")
    # per-frame traffic and rain depend on the frame's time only, not on which worker renders it
    kw = {"frames": 4, "width": 64, "height": 32, "seed": 5, "progress": False, "condition": "dusk+traffic+rain"}
    one = generate_sequence(tmp_path / "one", workers=1, **kw)
    two = generate_sequence(tmp_path / "two", workers=2, **kw)
    for i in range(4):
        assert (one / "image_2" / f"{i:06d}.png").read_bytes() == (two / "image_2" / f"{i:06d}.png").read_bytes()
    # the drive's renderer and poses, for a frame's other truths, render the frames written
    renderer, poses = drive_renderer(**{k: v for k, v in kw.items() if k not in ("progress",)})
    np.testing.assert_allclose(poses[:, :3, :], read_kitti_poses(tmp_path / "one" / "poses" / "00.txt")[:, :3, :])
    again = renderer.render(poses[2], time_s=2 * FRAME_DT_S)
    assert np.array_equal(again.image, load_image(one / "image_2" / "000002.png"))


# --------------------------------------------------------------------------- the camera rig


def _sequence(root: Path, **rig: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    seq_dir = generate_sequence(root, frames=6, width=96, height=32, seed=3, workers=1, progress=False, **rig)
    return read_kitti_poses(root / "poses" / "00.txt"), read_calib(seq_dir / "calib.txt")


def test_the_rig_is_what_the_pose_file_and_calib_say(tmp_path: Path) -> None:
    car, calib0 = _sequence(tmp_path / "car")
    cam, calib = _sequence(
        tmp_path / "rig",
        lateral_offset_m=3.5,
        camera_yaw_deg=12.0,
        camera_pitch_deg=-4.0,
        mount_height_m=2.4,
        fov_deg=100.0,
    )
    # sideways by exactly 3.5 m, horizontally, to the right of the car's heading
    fwd = car[:, :3, 2]
    right = np.stack([fwd[:, 2], -fwd[:, 0]], 1) / np.hypot(fwd[:, 2], fwd[:, 0])[:, None]
    np.testing.assert_allclose(cam[:, [0, 2], 3] - car[:, [0, 2], 3], 3.5 * right, atol=1e-6)
    # up by the change of mount height (plus how the road rises over 3.5 m: under a centimetre)
    route, streets = make_procedural_drive(3, 6)
    world = World.build(route, 3, streets=streets)
    above = world.ground_y(cam[:, 0, 3], cam[:, 2, 3]) - cam[:, 1, 3]
    np.testing.assert_allclose(above, 2.4, atol=0.02)
    rise = world.ground_y(cam[:, 0, 3], cam[:, 2, 3]) - world.ground_y(car[:, 0, 3], car[:, 2, 3])
    np.testing.assert_allclose(cam[:, 1, 3], car[:, 1, 3] + rise - (2.4 - CAMERA_HEIGHT_M), atol=1e-6)
    # turned right by 12 degrees about the car's down axis, then up by -4 about the camera's x
    y, p = np.radians(12.0), np.radians(-4.0)
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    np.testing.assert_allclose(cam[:, :3, :3], car[:, :3, :3] @ Ry @ Rx, atol=1e-8)
    # a 100 degree horizontal field of view: fx = W / (2 tan 50), pixels keep their aspect
    fx = 96 / (2 * np.tan(np.radians(50.0)))
    K0, K = calib0["P2"][:, :3], calib["P2"][:, :3]
    np.testing.assert_allclose(K[0, 0], fx, rtol=1e-9)
    np.testing.assert_allclose(K[1, 1], K0[1, 1] * fx / K0[0, 0], rtol=1e-9)
    np.testing.assert_allclose(K[:2, 2], K0[:2, 2], rtol=1e-12)
    # and each image is what that camera saw
    seq = KittiSequence.open(tmp_path / "rig", "00")
    assert seq.intrinsics.fx == pytest.approx(fx)
    rig = CameraRig(lateral_offset_m=3.5, yaw_deg=12.0, pitch_deg=-4.0, height_m=2.4, fov_deg=100.0)
    cams = rig.apply(route, world)
    np.testing.assert_allclose(cams, cam, atol=1e-6)
    direct = Renderer(world, seq.intrinsics, rig=rig).render(cams[5], time_s=5 * FRAME_DT_S)
    assert np.array_equal(load_image(seq.image_paths[5]), direct.image)


def test_each_rig_option_alone(tmp_path: Path) -> None:
    car, calib0 = _sequence(tmp_path / "car")
    for option, value in (("camera_yaw_deg", -30.0), ("camera_pitch_deg", 6.0), ("mount_height_m", 1.2)):
        cam, calib = _sequence(tmp_path / option, **{option: value})
        np.testing.assert_array_equal(calib["P2"], calib0["P2"])
        np.testing.assert_allclose(cam[:, [0, 2], 3], car[:, [0, 2], 3], atol=1e-9)
        if option == "mount_height_m":
            np.testing.assert_allclose(cam[:, 1, 3], car[:, 1, 3] - (value - CAMERA_HEIGHT_M), atol=1e-9)
            np.testing.assert_allclose(cam[:, :3, :3], car[:, :3, :3], atol=1e-9)
        else:
            rel = np.einsum("nji,njk->nik", car[:, :3, :3], cam[:, :3, :3])  # R_car_camera per frame
            angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
            np.testing.assert_allclose(angle, abs(value), atol=1e-5)


def test_the_headlights_follow_the_car_not_the_camera(drive: tuple[np.ndarray, World]) -> None:
    """A camera turned 30 degrees right sees the lit road on its left, where the car points."""
    route, base = drive
    world = _world(base, "dusk")
    rig = CameraRig(yaw_deg=30.0)
    pose = rig.apply(route, world)[40]
    W = SIZE[0]

    def left_over_right(result: RenderResult) -> float:
        g = _grey(result.image)
        road = np.isin(result.material, [Material.ROAD, Material.MARKING]) & (result.depth < 20.0)
        left, right = road.copy(), road.copy()
        left[:, W // 2 :] = False
        right[:, : W // 2] = False
        return float(g[left].mean() / g[right].mean())

    on_car = Renderer(world, INTR, rig=rig).render(pose)
    on_camera = Renderer(world, INTR).render(pose)  # as if the lamps turned with the camera
    assert left_over_right(on_car) > 1.3 * left_over_right(on_camera)


def test_a_condition_and_another_lane_combine(tmp_path: Path) -> None:
    seq = generate_sequence(
        tmp_path,
        frames=4,
        width=96,
        height=32,
        seed=3,
        workers=1,
        progress=False,
        condition="fog",
        lateral_offset_m=-3.5,
    )
    poses = read_kitti_poses(tmp_path / "poses" / "00.txt")
    car = make_procedural_drive(3, 4)[0]
    assert np.allclose(np.hypot(*(poses[:, [0, 2], 3] - car[:, [0, 2], 3]).T), 3.5, atol=1e-6)
    assert len(list((seq / "image_2").glob("*.png"))) == 4


# --------------------------------------------------------------------------- bad input


def test_bad_conditions_and_rigs_are_refused_clearly(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown condition 'snowstorm'") as err:
        generate_sequence(tmp_path / "out", frames=2, condition="snowstorm", progress=False)
    for name in CONDITIONS:
        assert name in str(err.value)
    for bad, match in (
        ({"mount_height_m": -1.0}, "mount height"),
        ({"mount_height_m": 0.0}, "mount height"),
        ({"fov_deg": 20.0}, "fov"),
        ({"fov_deg": 150.0}, "fov"),
        ({"fov_deg": 5.0}, "fov"),
        ({"camera_yaw_deg": float("nan")}, "yaw"),
    ):
        with pytest.raises(ConfigError, match=match):
            generate_sequence(tmp_path / "out", frames=2, progress=False, **bad)
    assert not (tmp_path / "out").exists()
    assert CameraRig(fov_deg=20.5).fov_deg == 20.5


def test_the_synth_command_takes_the_options(tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from models.cli import synth

    app = typer.Typer()
    app.command()(synth)
    app.command("other")(lambda: None)  # two commands, so that typer keeps the command name
    bad = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "x"), "--condition", "nope"])
    assert isinstance(bad.exception, ConfigError) and "dusk" in str(bad.exception)
    args = ["synth", "--out", str(tmp_path / "y"), "--frames", "2", "--width", "64", "--height", "32", "--workers", "1"]
    opts = [
        "--condition",
        "winter",
        "--lateral-offset",
        "1.5",
        "--camera-yaw",
        "5",
        "--mount-height",
        "2",
        "--fov",
        "90",
    ]
    ok = CliRunner().invoke(app, args + opts)
    assert ok.exit_code == 0, ok.output
    K = read_calib(tmp_path / "y" / "sequences" / "00" / "calib.txt")["P2"]
    assert K[0, 0] == pytest.approx(64 / 2.0)  # tan(45 degrees) = 1
    car = make_procedural_drive(0, 2)[0]
    cam = read_kitti_poses(tmp_path / "y" / "poses" / "00.txt")
    assert np.allclose(np.hypot(*(cam[:, [0, 2], 3] - car[:, [0, 2], 3]).T), 1.5, atol=1e-6)
