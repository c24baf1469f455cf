"""Geometric VO on the held-out route under other conditions (issue 11 §5's goal).

    python -m bench.vo_conditions [--conditions overcast,dusk,traffic] [--lane] [--vehicles] [--frames N]
                                  [--settle-road on|off|both] [--reject-moving on|off|both]
                                  [--calibrate-speed on|off|both]

The service's default VO (the bundled weights, ``geometric`` mode, ``dis-fine`` flow, the
speed smoother) runs over the held-out KITTI-00 route as ``bench.vo_accuracy`` renders it (the
base condition), then over the same route rendered under each condition. Those renders are
``bench.reloc_conditions``' (``render_variant``), cached in the same folders. Each row gives
t_err, r_err and ATE against the rendered truth, and the share of pairs whose length came from
the road plane. Issue 11 asks for t_err ≤ 1.5 % and r_err ≤ 0.006 deg/m under the base
condition and at least overcast and dusk. ``traffic`` is the test of moving objects. ``--lane``
adds the route driven in the lane 2.6 m to the left (``bench.reloc_conditions``' render),
about 1 m from the parked cars. ``--vehicles`` adds the route seen through the other
vehicles' cameras of ``bench.reloc_conditions`` (95, 115 and 60 degrees wide, 1.95, 1.2 and
2.3 m up, turned and pitched), each run with its mounting height, as its session would declare
it. ``--calibrate-speed both`` runs each sequence with the net's speeds scaled to the road's
where the net is far off the camera (``on``, the default; ``VisualOdometry._net_gain``) and
without (``off``).
``--settle-road both`` runs each sequence twice, with the road plane's points picked once at
the net's speed (``off``) and settled at the plane's own scale (``on``, the default;
``models.epipolar.settled_scale``), side by side in one run. ``--reject-moving both`` does the
same with the points no static point could be (``models.epipolar.moving_points``) left out of
the epipolar fit (``on``, the default) and kept (``off``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import REPO, command_line, heldout_arguments, machine, set_threads, write_json

GOAL = {"t_err_percent": 1.5, "r_err_deg_per_m": 0.006}
DEFAULT_CONDITIONS = "overcast,dusk,traffic"


def run_vo(
    weights: Path,
    root: Path,
    name: str,
    frames: int | None,
    settle_road: bool = True,
    reject_moving: bool = True,
    camera_height_m: float = 1.65,
    calibrate_speed: bool = True,
) -> dict[str, Any]:
    """The service's geometric VO over one rendered sequence, against its truth."""
    from models.data.kitti import KittiSequence
    from models.metrics import evaluate_odometry
    from models.train.vo import load_grey_images
    from models.vo import VisualOdometry

    seq = KittiSequence.open(root, name)
    n = min(frames or len(seq), len(seq))
    gt = seq.require_poses()[:n]
    vo = VisualOdometry.from_checkpoint(
        weights / "vo.pt",
        mode="geometric",
        settle_road=4 if settle_road else 0,
        reject_moving=reject_moving,
        camera_height_m=camera_height_m,
        calibrate_speed=calibrate_speed,
    )
    images = load_grey_images(seq, vo.image_size)[:n]
    intr = seq.intrinsics.scaled(*vo.image_size)
    t0 = time.perf_counter()
    traj = vo.run(images, intr, times=np.asarray(seq.times, dtype=np.float64)[:n])
    seconds = time.perf_counter() - t0
    r = evaluate_odometry(gt, traj)
    true_steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    steps = np.linalg.norm(np.diff(traj[:, :3, 3], axis=0), axis=1)
    return {
        **r.as_dict(),
        "length_ratio": float(steps.sum() / max(true_steps.sum(), 1e-9)),
        "frames": n,
        "geometric_share": vo.stats.geometric / max(vo.stats.pairs, 1),
        "batches_calibrated": vo.stats.calibrated,
        "ms_per_frame": 1000 * seconds / max(n - 1, 1),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument(
        "--conditions", default=DEFAULT_CONDITIONS, help=f"comma-separated (default {DEFAULT_CONDITIONS})"
    )
    parser.add_argument("--frames", type=int, default=None, help="first N frames only (default: all 4541)")
    parser.add_argument("--lane", action="store_true", help="also the route driven in the lane 2.6 m to the left")
    parser.add_argument(
        "--settle-road",
        choices=("on", "off", "both"),
        default="on",
        help="the road plane settled at its own scale (on, the default), picked once at the net's speed (off), "
        "or each sequence both ways",
    )
    parser.add_argument(
        "--reject-moving",
        choices=("on", "off", "both"),
        default="on",
        help="the points no static point could be left out of the epipolar fit (on, the default), kept (off), "
        "or each sequence both ways",
    )
    parser.add_argument(
        "--vehicles", action="store_true", help="also the route through the other vehicles' cameras, each at its height"
    )
    parser.add_argument(
        "--calibrate-speed",
        choices=("on", "off", "both"),
        default="on",
        help="the net's speeds scaled to the road's where the net is far off the camera (default on), not, or both",
    )
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "vo_conditions.json")
    args = parser.parse_args(argv)
    set_threads(2)

    from bench.reloc_conditions import VARIANTS, Variant, render_variant
    from models.data.synth.conditions import CONDITIONS
    from models.train.default_weights import render_heldout

    names = [c.strip() for c in args.conditions.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONDITIONS]
    if unknown:
        parser.error(f"unknown condition(s) {', '.join(unknown)}; choose from {', '.join(sorted(CONDITIONS))}")
    rows: dict[str, dict[str, Any]] = {}
    kitti_height = 1.65
    sequences = [("base", render_heldout(args.shared, args.work), kitti_height)]
    sequences += [
        (c, render_variant(args.shared, args.work, Variant(c, {"condition": c})), kitti_height) for c in names
    ]
    if args.lane:
        lane = next(v for v in VARIANTS if v.label.startswith("other lane"))
        sequences.append(("other lane", render_variant(args.shared, args.work, lane), kitti_height))
    if args.vehicles:
        for v in VARIANTS:
            if "fov_deg" in v.options:
                label = v.label.split(" (")[0]
                sequences.append((label, render_variant(args.shared, args.work, v), v.options["mount_height_m"]))
    ways = {"on": [True], "off": [False], "both": [False, True]}
    runs = [
        (label, name, height, s, m, c)
        for label, name, height in sequences
        for s in ways[args.settle_road]
        for m in ways[args.reject_moving]
        for c in ways[args.calibrate_speed]
    ]
    for seq_label, name, height, settle, reject, calibrate in runs:
        label = seq_label
        if args.settle_road == "both":
            label += f", road {'settled' if settle else 'once'}"
        if args.reject_moving == "both":
            label += f", moving {'rejected' if reject else 'kept'}"
        if args.calibrate_speed == "both":
            label += f", speed {'calibrated' if calibrate else 'as the net'}"
        rows[label] = run_vo(
            args.weights,
            args.work,
            name,
            args.frames,
            settle_road=settle,
            reject_moving=reject,
            camera_height_m=height,
            calibrate_speed=calibrate,
        )
        r = rows[label]
        print(
            f"{label:10s} t_err {r['t_err_percent']:.2f} %  r_err {r['r_err_deg_per_m']:.4f} deg/m  "
            f"ATE {r['ate_rmse_m']:.1f} m  length x{r['length_ratio']:.4f}  "
            f"road plane {100 * r['geometric_share']:.0f} %  calibrated {r['batches_calibrated']}  "
            f"{r['ms_per_frame']:.1f} ms/frame",
            flush=True,
        )
    payload = {
        "command": command_line("bench.vo_conditions", argv),
        "machine": machine(),
        "goal": GOAL,
        "rows": rows,
    }
    write_json(args.json, payload)
    print("\n| condition | t_err % | r_err deg/m | ATE m | length / true | goal met |")
    print("|---|---:|---:|---:|---:|---|")
    for label, r in rows.items():
        met = r["t_err_percent"] <= GOAL["t_err_percent"] and r["r_err_deg_per_m"] <= GOAL["r_err_deg_per_m"]
        print(
            f"| {label} | {r['t_err_percent']:.2f} | {r['r_err_deg_per_m']:.4f} | {r['ate_rmse_m']:.1f} "
            f"| {r['length_ratio']:.4f} | {'yes' if met else 'no'} |"
        )
    print(f"\njson: {args.json}")


if __name__ == "__main__":
    main()
