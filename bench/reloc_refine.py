"""Relocalization's VO refinement: what each cheaper option costs the refined pose, against the truth.

Loose relocalization (§3.1) finds the nearest keyframe by its embedding and refines the
keyframe's pose by VO between the keyframe image and the query. That one pair's flow both ways
is most of a query's time (BENCHMARKS §7). This benchmark refines the same queries with several
VO settings, interleaved query by query so that the machine's drift falls on all of them alike,
and scores each refined pose against the rendered truth.

The map is the held-out route's keyframes (every 1.5 m / 5 degrees of true motion) with their
true poses and images. The queries are an even spread of the revisit pass (another exposure and
noise) and of the same route driven in another lane, 2.6 m to the left
(``bench.reloc_conditions``' variant), and with ``--traffic`` of the route driven in traffic.
Each query's keyframe is the encoder's top-1; queries
whose top-1 is more than 5 m from the truth are counted, not refined (the retrieval is the same
for every option).

    python -m bench.reloc_refine [--queries 300] [--pairs-only] [--traffic]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import REPO, command_line, heldout_arguments, machine, set_threads, write_json


@dataclass(frozen=True)
class Option:
    """One refinement setting of the service's geometric VO."""

    label: str
    flow: str = "dis-fine"
    warp_refine: bool = True
    mirror_tta: bool = True
    # "vo": the drive's VO on one pair (the net's guess, its gates); "pairs": the service's
    # refinement (models.loops.pair_motion: MAGSAC from scratch, the road's scale with no
    # prior, else a second keyframe's direction, else the rotation alone)
    geometry: str = "vo"
    fb_check: bool = True  # pairs: the flow both ways, or forward only (LoopConfig.fb_check)
    reject_moving: bool = False  # pairs: LoopConfig.reject_moving


OPTIONS = [
    Option("dis-fine, warp pass, mirror (the ingest default)"),
    Option("dis-fine, plain flow, mirror", warp_refine=False),
    Option("dis-fine, plain flow, no mirror", warp_refine=False, mirror_tta=False),
    Option("dis-medium, plain flow, mirror", flow="dis-medium", warp_refine=False),
    Option("pair geometry, two keyframes (the service now)", warp_refine=False, geometry="pairs"),
    Option("pair geometry, moving points rejected", warp_refine=False, geometry="pairs", reject_moving=True),
    Option("pair geometry, forward flow only", warp_refine=False, geometry="pairs", fb_check=False),
    Option("pair geometry, dis-medium both ways", flow="dis-medium", warp_refine=False, geometry="pairs"),
]


