"""Relocalization quality on the held-out KITTI-00-route drive: the paper's Fig. 5/6, over all frames.

    python -m bench.reloc [--weights DIR] [--stride N]

The map is built from the keyframes of the drive (selected on the ground-truth poses, every
1.5 m / 5 degrees), with their ground-truth poses: this measures relocalization, not VO drift.
Then every non-keyframe frame is a query; and so is every frame of a second drive along the
same route with other exposure and noise (a revisit: nothing of it is in the map).

Reported: recall@1 and recall@5 within 5 m and 10 m (a query is a hit when one of its k
nearest keyframes in embedding space lies within that distance of its true position); the
median position and rotation error of the loose answer as the service refines it
(``models.reloc``, "Refinement") and of the tight head;
the same recall for the trivial baseline (nearest neighbour on 32x10 grey thumbnails); and the
outlier flag on true matches and on queries from a world the map has never seen.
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


def recall(dist_pos: np.ndarray, ranked: np.ndarray, k: int, radius: float) -> float:
    """Share of queries with one of their k first candidates within ``radius`` metres.

    Shape: dist_pos (Q, N) metres from each query to each keyframe; ranked (Q, >=k) keyframe rows.
    """
    near = np.take_along_axis(dist_pos, ranked[:, :k], 1) <= radius
    return float(near.any(1).mean())


def rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    from models.geometry import rotation_angle

    return float(np.degrees(rotation_angle(Ra.T @ Rb)))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--stride", type=int, default=1, help="query every N-th non-keyframe (default: all)")
    parser.add_argument("--vo-queries", type=int, default=600, help="queries refined (evenly spread)")
    parser.add_argument("--revisit-photo-seed", type=int, default=2001)
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "reloc.json")
    parser.add_argument("--plots", type=Path, default=REPO / "runs" / "bench")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)

    from models.baselines import thumbnail_descriptors
    from models.data.kitti import KittiSequence, load_image
    from models.keyframes import select_keyframes
    from models.loops import pair_motion
    from models.mapper import embed_images, load_mapper
    from models.plots import plot_embedding_distances
    from models.reloc import (
        BruteForceIndex,
        KeyframeSet,
        LooseRelocConfig,
        PairMotion,
        relocalize_loose,
        relocalize_tight,
    )
    from models.train.reloc_head import train_reloc_head
    from models.vo import VisualOdometry

    name = render_heldout(args.shared, args.work)
    revisit_name = render_heldout(args.shared, args.work, photo_seed=args.revisit_photo_seed)
    seq = KittiSequence.open(args.work, name)
    revisit = KittiSequence.open(args.work, revisit_name)
    poses = seq.require_poses()
    size = (416, 128)
    t0 = time.perf_counter()
    images = np.stack([load_image(p, size) for p in seq.image_paths])
    revisit_images = np.stack([load_image(p, size) for p in revisit.image_paths])
    encoder = load_mapper(args.weights / "mapper.pt")
    emb = embed_images(encoder, images)
    emb_revisit = embed_images(encoder, revisit_images)
    embed_s = time.perf_counter() - t0

    kf = select_keyframes(poses)
    is_kf = np.zeros(len(poses), bool)
    is_kf[kf] = True
    queries = np.flatnonzero(~is_kf)[:: args.stride]
    kf_pos = poses[kf, :3, 3]
    index = BruteForceIndex(emb[kf])
    thumbs = thumbnail_descriptors(images)
    thumbs_revisit = thumbnail_descriptors(revisit_images)
    thumb_index = BruteForceIndex(thumbs[kf])
    print(f"map: {len(kf)} keyframes of {len(poses)} frames; {len(queries)} queries; embedding {embed_s:.0f} s")

    results: dict[str, dict[str, float]] = {}

    def score(label: str, q_idx: np.ndarray, q_desc: np.ndarray, idx: BruteForceIndex) -> None:
        _, ranked = idx.search(q_desc, 5)
        d = np.linalg.norm(poses[q_idx, None, :3, 3] - kf_pos[None], axis=2)
        results[label] = {f"recall@{k}_{r}m": recall(d, ranked, k, r) for k in (1, 5) for r in (5.0, 10.0)} | {
            "queries": float(len(q_idx))
        }
        row = results[label]
        print(
            f"{label:40s} R@1 5m {row['recall@1_5.0m']:.3f}  R@5 5m {row['recall@5_5.0m']:.3f}  "
            f"R@1 10m {row['recall@1_10.0m']:.3f}  R@5 10m {row['recall@5_10.0m']:.3f}"
        )

    all_frames = np.arange(len(revisit_images))
    score("ours: non-keyframes", queries, emb[queries], index)
    score("thumbnails 32x10: non-keyframes", queries, thumbs[queries], thumb_index)
    score("ours: revisit (other exposure, noise)", all_frames, emb_revisit, index)
    score("thumbnails 32x10: revisit", all_frames, thumbs_revisit, thumb_index)

    # loose coupling with the service's refinement, and the tight head, on an even spread of queries
    flow = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="geometric").flow
    intr = seq.intrinsics.scaled(*size)
    keyframes = KeyframeSet(poses=poses[kf], ids=np.arange(len(kf)), embeddings=emb[kf], images=images[kf])

    def motion(kf_id: int, a: np.ndarray, b: np.ndarray, *, equalized: bool = False) -> PairMotion:
        return pair_motion(flow, a, b, intr, 1.65, equalized=equalized)

    t0 = time.perf_counter()
    head = train_reloc_head(emb[kf], poses[kf])
    head_s = time.perf_counter() - t0
    for label, q_idx, q_images, q_emb in [
        ("non-keyframes", queries, images, emb),
        ("revisit", all_frames, revisit_images, emb_revisit),
    ]:
        pick = q_idx[np.linspace(0, len(q_idx) - 1, min(args.vo_queries, len(q_idx))).astype(int)]
        loose_pos, loose_rot, kf_pos_err, tight_pos, tight_rot, conf_true = [], [], [], [], [], []
        t0 = time.perf_counter()
        for i in pick:
            r = relocalize_loose(
                keyframes,
                query_embedding=q_emb[i],
                query_image=q_images[i],
                pair_motion_fn=motion,
                conf=LooseRelocConfig(k=5),
            )
            loose_pos.append(np.linalg.norm(r.pose[:3, 3] - poses[i, :3, 3]))
            loose_rot.append(rotation_deg(r.pose[:3, :3], poses[i, :3, :3]))
            best = poses[kf][int(r.keyframe_id)]
            kf_pos_err.append(np.linalg.norm(best[:3, 3] - poses[i, :3, 3]))
            if kf_pos_err[-1] < 5.0:
                conf_true.append(r.is_outlier)
            T = relocalize_tight(head, q_emb[i])
            tight_pos.append(np.linalg.norm(T[:3, 3] - poses[i, :3, 3]))
            tight_rot.append(rotation_deg(T[:3, :3], poses[i, :3, :3]))
        ms = (time.perf_counter() - t0) / len(pick) * 1000
        results[f"poses: {label}"] = {
            "queries": float(len(pick)),
            "best_keyframe_median_m": float(np.median(kf_pos_err)),
            "loose_vo_median_m": float(np.median(loose_pos)),
            "loose_vo_median_deg": float(np.median(loose_rot)),
            "loose_vo_p90_m": float(np.percentile(loose_pos, 90)),
            "tight_median_m": float(np.median(tight_pos)),
            "tight_median_deg": float(np.median(tight_rot)),
            "true_matches_flagged_outlier": float(np.mean(conf_true)) if conf_true else float("nan"),
            "ms_per_query": ms,
        }
        print(f"poses, {label}: {results[f'poses: {label}']}")
    results["tight head"] = {
        "train_seconds": head_s,
        **{k: float(v) for k, v in head.metadata.items() if k.startswith("fit")},
    }

    # queries from a world the map has never seen: how many are accepted?
    from models.data.synth.generate import generate_sequence

    unseen_root = args.work / "unseen"
    if not (unseen_root / "poses" / "00.txt").exists():
        generate_sequence(unseen_root, "00", frames=200, seed=4242, photometric=True, progress=False)
    unseen = np.stack([load_image(p, size) for p in KittiSequence.open(unseen_root, "00").image_paths])
    flagged = [
        relocalize_loose(keyframes, query_embedding=e, conf=LooseRelocConfig(k=5)).is_outlier
        for e in embed_images(encoder, unseen)
    ]
    results["unseen world"] = {"queries": float(len(unseen)), "flagged_outlier": float(np.mean(flagged))}
    print(f"unseen world: {np.mean(flagged):.0%} of {len(unseen)} queries flagged as outliers")

    # the paper's Fig. 5 (a keyframe queried) and Fig. 6 (a non-keyframe queried)
    kf_q = int(kf[np.argmin(np.abs(kf - 2372))])
    nkf_q = int(queries[np.argmin(np.abs(queries - 195))])
    for fig, i in (("fig5", kf_q), ("fig6", nkf_q)):
        d, ids = index.distances_to_all(emb[i])
        plot_embedding_distances(
            d[np.argsort(ids)],
            kf,
            args.plots / f"reloc_{fig}_frame{i}.png",
            title=f"{fig[:3].title()}. {fig[3]}: frame {i} against {len(kf)} keyframes",
            best=int(np.argmin(d[np.argsort(ids)])),
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"keyframes": len(kf), "frames": len(poses), "results": results}, indent=2))
    print(f"json: {args.json}; plots in {args.plots}")


if __name__ == "__main__":
    main()
