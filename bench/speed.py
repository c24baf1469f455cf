"""Per-frame cost of each stage on this CPU (2 threads), at the default 416x128, batch 1 and 16.

    python -m bench.speed [--weights DIR] [--repeats N]

Stages: DIS flow (forward; forward + backward, which the geometric modes need), the VO net
(with its mirror test-time averaging), the essential-matrix refinement, the mapping encoder,
and the totals of the net and geometric pipelines. Beside them, the paper's runtime (Table 1):
0.006 s per frame without optical flow and 0.27 s with it, on a GPU.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def timed(fn: Any, repeats: int) -> float:
    fn()
    best = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best.append(time.perf_counter() - t0)
    return float(np.median(best))


def measure(
    vo: Any, geometric_flow: Any, encoder: Any, rgb: np.ndarray, intr: Any, batch: int, repeats: int
) -> dict[str, float]:
    """ms per frame of every stage at one batch size; ``geometric_flow`` is geometric mode's own."""
    from models.epipolar import consistent_points, refine_essential
    from models.flow import downsample_flow
    from models.mapper import embed_images

    a, b = rgb[:batch], rgb[1 : batch + 1]
    flow = geometric_flow(a, b)
    back = geometric_flow(b, a)
    small = downsample_flow(flow, vo.config.downsample)
    vecs = vo.predict_vec(small, intr)

    def refine_all() -> None:
        for k in range(batch):
            p1, p2 = consistent_points(flow[k], back[k])
            refine_essential(p1, p2, intr, vecs[k])

    net_flow = f"flow fwd ({vo.flow.key}, net mode)"
    geo_flow = f"flow fwd+bwd ({geometric_flow.key}, geometric mode)"
    r = {
        net_flow: timed(lambda: vo.flow(a, b), repeats) / batch,
        geo_flow: timed(lambda: (geometric_flow(a, b), geometric_flow(b, a)), repeats) / batch,
        "VO net (mirror-averaged)": timed(lambda: vo.predict_vec(small, intr), repeats) / batch,
        "essential refinement": timed(refine_all, repeats) / batch,
        "encoder": timed(lambda: embed_images(encoder, a), repeats) / batch,
    }
    r["total, net mode"] = r[net_flow] + r["VO net (mirror-averaged)"] + r["encoder"]
    r["total, geometric mode"] = r[geo_flow] + r["VO net (mirror-averaged)"] + r["essential refinement"] + r["encoder"]
    r["total without flow, net mode"] = r["VO net (mirror-averaged)"] + r["encoder"]
    return {k: v * 1000 for k, v in r.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, default=REPO / "models" / "weights")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "speed.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)

    from models.data.kitti import KittiSequence, load_image
    from models.data.synth.generate import generate_sequence
    from models.mapper import load_mapper
    from models.vo import VisualOdometry

    root = REPO / "runs" / "bench" / "speed-drive"
    if not (root / "poses" / "00.txt").exists():
        generate_sequence(root, "00", frames=40, seed=77, photometric=True, vibration=True, progress=False)
    seq = KittiSequence.open(root, "00")
    rgb = np.stack([load_image(p, (416, 128)) for p in seq.image_paths])
    intr = seq.intrinsics.scaled(416, 128)
    vo = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="net")
    geometric_flow = VisualOdometry.from_checkpoint(args.weights / "vo.pt", mode="geometric").flow
    encoder = load_mapper(args.weights / "mapper.pt")
    rows = {f"batch {b}": measure(vo, geometric_flow, encoder, rgb, intr, b, args.repeats) for b in (1, 16)}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=2))
    stages = list(rows["batch 1"])
    print("| stage | batch 1, ms/frame | batch 16, ms/frame |")
    print("|---|---|---|")
    for s in stages:
        print(f"| {s} | {rows['batch 1'][s]:.2f} | {rows['batch 16'][s]:.2f} |")
    print("| paper, without optical flow (GPU) | 6 | – |")
    print("| paper, with optical flow (GPU) | 270 | – |")


if __name__ == "__main__":
    main()
