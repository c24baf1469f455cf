"""Geometric VO with its scale smoothed along the drive against each pair's own, on procedural drives.

    python -m bench.speed_smoothing [--seeds 71 72 73] [--frames 600]

``bench.vo_accuracy`` compares the two on the held-out KITTI-00 route, whose speed profile is a
real car's. This one renders procedural drives (``atdn synth``, world seeds outside the
training set 101-109, camera vibration and photometric variation on) whose speed profile is
the renderer's: cruise, slow-downs before turns, acceleration that switches on and off at
once. Each drive goes through the bundled VO in batches of 32 with its timestamps, once with
``models.speed.SpeedSmoother`` (the service default) and once with each pair's own road-plane
scale. Reported per drive: t_err, r_err, ATE, the median step-length error against the
truth, and the mean step-length error on turning steps (over 1 degree of yaw a frame) and on
the rest.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import DEFAULT_WEIGHTS, REPO, command_line, machine, set_threads, write_json


def _row(gt: np.ndarray, traj: np.ndarray) -> dict[str, float]:
    from models.geometry import rotation_angle
    from models.metrics import evaluate_odometry

    r = evaluate_odometry(gt, traj)
    rel_gt = np.linalg.inv(gt[:-1]) @ gt[1:]
    true = np.linalg.norm(rel_gt[:, :3, 3], axis=1)
    steps = np.linalg.norm(np.diff(traj[:, :3, 3], axis=0), axis=1)
    moving = true > 0.2
    err = np.log(np.maximum(steps[moving], 1e-9) / true[moving])
    turning = np.degrees([rotation_angle(T[:3, :3]) for T in rel_gt])[moving] > 1.0
    return {
        "t_err_percent": round(r.t_err_percent, 3),
        "r_err_deg_per_m": round(r.r_err_deg_per_m, 5),
        "ate_m": round(r.ate_rmse_m, 2),
        "step_error_median": round(float(np.median(np.abs(err))), 4),
        "step_bias_turning": round(float(err[turning].mean()), 4),
        "step_bias_straight": round(float(err[~turning].mean()), 4),
        "turning_share": round(float(turning.mean()), 3),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[71, 72, 73])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "speed_smoothing.json")
    args = parser.parse_args(argv)
    set_threads(2)

    from models.data.kitti import KittiSequence
    from models.data.synth.generate import generate_sequence
    from models.train.vo import load_grey_images
    from models.vo import VisualOdometry

    rows: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="atdn-bench-speed-") as tmp:
        for seed in args.seeds:
            root = Path(tmp) / str(seed)
            generate_sequence(
                root, "00", frames=args.frames, seed=seed, photometric=True, vibration=True, progress=False
            )
            seq = KittiSequence.open(root, "00")
            gt = seq.require_poses()
            model = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="geometric")
            images = load_grey_images(seq, model.image_size)
            intr = seq.intrinsics.scaled(*model.image_size)
            for label, vo in (
                ("smoothed", model),
                ("per pair", VisualOdometry(model.model, mode="geometric", smoother=None)),
            ):
                rows[f"seed {seed}, {label}"] = _row(gt, vo.run(images, intr, times=seq.times))
    payload = {"command": command_line("bench.speed_smoothing", argv), "machine": machine(), "rows": rows}
    write_json(args.json, {**payload, "frames": args.frames})
    print(f"procedural drives of {args.frames} frames, geometric VO, batches of 32\n")
    print("| drive, scale | t_err % | r_err deg/m | ATE m | step error median | step bias turning / straight |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, r in rows.items():
        print(
            f"| {label} | {r['t_err_percent']:.2f} | {r['r_err_deg_per_m']:.4f} | {r['ate_m']:.2f} | "
            f"{r['step_error_median']:.4f} | {r['step_bias_turning']:+.4f} / {r['step_bias_straight']:+.4f} |"
        )
    print(f"\njson: {args.json}")


if __name__ == "__main__":
    main()
