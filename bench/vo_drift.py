"""Where geometric VO's drift comes from, on the held-out KITTI-00 route.

    python -m bench.vo_drift [--frames 1500] [--photo-seed N] [--plain-flow] [--json runs/bench/vo_drift.json]

The service's default VO (bundled weights, ``geometric`` mode, fed in batches of 32 with its
timestamps) runs over the first ``--frames`` frames of the held-out route (or of another pass
of it, ``--photo-seed``: the same world and route with other exposure and noise). Each step's
relative pose is compared with the rendered truth:

* **rotation error per step**, per camera axis (x pitch, y yaw, z roll): its mean (the bias,
  which integrates linearly along a drive) and its spread (which integrates as a random walk),
  in millidegrees, and the orientation error of the composed trajectory along the drive;
* **translation direction error** per step, lateral and vertical, and how the yaw error goes
  with the lateral one (the small-baseline ambiguity of two views);
* **the ATE with one error source taken out at a time**: each step's rotation, or only its
  pitch and roll, or only its yaw, or its translation direction, or its length, replaced by the
  truth, the rest kept. What moves the ATE most is what to work on. An error source whose
  removal makes the ATE *worse* was cancelling another.

ATE is after one rigid alignment (no scale) over all frames, as in ``bench.vo_accuracy``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import REPO, command_line, heldout_arguments, machine, set_threads, write_json

AXES = ("pitch", "yaw", "roll")  # rotation about the camera's x, y and z


def ate(rel: np.ndarray, gt: np.ndarray) -> float:
    """RMS position error (m) of the composed steps ``rel`` after one rigid alignment onto ``gt``."""
    from models.geometry import trajectory_from_relative, umeyama_alignment

    p = trajectory_from_relative(rel)[:, :3, 3]
    R, t, _ = umeyama_alignment(p, gt[:, :3, 3], with_scale=False)
    return float(np.sqrt(np.mean(np.sum((p @ R.T + t - gt[:, :3, 3]) ** 2, axis=1))))


def step_errors(rel: np.ndarray, true_rel: np.ndarray) -> dict[str, np.ndarray]:
    """Per step: the rotation error (N, 3) rad as a rotation vector in the camera frame, the
    lateral and vertical angle errors (N,) rad of the translation direction, the relative length
    error (N,), and which steps move enough (> 0.3 m) for a direction to mean something."""
    from models.geometry import so3_log

    rot = np.array([so3_log(g[:3, :3].T @ r[:3, :3]) for r, g in zip(rel, true_rel, strict=True)])
    te, tg = rel[:, :3, 3], true_rel[:, :3, 3]
    lg = np.linalg.norm(tg, axis=1)
    moving = lg > 0.3
    lateral = np.arctan2(te[:, 0], te[:, 2]) - np.arctan2(tg[:, 0], tg[:, 2])
    vertical = np.arctan2(te[:, 1], te[:, 2]) - np.arctan2(tg[:, 1], tg[:, 2])
    length = (np.linalg.norm(te, axis=1) - lg) / np.maximum(lg, 1e-3)
    return {"rotation": rot, "lateral": lateral, "vertical": vertical, "length": length, "moving": moving}


def ablations(rel: np.ndarray, true_rel: np.ndarray, gt: np.ndarray, rot: np.ndarray) -> dict[str, float]:
    """The ATE with one error source replaced by the truth at a time."""
    from models.geometry import so3_exp

    def with_rotation_error(keep: list[int]) -> np.ndarray:
        out = rel.copy()
        for i in range(len(out)):
            e = np.zeros(3)
            e[keep] = rot[i, keep]
            out[i, :3, :3] = true_rel[i, :3, :3] @ so3_exp(e)
        return out

    true_dir, est_len = rel.copy(), np.linalg.norm(rel[:, :3, 3], axis=1, keepdims=True)
    tg = true_rel[:, :3, 3]
    lg = np.linalg.norm(tg, axis=1, keepdims=True)
    true_dir[:, :3, 3] = tg / np.maximum(lg, 1e-12) * est_len
    true_len = rel.copy()
    true_len[:, :3, 3] = rel[:, :3, 3] / np.maximum(est_len, 1e-12) * lg
    unbiased = rel.copy()
    bias = rot.mean(axis=0)
    for i in range(len(unbiased)):
        unbiased[i, :3, :3] = rel[i, :3, :3] @ so3_exp(-bias)
    return {
        "as estimated": ate(rel, gt),
        "rotation from the truth": ate(with_rotation_error([]), gt),
        "pitch and roll from the truth (yaw error kept)": ate(with_rotation_error([1]), gt),
        "yaw from the truth (pitch and roll errors kept)": ate(with_rotation_error([0, 2]), gt),
        "the mean rotation error (bias) taken out": ate(unbiased, gt),
        "translation direction from the truth": ate(true_dir, gt),
        "step length from the truth": ate(true_len, gt),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--frames", type=int, default=1500, help="the first N frames of the route (default 1500)")
    parser.add_argument(
        "--photo-seed", type=int, default=None, help="another pass: the exposure and noise of this seed"
    )
    parser.add_argument(
        "--plain-flow",
        action="store_true",
        help="fit the rotation to the plain flow, without the warp pass (models.flow.warp_refine; before 21 December)",
    )
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "vo_drift.json")
    args = parser.parse_args(argv)
    set_threads(2)

    from models.data.kitti import KittiSequence
    from models.geometry import so3_log, trajectory_from_relative
    from models.metrics import evaluate_odometry
    from models.train.default_weights import render_heldout
    from models.train.vo import load_grey_images
    from models.vo import VisualOdometry

    seq = KittiSequence.open(args.work, render_heldout(args.shared, args.work, photo_seed=args.photo_seed))
    n = min(args.frames, len(seq))
    gt = seq.require_poses()[:n]
    times = np.asarray(seq.times, dtype=np.float64)[:n]
    vo = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="geometric", warp_refine=not args.plain_flow)
    images = load_grey_images(seq, vo.image_size)[:n]
    intr = seq.intrinsics.scaled(*vo.image_size)
    t0 = time.perf_counter()
    rel = np.empty((n - 1, 4, 4))
    track = None
    for s in range(0, n - 1, 32):
        e = min(n - 1, s + 32)
        rel[s:e], track = vo.estimate_drive(images[s:e], images[s + 1 : e + 1], intr, times[s : e + 1], track)
    seconds = time.perf_counter() - t0
    true_rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    err = step_errors(rel, true_rel)
    rot_mdeg = np.degrees(err["rotation"]) * 1000
    m = err["moving"]
    traj = trajectory_from_relative(rel)
    along = {
        int(i): round(float(np.degrees(np.linalg.norm(so3_log(gt[i][:3, :3].T @ traj[i][:3, :3])))), 3)
        for i in range(0, n, max(n // 10, 1))
    }
    yaw_vs_lateral = float(np.polyfit(err["lateral"][m], err["rotation"][m, 1], 1)[0])
    odometry = evaluate_odometry(gt, traj)
    result: dict[str, Any] = {
        "sequence": seq.name,
        "frames": n,
        "warp_refine": not args.plain_flow,
        "t_err_percent": round(odometry.t_err_percent, 3),
        "r_err_deg_per_m": round(odometry.r_err_deg_per_m, 5),
        "rotation_error_mdeg_per_step": {
            a: {
                "mean": round(float(rot_mdeg[:, k].mean()), 3),
                # the mean's standard error were the steps independent: a mean within about two
                # of these of zero is the spread's wandering, not a bias
                "standard_error": round(float(rot_mdeg[:, k].std() / np.sqrt(n - 1)), 3),
                "std": round(float(rot_mdeg[:, k].std()), 2),
                "median_abs": round(float(np.median(np.abs(rot_mdeg[:, k]))), 2),
                "bias_over_the_drive_deg": round(float(rot_mdeg[:, k].sum() / 1000), 2),
                "random_walk_over_the_drive_deg": round(float(rot_mdeg[:, k].std() * np.sqrt(n - 1) / 1000), 2),
            }
            for k, a in enumerate(AXES)
        },
        "orientation_error_along_the_drive_deg": along,
        "direction_error_deg": {
            "lateral_mean": round(float(np.degrees(err["lateral"][m].mean())), 4),
            "lateral_std": round(float(np.degrees(err["lateral"][m].std())), 4),
            "vertical_mean": round(float(np.degrees(err["vertical"][m].mean())), 4),
            "vertical_std": round(float(np.degrees(err["vertical"][m].std())), 4),
        },
        "correlation_yaw_lateral": round(float(np.corrcoef(err["rotation"][m, 1], err["lateral"][m])[0, 1]), 3),
        "yaw_error_per_lateral_error": round(yaw_vs_lateral, 4),
        "length_error": {
            "median_abs": round(float(np.median(np.abs(err["length"][m]))), 4),
            "mean": round(float(err["length"][m].mean()), 4),
        },
        "ate_m_with_one_source_from_the_truth": {
            k: round(v, 3) for k, v in ablations(rel, true_rel, gt, err["rotation"]).items()
        },
        "ms_per_frame": round(seconds / max(n - 1, 1) * 1000, 1),
    }
    for key, value in result.items():
        print(f"{key}: {value}", flush=True)
    write_json(args.json, {"command": command_line("bench.vo_drift", argv), "machine": machine(), **result})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
