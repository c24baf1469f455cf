"""Moving-object rejection against the rendered truth (issue 11 §5).

    python -m bench.vo_moving [--condition traffic] [--frames 1500] [--every 3] [--sheet PNG]

Geometric VO leaves out of its epipolar fit the points that no static point could be
(``models.epipolar.moving_points``: off their epipolar line by more than 1 px, or meeting behind
the cameras). This benchmark scores that test against the truth: the held-out route is rendered
under ``--condition`` (``bench.reloc_conditions``' render, cached), and the renderer gives each
frame's pixels of moving cars and pedestrians (``RenderResult.moving``). For every ``--every``-th
pair of the first ``--frames``, with the service's flow and the bundled net's start:

* per consistent point, how many of the points on moving objects the test finds (recall), and how
  many of the points it flags truly move (precision), and the share of static points it flags;
* per pair, the fit's rotation error and translation-direction error against the rendered truth,
  with the moving points kept, rejected (the default), and taken out by the truth (the ceiling),
  over all pairs and over those where moving objects hold at least 5 % of the points.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import REPO, command_line, heldout_arguments, machine, set_threads, write_json

BUSY_SHARE = 0.05  # a pair whose consistent points are at least this much on moving objects


@dataclass
class Drive:
    """The held-out route under one condition: its frames and truth, the service's VO, and the
    renderer of the same world, route and time for the truth of what moves."""

    seq: Any
    poses: np.ndarray  # (N, 4, 4) the rendered truth
    vo: Any
    images: np.ndarray
    intrinsics: Any
    renderer: Any
    render_poses: np.ndarray

    @classmethod
    def open(cls, args: argparse.Namespace) -> Drive:
        from bench.reloc_conditions import Variant, render_variant
        from models.data.kitti import KittiSequence
        from models.data.synth.generate import drive_renderer
        from models.train.default_weights import HELDOUT_WORLD_SEED
        from models.train.vo import load_grey_images
        from models.vo import VisualOdometry

        name = render_variant(args.shared, args.work, Variant(args.condition, {"condition": args.condition}))
        seq = KittiSequence.open(args.work, name)
        vo = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="geometric")
        renderer, render_poses = drive_renderer(
            route=args.shared / "data" / "kitti00" / "KITTI_00_gt.txt",
            seed=HELDOUT_WORLD_SEED,
            condition=args.condition,
        )
        return cls(
            seq=seq,
            poses=seq.require_poses(),
            vo=vo,
            images=load_grey_images(seq, vo.image_size),
            intrinsics=seq.intrinsics.scaled(*vo.image_size),
            renderer=renderer,
            render_poses=render_poses,
        )

    def moving(self, i: int) -> np.ndarray:
        """Frame ``i``'s pixels (H, W) of moving cars and pedestrians, rendered again."""
        from models.data.synth.routes import FRAME_DT_S

        return np.asarray(self.renderer.render(self.render_poses[i], time_s=i * FRAME_DT_S).moving)


@dataclass
class PairTest:
    """One pair's consistent points, the net's start, and the test as the fit makes it: after
    ``REJECT_AFTER`` iterations from that start (``flagged`` None where that fit failed)."""

    frame: int
    p1: np.ndarray
    p2: np.ndarray
    start: np.ndarray
    flagged: np.ndarray | None


def pair_tests(drive: Drive, pairs: np.ndarray, batch: int = 16) -> Iterator[PairTest]:
    """The test on the pairs (frame i, i + 1) of ``pairs``, with the service's flow, warp pass and net."""
    from models.epipolar import REJECT_AFTER, consistent_points, moving_points, refine_essential, sampson_distances
    from models.flow import downsample_flow, forward_backward, warp_refine

    vo, intr = drive.vo, drive.intrinsics
    for s in range(0, len(pairs), batch):
        idx = pairs[s : s + batch]
        a = np.stack([drive.images[i] for i in idx])
        b = np.stack([drive.images[i + 1] for i in idx])
        flow, back = forward_backward(vo.flow, a, b)
        fit_flow, fit_back = warp_refine(vo.flow, a, b, flow, back)
        vecs = vo.predict_vec(downsample_flow(flow, vo.config.downsample), intr)
        for k, i in enumerate(idx):
            p1, p2 = consistent_points(fit_flow[k], fit_back[k], step=4)
            early = refine_essential(p1, p2, intr, vecs[k], iterations=REJECT_AFTER)
            flagged = None
            if early is not None:
                R, t, _ = early
                flagged = moving_points(p1, p2, intr, R, t, sampson_distances(p1, p2, intr, R, t))
            yield PairTest(int(i), p1, p2, vecs[k], flagged)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def measure(drive: Drive, frames: int, every: int) -> dict[str, Any]:
    from models.epipolar import refine_essential
    from models.geometry import rotation_angle

    intr, gt = drive.intrinsics, drive.poses
    pairs = np.arange(0, min(frames, len(drive.seq)) - 1, every)
    counts = {"moving": 0, "points": 0, "found": 0, "flagged": 0, "static_flagged": 0}
    errors: dict[str, list[tuple[float, float, float]]] = {"kept": [], "rejected": [], "truth": []}
    for pair in pair_tests(drive, pairs):
        i, p1, p2, flagged = pair.frame, pair.p1, pair.p2, pair.flagged
        T = np.linalg.inv(gt[i]) @ gt[i + 1]
        length = float(np.linalg.norm(T[:3, 3]))
        if flagged is None or length < 0.05:
            continue
        on_car = drive.moving(i)[p1[1].astype(int), p1[0].astype(int)]
        counts["points"] += len(on_car)
        counts["moving"] += int(on_car.sum())
        counts["found"] += int((flagged & on_car).sum())
        counts["flagged"] += int(flagged.sum())
        counts["static_flagged"] += int((flagged & ~on_car).sum())
        share = float(on_car.mean())
        for label, keep, reject in [
            ("kept", np.ones(len(on_car), bool), False),
            ("rejected", np.ones(len(on_car), bool), True),
            ("truth", ~on_car, False),
        ]:
            geo = refine_essential(p1[:, keep], p2[:, keep], intr, pair.start, reject_moving=reject)
            if geo is None:
                continue
            rot = float(np.degrees(rotation_angle(geo[0].T @ T[:3, :3])))
            errors[label].append((share, 1000 * rot, angle_deg(geo[1], T[:3, 3] / length)))
    static = counts["points"] - counts["moving"]
    detection = {
        "pairs": len(errors["kept"]),
        "moving_point_share": counts["moving"] / max(counts["points"], 1),
        "recall": counts["found"] / max(counts["moving"], 1),
        "precision": counts["found"] / max(counts["flagged"], 1),
        "static_flagged_share": counts["static_flagged"] / max(static, 1),
    }
    fits: dict[str, dict[str, float]] = {}
    for label, rows in errors.items():
        e = np.asarray(rows)
        busy = e[:, 0] >= BUSY_SHARE
        fits[label] = {
            "rotation_mdeg_median": float(np.median(e[:, 1])),
            "rotation_mdeg_mean": float(np.mean(e[:, 1])),
            "direction_deg_median": float(np.median(e[:, 2])),
            "busy_pairs": int(busy.sum()),
            "busy_rotation_mdeg_median": float(np.median(e[busy, 1])) if busy.any() else float("nan"),
            "busy_rotation_mdeg_mean": float(np.mean(e[busy, 1])) if busy.any() else float("nan"),
            "busy_direction_deg_median": float(np.median(e[busy, 2])) if busy.any() else float("nan"),
        }
    return {"detection": detection, "fits": fits}


