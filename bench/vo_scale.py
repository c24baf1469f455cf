"""Where the VO's metric scale comes from, frame by frame, on the held-out KITTI-00-route drive.

    python -m bench.vo_scale [--weights DIR] [--frames N]

For every consecutive pair: the net's step length and the road-plane step length
(``models.epipolar.ground_scale``, from the refined essential matrix and the 1.65 m camera height),
each over the true step. Reported: median and 10th/90th percentiles of both ratios, the share of
moving frames where a road plane was found, and the same per 500-frame stretch.

Also the height above the road that the camera would have had on the route as KITTI's ground
truth gives it (before ``ride_on_ground``): where the ground truth's passes disagree, no one road
meets both, and a monocular scale cue would read 1.65 m over that height.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from bench._common import REPO, heldout_arguments
from models.train.default_weights import render_heldout


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--frames", type=int, default=None, help="first N frames only (default: all 4541)")
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "vo_scale.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)

    from models.data.kitti import KittiSequence, read_kitti_poses
    from models.data.synth.ground import CAMERA_HEIGHT_M, build_ground, route_centreline
    from models.epipolar import consistent_points, ground_scale, refine_essential
    from models.flow import downsample_flow
    from models.geometry import relative_pose
    from models.train.vo import load_grey_images
    from models.vo import VisualOdometry

    seq = KittiSequence.open(args.work, render_heldout(args.shared, args.work))
    vo = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="geometric")
    images = load_grey_images(seq, vo.image_size)
    n = min(args.frames or len(images), len(images))
    gt = seq.require_poses()[:n]
    intr = seq.intrinsics.scaled(*vo.image_size)
    true, net, road = np.zeros(n - 1), np.zeros(n - 1), np.full(n - 1, np.nan)
    for s in range(0, n - 1, 32):
        e = min(n - 1, s + 32)
        a, b = images[s:e], images[s + 1 : e + 1]
        fwd, bwd = vo.flow(a, b), vo.flow(b, a)
        vecs = vo.predict_vec(downsample_flow(fwd, vo.config.downsample), intr)
        for k, v in enumerate(vecs):
            i = s + k
            true[i] = np.linalg.norm(relative_pose(gt[i], gt[i + 1])[:3, 3])
            net[i] = np.linalg.norm(v[:3])
            p1, p2 = consistent_points(fwd[k], bwd[k], step=4)
            geo = refine_essential(p1, p2, intr, v)
            if geo is not None:
                scale = ground_scale(p1, p2, intr, geo[0], geo[1], net[i], CAMERA_HEIGHT_M)
                road[i] = np.nan if scale is None else scale
    moving = true > 0.1

    def stats(ratio: np.ndarray) -> dict[str, float]:
        r = ratio[moving & np.isfinite(ratio)]
        return {"median": float(np.median(r)), "p10": float(np.percentile(r, 10)), "p90": float(np.percentile(r, 90))}

    out: dict[str, object] = {
        "frames": n,
        "moving_frames": int(moving.sum()),
        "net_over_true": stats(net / true),
        "road_over_true": stats(road / true),
        "road_found_share": float(np.isfinite(road[moving]).mean()),
    }
    # the camera's height above the road on the route as the ground truth gives it
    route = read_kitti_poses(args.shared / "data" / "kitti00" / "KITTI_00_gt.txt")[:n]
    ground = build_ground(route, route_centreline(route))
    c = route[:, :3, 3]
    height = ground.ground_y(c[:, 0], c[:, 2]) - c[:, 1]
    out["raw_route_camera_height_m"] = {"min": float(height.min()), "max": float(height.max())}
    stretches = []
    print("| frames | net / true | road plane / true | road found | raw-route camera height m | 1.65 / height |")
    print("|---|---:|---:|---:|---:|---:|")
    for lo in range(0, n - 1, 500):
        sl = slice(lo, min(lo + 500, n - 1))
        m = moving[sl]
        row = {
            "frames": [lo, sl.stop],
            "net_over_true": float(np.median((net[sl] / true[sl])[m])),
            "road_over_true": float(np.nanmedian((road[sl] / true[sl])[m])),
            "road_found": float(np.isfinite(road[sl][m]).mean()),
            "raw_height_m": float(np.median(height[sl])),
        }
        stretches.append(row)
        print(
            f"| {lo}–{sl.stop} | {row['net_over_true']:.3f} | {row['road_over_true']:.3f} | {row['road_found']:.2f} "
            f"| {row['raw_height_m']:.2f} | {CAMERA_HEIGHT_M / row['raw_height_m']:.3f} |"
        )
    out["stretches"] = stretches
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2))
    print(json.dumps({k: v for k, v in out.items() if k != "stretches"}, indent=2))


if __name__ == "__main__":
    main()