def pose_errors(est: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Position error (m) and rotation error (degrees) of one 4x4 pose against the truth."""
    d = np.linalg.inv(truth) @ est
    cos = np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(est[:3, 3] - truth[:3, 3])), float(np.degrees(np.arccos(cos)))


def summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if not len(a):
        return {"median": float("nan"), "p90": float("nan")}
    return {"median": round(float(np.median(a)), 4), "p90": round(float(np.percentile(a, 90)), 4)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--queries", type=int, default=300, help="queries of each query drive (evenly spread)")
    parser.add_argument("--pairs-only", action="store_true", help="only the options of the service's pair geometry")
    parser.add_argument(
        "--traffic",
        action="store_true",
        help="also queries from the route driven in traffic (moving cars, parked ones moved)",
    )
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "reloc_refine.json")
    args = parser.parse_args(argv)
    options = [o for o in OPTIONS if o.geometry == "pairs" or not args.pairs_only]
    set_threads(2)

    from bench.reloc_conditions import VARIANTS, Variant, render_variant
    from models.data.kitti import KittiSequence, load_image
    from models.flow import flow_from_key
    from models.keyframes import select_keyframes
    from models.mapper import embed_images, load_mapper
    from models.reloc import BruteForceIndex
    from models.train.default_weights import render_heldout
    from models.vo import VisualOdometry

    size = (416, 128)
    base = KittiSequence.open(args.work, render_heldout(args.shared, args.work))
    poses = base.require_poses()
    kf = select_keyframes(poses)
    kf_images = np.stack([load_image(base.image_paths[i], size) for i in kf])
    encoder = load_mapper(args.weights / "mapper.pt")
    index = BruteForceIndex(embed_images(encoder, kf_images))
    intr = base.intrinsics.scaled(*size)

    from models.loops import RELOC_PAIR_CONFIG, pair_motion
    from models.reloc import KeyframeSet, LooseRelocConfig, relocalize_loose

    keyframes = KeyframeSet(poses=poses[kf], embeddings=index.embeddings, images=kf_images)
    methods: dict[str, dict[str, int]] = {}  # the service's refinements: how each query was refined

    def refiner(o: Option) -> Any:
        if o.geometry == "pairs":
            flow = flow_from_key(o.flow)
            counts = methods.setdefault(o.label, {})

            pair_conf = dataclasses.replace(RELOC_PAIR_CONFIG, fb_check=o.fb_check, reject_moving=o.reject_moving)

            def motion(kf_id: int, a: np.ndarray, b: np.ndarray, *, equalized: bool = False) -> Any:
                return pair_motion(flow, a, b, intr, 1.65, conf=pair_conf, equalized=equalized)

            def refined(k: int, q_image: np.ndarray, q_embedding: np.ndarray) -> np.ndarray:
                r = relocalize_loose(
                    keyframes,
                    query_embedding=q_embedding,
                    query_image=q_image,
                    index=index,
                    pair_motion_fn=motion,
                    conf=LooseRelocConfig(k=5),
                )
                assert r.keyframe_id == k  # the same retrieval as the other options'
                counts[r.method] = counts.get(r.method, 0) + 1
                return np.linalg.inv(poses[kf[k]]) @ r.pose

            return refined
        vo = VisualOdometry.from_checkpoint(
            args.weights / "vo.pt",
            mode="geometric",
            flow=flow_from_key(o.flow),
            warp_refine=o.warp_refine,
            mirror_tta=o.mirror_tta,
        )
        return lambda k, q_image, q_embedding: vo.estimate(kf_images[k][None], q_image[None], intr)[0]

    vos = {o.label: refiner(o) for o in options}
    lane = next(v for v in VARIANTS if v.label.startswith("other lane"))
    drives = {
        "revisit (exposure and noise)": render_heldout(args.shared, args.work, photo_seed=2001),
        lane.label: render_variant(args.shared, args.work, lane),
    }
    if args.traffic:
        drives["traffic"] = render_variant(args.shared, args.work, Variant("traffic", {"condition": "traffic"}))
    results: dict[str, Any] = {}
    for drive, name in drives.items():
        seq = KittiSequence.open(args.work, name)
        q_poses = seq.require_poses()
        pick = np.linspace(0, len(seq) - 1, args.queries).astype(int)
        q_images = np.stack([load_image(seq.image_paths[i], size) for i in pick])
        q_emb = embed_images(encoder, q_images)
        _, top = index.search(q_emb, 1)
        errors: dict[str, dict[str, list[float]]] = {o.label: {"m": [], "deg": [], "ms": []} for o in options}
        alone: dict[str, list[float]] = {"m": [], "deg": []}
        missed = 0
        # the revisit drives the map's own poses, so many of its queries sit on a keyframe
        off: list[bool] = []  # whether each refined query is at least 10 cm from its keyframe
        for j, i in enumerate(pick):
            k = int(top[j, 0])
            T_kf, truth = poses[kf[k]], q_poses[i]
            if np.linalg.norm(T_kf[:3, 3] - truth[:3, 3]) > 5.0:
                missed += 1
                continue
            m, deg = pose_errors(T_kf, truth)
            off.append(m >= 0.1)
            alone["m"].append(m)
            alone["deg"].append(deg)
            for label, vo in vos.items():
                t0 = time.perf_counter()
                rel = vo(k, q_images[j], q_emb[j])
                errors[label]["ms"].append((time.perf_counter() - t0) * 1000)
                m, deg = pose_errors(T_kf @ rel, truth)
                errors[label]["m"].append(m)
                errors[label]["deg"].append(deg)
        row: dict[str, Any] = {
            "queries": len(pick),
            "top1_beyond_5m": missed,
            "refined_off_keyframes": int(sum(off)),
            "keyframe alone": {"m": summary(alone["m"]), "deg": summary(alone["deg"])},
        }
        print(f"{drive}: {len(pick)} queries, {missed} with the top-1 beyond 5 m", flush=True)
        print(f"  {'keyframe alone':50s} {row['keyframe alone']['m']['median']:.3f} m", flush=True)
        for label, e in errors.items():
            away = [x for x, o in zip(e["m"], off, strict=True) if o]
            row[label] = {
                "m": summary(e["m"]),
                "deg": summary(e["deg"]),
                "m_off_keyframes": summary(away),
                "ms_p50": round(float(np.median(e["ms"])), 1),
            }
            r = row[label]
            print(
                f"  {label:50s} {r['m']['median']:.3f} m (p90 {r['m']['p90']:.3f}; off the keyframes "
                f"{r['m_off_keyframes']['median']:.3f})  {r['deg']['median']:.4f} deg (p90 {r['deg']['p90']:.4f})  "
                f"{r['ms_p50']:.1f} ms",
                flush=True,
            )
        row["service refinement methods"] = {label: dict(c) for label, c in methods.items()}
        for label, c in methods.items():
            print(f"  {label}, by method: {c}", flush=True)
            c.clear()
        results[drive] = row
    write_json(
        args.json,
        {"command": command_line("bench.reloc_refine", argv), "machine": machine(), "results": results},
    )
    print(f"json: {args.json}")


if __name__ == "__main__":
    main()
