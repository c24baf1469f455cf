"""Where the map's error is left after loop closure: VO's rotation or its step lengths.

    python -m bench.drift_sources [--shared ../shared]

A diagnostic, not a service figure. Geometric VO runs over the held-out KITTI-00 route (the
bundled weights, the service's default flow); its keyframes are chosen as the service chooses
them. The pose graph then gets loop edges made from the **truth** (every revisit keyframe, as
``bench.shared_map`` defines a revisit, with a given recall, each with a verified edge's noise
and sigmas), so the loop stage is not what is measured. The same graph is solved four times:

1. on VO's own odometry (its step lengths smoothed along the drive, ``models.speed``);
2. on the same VO with each pair's own road-plane scale, not smoothed (the baseline);
3. on VO's odometry with each frame's step length replaced by the true one (VO's rotation and
   direction kept);
4. on VO's odometry with each frame's rotation replaced by the true one (VO's step kept).

The ATE of each, after one rigid alignment, says which of VO's errors the loops leave behind.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import REPO, command_line, heldout_arguments, machine, set_threads, write_json

EDGE_NOISE_M = 0.03  # the accepted loop edges' median error measured by bench.shared_map is 2.5-4 cm
EDGE_NOISE_RAD = 0.0015


def truth_loops(gt_kf: np.ndarray, frames: np.ndarray, recall: float, seed: int) -> list[Any]:
    """Loop edges from the truth between each revisit keyframe and the earlier pass it revisits."""
    from bench.shared_map import revisit_pairs
    from models.geometry import make_pose, se3_inverse, so3_exp
    from models.loops import LoopConfig
    from models.posegraph import GraphEdge

    rng = np.random.default_rng(seed)
    conf = LoopConfig()
    edges = []
    for j, i in revisit_pairs(gt_kf, frames).items():
        if rng.random() >= recall:
            continue
        T = se3_inverse(gt_kf[i]) @ gt_kf[j]
        noise = make_pose(so3_exp(rng.normal(0.0, EDGE_NOISE_RAD, 3)), rng.normal(0.0, EDGE_NOISE_M, 3))
        edges.append(GraphEdge("loop", i, j, T @ noise, conf.edge_sigmas(float(np.linalg.norm(T[:3, 3])))))
    return edges


def solve(raw_kf: np.ndarray, loops: list[Any], gt_kf: np.ndarray) -> dict[str, float]:
    """ATE of the keyframes before and after the service's pose graph (its odometry sigmas, GNC)."""
    from app.services.mapbuilder import odometry_edge
    from models.metrics import ate_rmse
    from models.posegraph import PoseGraphConfig, optimise_pose_graph

    n = len(raw_kf)
    odometry = [odometry_edge(a, a + 1, raw_kf[a], raw_kf[a + 1]) for a in range(n - 1)]
    res = optimise_pose_graph({j: raw_kf[j] for j in range(n)}, odometry + loops, [0], PoseGraphConfig("gnc"))
    after = np.stack([res.poses[j] for j in range(n)])
    return {
        "ate_vo_alone_m": round(ate_rmse(gt_kf, raw_kf), 2),
        "ate_after_loops_m": round(ate_rmse(gt_kf, after), 2),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--recall", type=float, default=0.75, help="share of revisit keyframes given a loop edge")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "drift_sources.json")
    args = parser.parse_args(argv)
    set_threads(2)

    from models.data.kitti import KittiSequence
    from models.geometry import trajectory_from_relative
    from models.keyframes import KeyframeConfig, select_keyframes
    from models.train.default_weights import render_heldout
    from models.train.vo import load_grey_images
    from models.vo import VisualOdometry

    seq = KittiSequence.open(args.work, render_heldout(args.shared, args.work))
    gt = seq.require_poses()
    vo = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="geometric")
    images, intr = load_grey_images(seq, vo.image_size), seq.intrinsics.scaled(*vo.image_size)
    t0 = time.perf_counter()
    traj = vo.run(images, intr, times=seq.times)
    vo_seconds = time.perf_counter() - t0
    kf = select_keyframes(traj, conf=KeyframeConfig())
    loops = truth_loops(gt[kf], kf, args.recall, args.seed)

    rel_gt = np.linalg.inv(gt[:-1]) @ gt[1:]
    rel = np.linalg.inv(traj[:-1]) @ traj[1:]
    true_len = np.linalg.norm(rel_gt[:, :3, 3], axis=1)
    vo_len = np.maximum(np.linalg.norm(rel[:, :3, 3], axis=1), 1e-9)
    true_speed = rel.copy()
    true_speed[:, :3, 3] *= (true_len / vo_len)[:, None]
    true_rotation = rel.copy()
    true_rotation[:, :3, :3] = rel_gt[:, :3, :3]

    # the baseline of the smoothing along the drive: each pair's own road-plane scale
    per_pair = VisualOdometry(vo.model, mode="geometric", smoother=None)
    traj_pp = per_pair.run(images, intr, times=seq.times)

    rows = {
        "VO as it is": solve(traj[kf], loops, gt[kf]),
        "VO with each pair's own scale (not smoothed over time)": solve(traj_pp[kf], loops, gt[kf]),
        "VO with the true step lengths": solve(trajectory_from_relative(true_speed)[kf], loops, gt[kf]),
        "VO with the true rotations": solve(trajectory_from_relative(true_rotation)[kf], loops, gt[kf]),
    }
    payload = {
        "command": command_line("bench.drift_sources", argv),
        "machine": machine(),
        "frames": len(seq),
        "keyframes": len(kf),
        "loop_edges_from_truth": len(loops),
        "recall": args.recall,
        "vo_flow": vo.flow.key,
        "vo_seconds": round(vo_seconds, 1),
        "rows": rows,
    }
    write_json(args.json, payload)
    print(f"{len(kf)} keyframes, {len(loops)} loop edges from the truth (recall {args.recall})\n")
    print("| odometry | ATE, VO alone | ATE after loop closure |")
    print("|---|---:|---:|")
    for label, r in rows.items():
        print(f"| {label} | {r['ate_vo_alone_m']:.2f} m | {r['ate_after_loops_m']:.2f} m |")
    print(f"\njson: {args.json}")


if __name__ == "__main__":
    main()
