"""The map index on a many-pass map: the place it finds, not the vector (issue 9's cost curves).

``bench.cost_curves`` scores HNSW against exact search on noise clouds around one drive's
embeddings, where thousands of near copies of each keyframe make "the nearest vector" a hard
and mostly meaningless target. What a query needs is a keyframe at its place. So this
benchmark builds a map the way a fleet does, from many real passes along one street, and
scores each index by where its answer lies.

* **The map:** the held-out KITTI-00 route's keyframes (every 1.5 m / 5 degrees of true motion)
  from every pass of ``bench.reloc_conditions`` but the query drives: the base render, the
  revisit, the nine conditions, and the three other vehicles' cameras (14 passes, about 28k
  keyframes, past the service's 20k switch to HNSW). Each keyframe is embedded through its
  pass's camera, as the service embeds an upload, with its true position.
* **The queries:** every ``--stride``-th frame of two drives the map never saw: another
  exposure and noise (photo seed 2001) and the lane 2.6 m to the left.
* **The indexes:** the service's own ``MapIndex``: Flat (exact), and HNSW with M 32 at each
  ``--ef`` (efSearch), built by adding the keyframes in id order, as the service does.

Reported per index: recall@1 and recall@5 within 5 m of the query's true position, the share of
top-1 answers that are exact search's top-1, the build time, and the p50 of one query alone.

    python -m bench.index_places [--ef 64,128,256,512] [--stride 3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.distance import cdist

from bench._common import REPO, command_line, heldout_arguments, machine, set_threads, write_json
from bench.reloc import recall

QUERY_DRIVES = ("revisit, photo seed 2001", "other lane (2.6 m left)")


def embed_pass(seq: Any, frames: np.ndarray, encoder: Any, chunk: int = 256) -> np.ndarray:
    """Embeddings (len(frames), D) of a pass's frames, seen through its camera as the service sees an upload."""
    from bench.reloc_conditions import load_frames
    from models.mapper import SERVICE_IMAGE_SIZE, embed_images

    camera = seq.intrinsics.scaled(*SERVICE_IMAGE_SIZE)
    parts = [
        embed_images(encoder, load_frames(seq, frames[i : i + chunk]), camera=camera)
        for i in range(0, len(frames), chunk)
    ]
    return np.concatenate(parts).astype(np.float32)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--ef", default="64,128,256,512", help="HNSW efSearch values to score")
    parser.add_argument("--stride", type=int, default=3, help="query every N-th frame of each query drive")
    parser.add_argument("--timed", type=int, default=300, help="queries timed one at a time per index")
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "index_places.json")
    args = parser.parse_args(argv)
    efs = [int(e) for e in args.ef.split(",") if e.strip()]
    if not efs or min(efs) < 1 or args.stride < 1 or args.timed < 1:
        parser.error("--ef values, --stride and --timed must be >= 1")
    set_threads(2)

    from app.index.map_index import IndexParams, MapIndex
    from bench.reloc_conditions import VARIANTS, render_variant
    from models.data.kitti import KittiSequence
    from models.keyframes import select_keyframes
    from models.mapper import load_mapper
    from models.train.default_weights import render_heldout

    encoder = load_mapper(args.weights / "mapper.pt")
    lane = next(v for v in VARIANTS if v.label.startswith("other lane"))
    passes = {"base": render_heldout(args.shared, args.work)}
    passes.update({v.label: render_variant(args.shared, args.work, v) for v in VARIANTS if v is not lane})
    queries = {
        QUERY_DRIVES[0]: render_heldout(args.shared, args.work, photo_seed=2001),
        QUERY_DRIVES[1]: render_variant(args.shared, args.work, lane),
    }

    t0 = time.perf_counter()
    emb_parts, pos_parts, counts = [], [], {}
    for label, name in passes.items():
        seq = KittiSequence.open(args.work, name)
        poses = seq.require_poses()
        kf = np.asarray(select_keyframes(poses))
        emb_parts.append(embed_pass(seq, kf, encoder))
        pos_parts.append(poses[kf, :3, 3])
        counts[label] = len(kf)
    emb, kf_pos = np.concatenate(emb_parts), np.concatenate(pos_parts)
    ids = np.arange(1, len(emb) + 1, dtype=np.int64)  # keyframe ids start at 1; row = id - 1
    print(
        f"map: {len(emb)} keyframes of {len(passes)} passes, embedded in {time.perf_counter() - t0:.0f} s", flush=True
    )

    q_emb, q_pos, q_drive = [], [], []
    for label, name in queries.items():
        seq = KittiSequence.open(args.work, name)
        frames = np.arange(0, len(seq), args.stride)
        q_emb.append(embed_pass(seq, frames, encoder))
        q_pos.append(seq.require_poses()[frames, :3, 3])
        q_drive += [label] * len(frames)
    queries_emb, queries_pos, drive = np.concatenate(q_emb), np.concatenate(q_pos), np.array(q_drive)
    # metres from each query to each keyframe, per query drive (bench.reloc.recall's input)
    dist = {d: cdist(queries_pos[drive == d], kf_pos) for d in queries}
    print(f"queries: {len(queries_emb)} ({', '.join(f'{d}: {int((drive == d).sum())}' for d in queries)})", flush=True)

    configs: list[tuple[str, IndexParams, str]] = [("flat (exact)", IndexParams(flat_max=len(emb) + 1), "flat")]
    configs += [(f"hnsw M 32, efSearch {ef}", IndexParams(hnsw_m=32, hnsw_ef_search=ef), "hnsw") for ef in efs]
    rng = np.random.default_rng(0)
    timed = rng.choice(len(queries_emb), size=min(args.timed, len(queries_emb)), replace=False)
    rows: list[dict[str, Any]] = []
    exact_top: np.ndarray | None = None
    for label, params, kind in configs:
        index = MapIndex(map_id=1, dim=emb.shape[1], encoder_version="bench", params=params, kind=kind)
        t0 = time.perf_counter()
        index.add(ids, emb)
        build_s = time.perf_counter() - t0
        _, found = index.search(queries_emb, 5)
        if (found <= 0).any():
            raise RuntimeError(f"{label}: the index left some of 5 neighbours out of {len(emb)} keyframes")
        ranked = found - 1
        if exact_top is None:
            exact_top = ranked[:, 0]
        ms = []
        for i in timed:
            t0 = time.perf_counter()
            index.search(queries_emb[i], 5)
            ms.append((time.perf_counter() - t0) * 1000)
        row: dict[str, Any] = {
            "index": label,
            "build_s": round(build_s, 2),
            "query_ms_p50": round(float(np.median(ms)), 3),
            "top1_is_exact": round(float((ranked[:, 0] == exact_top).mean()), 4),
        }
        for d in queries:
            sel = drive == d
            row[d] = {f"recall@{k}_5m": round(recall(dist[d], ranked[sel], k, 5.0), 4) for k in (1, 5)}
        rows.append(row)
        print(
            f"{label:26s} build {build_s:6.2f} s  one query {row['query_ms_p50']:.3f} ms  top-1 exact "
            f"{row['top1_is_exact']:.3f}  "
            + "  ".join(f"{d[:12]}: R@1 {row[d]['recall@1_5m']:.3f} R@5 {row[d]['recall@5_5m']:.3f}" for d in queries),
            flush=True,
        )
    write_json(
        args.json,
        {
            "command": command_line("bench.index_places", argv),
            "machine": machine(),
            "map_keyframes": len(emb),
            "passes": counts,
            "queries": {d: int((drive == d).sum()) for d in queries},
            "results": rows,
        },
    )
    print(f"json: {args.json}")


if __name__ == "__main__":
    main()
