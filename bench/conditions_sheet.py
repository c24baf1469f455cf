"""A contact sheet of the renderer's conditions: one frame of the held-out drive under each.

    python -m bench.conditions_sheet [--shared ../shared] [--out docs/conditions.png] [--frame N]

The held-out drive is the one ``make weights`` measures on (``render_heldout``): the KITTI-00
ground-truth route with world seed ``HELDOUT_WORLD_SEED``, the camera riding on the road. The
world is built once; every condition is applied to it (``World.with_condition``, which is what
``atdn synth --condition`` does), and the camera-rig variants (another lane, another vehicle)
drive the base world. Each tile is the render itself at 416x128 (no photometric variation),
labelled with the ``atdn synth`` options that give it. Prints the render time of each tile.

The held-out world's own sky is an overcast one (``Sky.random`` draws one world in five so), so
its base and overcast tiles look much alike; ``tests/models/data/test_conditions.py`` checks the
overcast condition's soft shadows on a sunny world.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]

# (label, condition, rig options): every condition, then the rig variants and one combination
VARIANTS: list[tuple[str, str, dict[str, float]]] = [
    ("base", "base", {}),
    ("--condition morning", "morning", {}),
    ("--condition evening", "evening", {}),
    ("--condition dusk", "dusk", {}),
    ("--condition overcast", "overcast", {}),
    ("--condition fog", "fog", {}),
    ("--condition rain", "rain", {}),
    ("--condition autumn", "autumn", {}),
    ("--condition winter", "winter", {}),
    ("--condition traffic", "traffic", {}),
    ("--lateral-offset 2.6", "base", {"lateral_offset_m": 2.6}),
    ("--camera-yaw 20", "base", {"yaw_deg": 20.0}),
    ("--camera-pitch -6", "base", {"pitch_deg": -6.0}),
    ("--mount-height 3.0", "base", {"height_m": 3.0}),
    ("--fov 110", "base", {"fov_deg": 110.0}),
    ("--condition fog --lateral-offset -2.6", "fog", {"lateral_offset_m": -2.6}),
]
LABEL_PX = 18


def render_sheet(shared: Path, frame: int, width: int = 416, height: int = 128, columns: int = 4) -> np.ndarray:
    """The sheet as an (rows * (height + label), columns * width, 3) uint8 RGB image."""
    from models.data.kitti import KITTI_00_INTRINSICS, read_kitti_poses
    from models.data.synth.conditions import CameraRig, get_condition
    from models.data.synth.generate import ride_on_ground
    from models.data.synth.render import Renderer
    from models.data.synth.routes import FRAME_DT_S
    from models.data.synth.world import World
    from models.train.default_weights import HELDOUT_WORLD_SEED

    route = read_kitti_poses(shared / "data" / "kitti00" / "KITTI_00_gt.txt")
    if not 0 <= frame < len(route):
        sys.exit(f"--frame {frame} is outside the route's {len(route)} frames")
    base = World.build(route, HELDOUT_WORLD_SEED)
    poses = ride_on_ground(route, base)
    worlds: dict[str, World] = {"base": base}
    tiles = []
    for label, name, rig_options in VARIANTS:
        rig = CameraRig(**rig_options)
        if name not in worlds or rig.lateral_offset_m:
            # moving traffic keeps clear of the camera where it really drives
            worlds[name] = base.with_condition(get_condition(name), camera_xz=rig.camera_xz(route))
        world = worlds[name]
        cam = rig.apply(poses, world)
        renderer = Renderer(world, rig.intrinsics(KITTI_00_INTRINSICS.scaled(width, height)), rig=rig)
        t0 = time.perf_counter()
        image = renderer.render(cam[frame], time_s=frame * FRAME_DT_S).image
        print(f"{label:40s} {1000 * (time.perf_counter() - t0):6.1f} ms", flush=True)
        strip = np.full((LABEL_PX, width, 3), 24, np.uint8)
        cv2.putText(strip, label, (4, LABEL_PX - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (235, 235, 235), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([strip, image]))
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[r : r + columns], axis=1) for r in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared", help="the shared folder (../shared)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "conditions.png")
    parser.add_argument("--frame", type=int, default=1020, help="frame of the held-out drive to show")
    args = parser.parse_args(argv)
    if not (args.shared / "data" / "kitti00" / "KITTI_00_gt.txt").is_file():
        sys.exit(f"{args.shared}/data/kitti00/KITTI_00_gt.txt not found (pass --shared)")
    sheet = render_sheet(args.shared, args.frame)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), np.ascontiguousarray(sheet[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        sys.exit(f"could not write {args.out}")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