def draw_sheet(drive: Drive, frames: list[int], out: Path) -> Path:
    """A picture of the test on ``frames``' pairs: the truth's moving pixels tinted red, each
    consistent point green where the fit keeps it and yellow where the test leaves it out."""
    import cv2

    rows = []
    for pair in pair_tests(drive, np.asarray(frames)):
        if pair.flagged is None:
            continue
        mask = drive.moving(pair.frame)
        picture = cv2.imread(str(drive.seq.image_paths[pair.frame]))
        picture[mask] = (0.6 * picture[mask] + [0, 0, 100]).astype(np.uint8)
        for (x, y), f in zip(pair.p1.T.astype(int), pair.flagged, strict=True):
            cv2.circle(picture, (int(x), int(y)), 1, (0, 255, 255) if f else (0, 140, 0), -1)
        h, w = picture.shape[:2]
        rows.append(cv2.resize(picture, (2 * w, 2 * h), interpolation=cv2.INTER_NEAREST))
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.vstack(rows), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--condition", default="traffic", help="a condition with moving objects (default traffic)")
    parser.add_argument("--frames", type=int, default=1500, help="the first N frames of the route (default 1500)")
    parser.add_argument("--every", type=int, default=3, help="every k-th pair (default 3)")
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "vo_moving.json")
    parser.add_argument("--sheet", type=Path, default=None, help="also draw the test on --sheet-frames' pairs here")
    parser.add_argument("--sheet-frames", default="530,800,1350", help="frames of the picture (default 530,800,1350)")
    args = parser.parse_args(argv)
    if args.frames < 2 or args.every < 1:
        parser.error("--frames must be at least 2 and --every at least 1")
    set_threads(2)
    from models.data.synth.conditions import CONDITIONS

    if args.condition not in CONDITIONS:
        parser.error(f"unknown condition {args.condition!r}; choose from {', '.join(sorted(CONDITIONS))}")
    drive = Drive.open(args)
    result = measure(drive, args.frames, args.every)
    write_json(args.json, {"command": command_line("bench.vo_moving", argv), "machine": machine(), **result})
    d = result["detection"]
    print(
        f"{d['pairs']} pairs; {100 * d['moving_point_share']:.1f} % of the consistent points on moving objects; "
        f"the test finds {100 * d['recall']:.1f} % of them, {100 * d['precision']:.1f} % of what it flags moves, "
        f"and it flags {100 * d['static_flagged_share']:.2f} % of the static points"
    )
    print(
        "\n| fit | rotation error, median / mean, mdeg | direction error, median, deg "
        "| busy pairs: rotation median / mean | busy: direction |"
    )
    print("|---|---:|---:|---:|---:|")
    for label, f in result["fits"].items():
        print(
            f"| {label} | {f['rotation_mdeg_median']:.2f} / {f['rotation_mdeg_mean']:.2f} | "
            f"{f['direction_deg_median']:.3f} | {f['busy_rotation_mdeg_median']:.2f} / "
            f"{f['busy_rotation_mdeg_mean']:.2f} ({f['busy_pairs']}) | {f['busy_direction_deg_median']:.3f} |"
        )
    print(f"\njson: {args.json}")
    if args.sheet is not None:
        frames = [int(f) for f in args.sheet_frames.split(",") if f.strip()]
        print(f"sheet: {draw_sheet(drive, frames, args.sheet)}")


if __name__ == "__main__":
    main()
