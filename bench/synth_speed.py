"""How fast ``atdn synth`` renders: a whole route at low resolution, and a stretch at full KITTI size.

    .venv/bin/python -m bench.synth_speed                      # KITTI-00: 4541 frames 416x128, 100 at 1241x376
    .venv/bin/python -m bench.synth_speed --frames 500 --hires-frames 20

Times are wall clock of ``generate_sequence`` (world build, rendering in ``--workers``
processes, PNG writing) into a temporary folder. Prints one markdown table row per run, with
the command that reproduces it. The machine's load average is printed too: on a shared 2-core
box other jobs slow this down, and the figures mean little without it. The CPU seconds per frame
(world build included) give an estimate for idle cores: workers / (CPU s per frame).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

from models.data.synth.generate import generate_sequence

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ROUTE = REPO.parent / "shared" / "data" / "kitti00" / "KITTI_00_gt.txt"


def _cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished children (the workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _run(
    route: Path | None, frames: int | None, width: int, height: int, workers: int, seed: int
) -> tuple[int, float, float]:
    with tempfile.TemporaryDirectory(prefix="synth_speed_") as tmp:
        c0 = _cpu_seconds()
        t0 = time.perf_counter()
        seq = generate_sequence(
            Path(tmp),
            "00",
            route=route,
            frames=frames,
            width=width,
            height=height,
            seed=seed,
            workers=workers,
            progress=False,
        )
        wall = time.perf_counter() - t0
        cpu = _cpu_seconds() - c0
        n = len(list((seq / "image_2").glob("*.png")))
    return n, wall, cpu


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--route", type=Path, default=DEFAULT_ROUTE, help="KITTI pose file (default: KITTI-00 ground truth)"
    )
    ap.add_argument("--procedural", action="store_true", help="drive a procedural route instead of --route")
    ap.add_argument("--frames", type=int, default=None, help="frames of the low-resolution run (default: all)")
    ap.add_argument("--width", type=int, default=416)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--hires-frames", type=int, default=100, help="frames of the 1241x376 run (0 to skip)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    route = None if args.procedural else args.route
    if route is not None and not route.is_file():
        sys.exit(f"route file not found: {route} (pass --route or --procedural)")
    frames = args.frames if args.frames is not None or route is not None else 600
    command = "python -m bench.synth_speed " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
    )
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} CPUs)")
    print("| run | frames | size | workers | wall (s) | frames/s | CPU s/frame | frames/s on idle cores | command |")
    print("|---|---|---|---|---|---|---|---|---|")
    runs = [("route", frames, args.width, args.height)]
    if args.hires_frames:
        runs.append(("full size", args.hires_frames, 1241, 376))
    for name, n_frames, w, h in runs:
        n, wall, cpu = _run(route, n_frames, w, h, args.workers, args.seed)
        # the same CPU work with the cores to itself; an estimate, since other jobs on a shared
        # machine also slow each CPU second down (caches, memory bandwidth)
        idle = min(args.workers, os.cpu_count() or 1) * n / cpu
        print(
            f"| {name} | {n} | {w}x{h} | {args.workers} | {wall:.1f} | {n / wall:.1f} | {cpu / n:.3f} | {idle:.1f} "
            f"| `{command.strip()}` |",
            flush=True,
        )
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
