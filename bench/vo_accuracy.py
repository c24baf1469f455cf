"""VO accuracy on the held-out KITTI-00-route drive: every mode of the bundled weights and baselines.

    python -m bench.vo_accuracy [--frames N] [--weights DIR] [--geometric-only]

Rows, all on the same frames:

* the bundled VO in its three modes (net / hybrid / geometric, see models/vo.py), each fed
  the drive in batches of 32 with its timestamps, as the service is;
* the geometric mode's scale, one part taken away at a time: without measuring each step
  again on the road under the car (models.road); without admitting the road-plane lengths the
  net's gate refused where the drive's own speed agrees (models.speed); without both (the
  road plane ahead only, smoothed: the default before 21 December); and each pair's own
  scale, not smoothed (``--geometric-only`` stops here);
* "geometric on <flow> flow": the geometric mode on the flow the net was trained on;
* "hybrid, MAGSAC from scratch": the rotation of OpenCV's essential matrix fitted to the dense
  DIS flow by USAC_MAGSAC with no initial guess, the translation from the net;
* the classical baseline: ORB features + essential matrix (RANSAC) + recoverPose, frame to
  frame, with the translation scale from the ground truth.

Beside them: the paper's figures (Table 1, on its training sequence) for comparison.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from bench._common import REPO, heldout_arguments
from models.train.default_weights import render_heldout

PAPER = {"t_err_percent": 4.4016, "r_err_deg_per_m": 0.0176}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--frames", type=int, default=None, help="first N frames only (default: all 4541)")
    parser.add_argument(
        "--geometric-only", action="store_true", help="only the geometric rows: the default and its scale's baselines"
    )
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "vo_accuracy.json")
    parser.add_argument("--plot", type=Path, default=REPO / "runs" / "bench" / "vo_heldout.png")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)

    from models.baselines import orb_odometry
    from models.data.kitti import KittiSequence
    from models.epipolar import essential_from_flow
    from models.flow import downsample_flow
    from models.geometry import trajectory_from_relative
    from models.metrics import evaluate_odometry
    from models.plots import plot_trajectory
    from models.speed import SpeedSmoother
    from models.train.vo import load_grey_images
    from models.vo import EssentialGate, VisualOdometry, fuse_with_essential

    name = render_heldout(args.shared, args.work)
    seq = KittiSequence.open(args.work, name)
    n = min(args.frames or len(seq), len(seq))
    gt = seq.require_poses()[:n]
    times = np.asarray(seq.times, dtype=np.float64)[:n]
    rows: dict[str, dict[str, float]] = {}
    trajectories: dict[str, np.ndarray] = {}

    def record(label: str, traj: np.ndarray, seconds: float, extra: dict[str, float] | None = None) -> None:
        r = evaluate_odometry(gt, traj)
        rows[label] = {**r.as_dict(), "ms_per_frame": seconds / max(n - 1, 1) * 1000, **(extra or {})}
        trajectories[label] = traj
        print(f"{label:38s} {r.summary()}  {rows[label]['ms_per_frame']:.1f} ms/frame", flush=True)

    images: np.ndarray | None = None
    intr = None
    for mode in ("geometric",) if args.geometric_only else ("net", "hybrid", "geometric"):
        vo = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode=mode)  # type: ignore[arg-type]
        if images is None:
            images = load_grey_images(seq, vo.image_size)[:n]
            intr = seq.intrinsics.scaled(*vo.image_size)
        t0 = time.perf_counter()
        traj = vo.run(images, intr, times=times)
        record(
            f"ours, {mode}", traj, time.perf_counter() - t0, {"geometric_share": vo.stats.geometric / vo.stats.pairs}
        )
    assert images is not None and intr is not None

    # the scale's baselines: without the road under the car (models.road), without admitting the
    # road-plane lengths the net refused (models.speed.SpeedSmoother.admit), without both (the
    # default before 21 December), and each pair's own scale (neither, nor the smoothing)
    for label, kwargs in (
        ("geometric, without the road under the car", {"under_car": None}),
        ("geometric, without admitting refused road planes", {"smoother": SpeedSmoother(admit_refused=False)}),
        (
            "geometric, road plane ahead only (smoothed; before)",
            {"under_car": None, "smoother": SpeedSmoother(admit_refused=False)},
        ),
        ("geometric, scale per pair (not smoothed)", {"smoother": None}),
    ):
        vo = VisualOdometry(vo.model, mode="geometric", **kwargs)  # type: ignore[arg-type]
        t0 = time.perf_counter()
        traj = vo.run(images, intr, times=times)
        record(label, traj, time.perf_counter() - t0, {"geometric_share": vo.stats.geometric / vo.stats.pairs})
    if args.geometric_only:
        write_rows(args, n, rows)
        return

    # the geometric mode on the flow the net was trained on (half-resolution DIS): the flow
    # the geometry used before it moved to full-resolution DIS (models.vo.GEOMETRIC_FLOW)
    from models.flow import flow_from_key

    trained_on = vo.config.flow
    vo = VisualOdometry(vo.model, flow=flow_from_key(trained_on), mode="geometric")
    t0 = time.perf_counter()
    traj = vo.run(images, intr, times=times)
    record(
        f"geometric on {trained_on} flow",
        traj,
        time.perf_counter() - t0,
        {"geometric_share": vo.stats.geometric / vo.stats.pairs},
    )

    # hybrid with OpenCV's MAGSAC++ essential matrix from scratch (no initial guess from the net)
    vo = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="net")
    t0 = time.perf_counter()
    rel = np.empty((n - 1, 4, 4))
    used = 0
    for s in range(0, n - 1, 32):
        e = min(n - 1, s + 32)
        flow = vo.flow(images[s:e], images[s + 1 : e + 1])
        vecs = vo.predict_vec(downsample_flow(flow, vo.config.downsample), intr)
        for b, v in enumerate(vecs):
            rel[s + b], ok = fuse_with_essential(v, essential_from_flow(flow[b], intr), "hybrid", EssentialGate())
            used += int(ok)
    record(
        f"hybrid, MAGSAC++ from scratch, on {vo.flow.key} flow",
        trajectory_from_relative(rel),
        time.perf_counter() - t0,
        {"geometric_share": used / (n - 1)},
    )

    t0 = time.perf_counter()
    orb = orb_odometry(images, intr, gt)
    record(
        "ORB + E (RANSAC) + recoverPose, GT scale",
        orb.poses,
        time.perf_counter() - t0,
        {"failures": float(orb.failures)},
    )

    best = min((k for k in rows if k.startswith("ours")), key=lambda k: rows[k]["t_err_percent"])
    plot_trajectory(gt, trajectories[best], args.plot, title=f"held-out KITTI-00 route: {best}")
    write_rows(args, n, rows)
    print(f"plot: {args.plot}")


def write_rows(args: argparse.Namespace, n: int, rows: dict[str, dict[str, float]]) -> None:
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"frames": n, "rows": rows, "paper": PAPER}, indent=2))
    print(f"\n{n} frames of the held-out KITTI-00-route drive (416x128), 2 CPU threads\n")
    print("| method | t_err % | r_err deg/m | ATE m | ms/frame |")
    print("|---|---|---|---|---|")
    for label, r in rows.items():
        print(
            f"| {label} | {r['t_err_percent']:.2f} | {r['r_err_deg_per_m']:.4f} | {r['ate_rmse_m']:.2f} | "
            f"{r['ms_per_frame']:.1f} |"
        )
    print(
        f"| paper (Table 1, on its training sequence) | {PAPER['t_err_percent']} | {PAPER['r_err_deg_per_m']} | – | – |"
    )
    print(f"json: {args.json}")


if __name__ == "__main__":
    main()
