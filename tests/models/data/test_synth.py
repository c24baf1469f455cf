"""The synthetic street renderer: texture, geometry, determinism, clearance, ground, file layout.

Everything runs at small sizes on the CPU; worlds are built once per module.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from models.data.kitti import KITTI_00_INTRINSICS, KittiSequence, load_image, read_kitti_poses, write_kitti_poses
from models.data.synth.generate import generate_sequence
from models.data.synth.ground import CAMERA_HEIGHT_M
from models.data.synth.objects import polygon_distance
from models.data.synth.photometric import PhotometricModel
from models.data.synth.render import Renderer
from models.data.synth.routes import make_procedural_drive, make_procedural_route
from models.data.synth.street import BUILDING_CLEARANCE_M, MIN_OBJECT_CLEARANCE_M, Material
from models.data.synth.world import World
from models.errors import ConfigError, DataFormatError
from models.geometry import path_lengths, se3_inverse

KITTI00 = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "kitti00"
SIZE = (208, 64)


def _kitti_route() -> np.ndarray:
    gt = KITTI00 / "KITTI_00_gt.txt"
    if not gt.is_file():
        pytest.skip(f"shared KITTI-00 ground truth not found at {gt}")
    return read_kitti_poses(gt)[:400]


@pytest.fixture(scope="module")
def proc() -> tuple[np.ndarray, World]:
    route, streets = make_procedural_drive(1, 150)
    return route, World.build(route, 1, streets=streets)


@pytest.fixture(scope="module")
def kitti() -> tuple[np.ndarray, World]:
    route = _kitti_route()
    return route, World.build(route, 0)


def _grey(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def _median_abs_gradient(image: np.ndarray) -> float:
    g = _grey(image)
    return float(np.median(np.abs(np.concatenate([np.diff(g, axis=1).ravel(), np.diff(g, axis=0).ravel()]))))


# --------------------------------------------------------------------------- images


def test_rendered_frames_are_textured_not_flat(proc: tuple[np.ndarray, World]) -> None:
    """Texture shows in the median gradient, which object edges and paint cannot move.

    Measured at 208x64 over three procedural worlds and KITTI-00 frames 0-400 (every 10th
    frame): textured renders have a median |grey gradient| of 1.3-2.7 levels per pixel, the
    same renders with every texture replaced by its mean colour 0.0-0.11. Grey std is 29-42
    textured (26-41 flat): it only proves that there is a scene (sky, road, facades), so its
    threshold is well below both.
    """
    route, world = proc
    textured = Renderer(world, KITTI_00_INTRINSICS.scaled(*SIZE))
    flat = Renderer(world, KITTI_00_INTRINSICS.scaled(*SIZE), textures=False)
    for i in (0, 70, 140):
        img = textured.render(route[i]).image
        assert _grey(img).std() > 15.0
        assert _median_abs_gradient(img) > 0.8, f"frame {i} looks flat"
        assert _median_abs_gradient(flat.render(route[i]).image) < 0.5


def test_road_ahead_projects_onto_road_at_the_right_depth(proc: tuple[np.ndarray, World]) -> None:
    route, world = proc
    intr = KITTI_00_INTRINSICS.scaled(416, 128)
    renderer = Renderer(world, intr)
    s = path_lengths(route)
    checked = 0
    for i in range(0, 120, 15):
        j = int(np.searchsorted(s, s[i] + 10.0))
        x, z = route[j, 0, 3], route[j, 2, 3]
        point = np.array([x, float(world.ground_y(x, z)), z, 1.0])  # on the centreline, on the road
        cam = se3_inverse(route[i]) @ point
        u = intr.fx * cam[0] / cam[2] + intr.cx
        v = intr.fy * cam[1] / cam[2] + intr.cy
        assert 0 <= u < intr.width - 1 and 0 <= v < intr.height - 1
        res = renderer.render(route[i])
        c0, r0 = int(np.floor(u)), int(np.floor(v))
        mats = res.material[r0 : r0 + 2, c0 : c0 + 2]
        if (res.depth[r0 : r0 + 2, c0 : c0 + 2] < cam[2] - 0.5).any():
            continue  # a parked car or tree in front; not what this test is about
        assert np.isin(mats, [Material.ROAD, Material.MARKING]).all(), f"frame {i}: {mats}"
        # inverse depth is linear across the image of a plane: interpolate it bilinearly
        fu, fv = u - c0, v - r0
        inv = 1.0 / res.depth[r0 : r0 + 2, c0 : c0 + 2].astype(np.float64)
        inv_d = (inv[0, 0] * (1 - fu) + inv[0, 1] * fu) * (1 - fv) + (inv[1, 0] * (1 - fu) + inv[1, 1] * fu) * fv
        assert 1.0 / inv_d == pytest.approx(cam[2], rel=0.01)
        checked += 1
    assert checked >= 5


def test_ground_material_across_the_street(proc: tuple[np.ndarray, World]) -> None:
    route, world = proc
    T = route[50]
    right = T[:3, 0]
    for offset, expected in (
        (0.0, Material.ROAD),
        (1.8, Material.MARKING),
        (7.0, Material.SIDEWALK),
        (30.0, Material.GRASS),
    ):
        p = T[:3, 3] + offset * right
        got = world.ground_material(np.array([p[0]]), np.array([p[2]]))[0]
        if expected == Material.MARKING:  # the lane line is dashed
            assert got in (Material.MARKING, Material.ROAD)
        else:
            assert got == expected, f"{offset} m right of the car: {Material(got).name}"


def test_same_seed_is_bit_identical_and_other_seeds_differ() -> None:
    route = make_procedural_route(1, 40)
    intr = KITTI_00_INTRINSICS.scaled(*SIZE)
    a = Renderer(World.build(route, 1), intr).render(route[30]).image
    assert np.array_equal(a, Renderer(World.build(route, 1), intr).render(route[30]).image)
    b = Renderer(World.build(route, 2), intr).render(route[30]).image
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5.0
    assert np.array_equal(make_procedural_route(1, 40), route)
    assert not np.array_equal(make_procedural_route(2, 40), route)


# --------------------------------------------------------------------------- world


def _assert_clear(route: np.ndarray, world: World) -> None:
    xz = route[:, [0, 2], 3]
    # side streets (not driven) must stay free of buildings as well
    side = world.centreline.xz[~world.centreline.driven]
    assert world.objects
    for obj in world.objects:
        d = polygon_distance(obj.footprint, xz).min()
        assert d >= MIN_OBJECT_CLEARANCE_M, f"{obj.kind} {d:.2f} m from the route"
        if obj.kind == "building":
            assert d >= BUILDING_CLEARANCE_M, f"building {d:.2f} m from the route, on a sidewalk"
            assert polygon_distance(obj.footprint, side).min() >= BUILDING_CLEARANCE_M


def test_objects_keep_clear_of_a_procedural_route(proc: tuple[np.ndarray, World]) -> None:
    _assert_clear(*proc)
    kinds = {o.kind for o in proc[1].objects}
    assert kinds == {"building", "car", "pole", "tree"}
    assert (~proc[1].centreline.driven).any(), "no side streets at the junctions"


def test_objects_keep_clear_of_kitti00(kitti: tuple[np.ndarray, World]) -> None:
    _assert_clear(*kitti)


@pytest.mark.parametrize("which", ["proc", "kitti"])
def test_ground_is_camera_height_below_every_pose(which: str, request: pytest.FixtureRequest) -> None:
    route, world = request.getfixturevalue(which)
    c = route[:, :3, 3]
    err = c[:, 1] + CAMERA_HEIGHT_M - world.ground_y(c[:, 0], c[:, 2])
    assert np.abs(err).max() < 0.02


def test_procedural_route_moves_like_kitti() -> None:
    route = make_procedural_route(3, 1500)
    assert np.allclose(route[0], np.eye(4))
    steps = np.linalg.norm(np.diff(route[:, :3, 3], axis=0), axis=1)
    assert 0.6 < np.median(steps) < 1.1 and steps.max() < 1.4
    fwd = route[:, :3, 2]
    yaw_rate = np.degrees(np.abs(np.diff(np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 2]))))) * 10.0
    assert np.percentile(yaw_rate, 50) < 3.0 and 15.0 < yaw_rate.max() < 35.0
    xz = route[:, [0, 2], 3]
    far_apart = np.abs(np.arange(len(xz))[:, None] - np.arange(len(xz))[None]) > 200
    close = np.linalg.norm(xz[:, None] - xz[None], axis=-1) < 2.0
    assert (far_apart & close).any(), "no revisit in 1500 frames"


# --------------------------------------------------------------------------- files


def test_generated_sequence_reads_back(tmp_path: Path) -> None:
    seq_dir = generate_sequence(
        tmp_path, "05", frames=8, width=208, height=64, seed=4, photometric=True, workers=1, progress=False
    )
    assert seq_dir == tmp_path / "sequences" / "05"
    seq = KittiSequence.open(tmp_path, "05")
    want = KITTI_00_INTRINSICS.scaled(208, 64)
    assert (seq.intrinsics.width, seq.intrinsics.height) == (208, 64)
    assert np.allclose(
        [seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.cx, seq.intrinsics.cy],
        [want.fx, want.fy, want.cx, want.cy],
        rtol=1e-10,
    )
    assert len(seq) == 8
    assert np.allclose(seq.times, np.arange(8) * 0.1)
    assert np.allclose(seq.require_poses(), make_procedural_route(4, 8), atol=1e-6)
    assert not list((seq_dir / "image_2").glob("*.tmp"))


def test_route_file_is_driven_exactly_and_workers_agree(tmp_path: Path) -> None:
    route = make_procedural_route(5, 12)
    route_file = write_kitti_poses(tmp_path / "route.txt", route)
    one = generate_sequence(tmp_path / "a", route=route_file, frames=8, width=208, height=64, workers=1, progress=False)
    two = generate_sequence(tmp_path / "b", route=route_file, frames=8, width=208, height=64, workers=2, progress=False)
    seq = KittiSequence.open(tmp_path / "a", "00")
    assert np.allclose(seq.require_poses(), route[:8], atol=1e-6)
    for name in ("000000.png", "000007.png"):
        assert np.array_equal(cv2.imread(str(one / "image_2" / name)), cv2.imread(str(two / "image_2" / name)))
    # the file holds the render itself, in RGB order once read back
    direct = Renderer(World.build(route[:8], 0), seq.intrinsics).render(route[7]).image
    assert np.array_equal(load_image(seq.image_paths[7]), direct)


def test_photometric_revisit_changes_only_the_camera(proc: tuple[np.ndarray, World]) -> None:
    """Another photo seed re-drives the same street with other exposure and noise."""
    route, world = proc
    radiance = Renderer(world, KITTI_00_INTRINSICS.scaled(*SIZE)).render(route[20]).radiance
    a = PhotometricModel.for_sequence(6, len(route))
    b = PhotometricModel.for_sequence(9, len(route))
    ia, ib = a.apply(radiance, 20).astype(float), b.apply(radiance, 20).astype(float)
    assert np.array_equal(a.apply(radiance, 20), a.apply(radiance, 20))
    assert np.abs(ia - ib).mean() > 1.0  # another exposure and noise
    assert np.corrcoef(ia.ravel(), ib.ravel())[0, 1] > 0.9  # of the same street
    # a frame's gain does not depend on how long the sequence is
    assert np.allclose(PhotometricModel.for_sequence(6, 30).gains, a.gains[:30])
    assert (a.gains > 0.3).all() and (a.gains < 3.0).all()


def test_bad_inputs_raise_clear_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad_route.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 2 3\n")
    with pytest.raises(DataFormatError, match=r"bad_route\.txt:2"):
        generate_sequence(tmp_path / "out", route=bad, progress=False)
    good = write_kitti_poses(tmp_path / "route.txt", make_procedural_route(0, 5))
    with pytest.raises(ConfigError, match="5 poses"):
        generate_sequence(tmp_path / "out", route=good, frames=6, progress=False)
    with pytest.raises(ConfigError):
        generate_sequence(tmp_path / "out", width=0, progress=False)
    assert not (tmp_path / "out" / "poses").exists()


def test_the_camera_rides_on_the_road_where_kitti00_passes_disagree_in_height() -> None:
    from models.data.synth.generate import ride_on_ground
    from models.data.synth.ground import build_ground, route_centreline

    if not (KITTI00 / "KITTI_00_gt.txt").is_file():
        pytest.skip(f"shared KITTI-00 ground truth not found at {KITTI00}")
    gt = read_kitti_poses(KITTI00 / "KITTI_00_gt.txt")
    ground = build_ground(gt, route_centreline(gt))
    c = gt[:, :3, 3]
    before = ground.ground_y(c[:, 0], c[:, 2]) - c[:, 1]
    assert np.abs(before - CAMERA_HEIGHT_M).max() > 0.5  # the revisits the route cannot meet
    ridden = ride_on_ground(gt, ground)
    r = ridden[:, :3, 3]
    after = ground.ground_y(r[:, 0], r[:, 2]) - r[:, 1]
    assert np.abs(after - CAMERA_HEIGHT_M).max() < 0.012  # free_m, and a little in the blend
    # only the height moves, and only where the route and the road disagree
    np.testing.assert_array_equal(ridden[:, :, [0, 1, 2]], gt[:, :, [0, 1, 2]])
    np.testing.assert_array_equal(ridden[:, [0, 2], 3], gt[:, [0, 2], 3])
    kept = np.abs(before - CAMERA_HEIGHT_M) < 0.01
    np.testing.assert_array_equal(ridden[kept], gt[kept])
    assert kept.mean() > 0.5
    # and the road stays a road: no step between frames beyond the ground truth's own
    assert np.abs(np.diff(r[:, 1])).max() < np.abs(np.diff(c[:, 1])).max() + 0.05
