"""``make demo``'s job on several streets: the map and relocalization against the truth, per world seed.

    python -m bench.demo_streets [--seeds 501,502,503,504,505,506] [--settle-road on|off|both]

The held-out KITTI-00 route is one world. A change to VO or the loop closer that helps there
can cost elsewhere (BENCHMARKS §3: the road plane settled everywhere was better on the route
and worse on all six of these streets), so this runs the whole demo (``app.demo``: a real
service on a loopback port, two vehicles through the vehicle client, the worker, a third pass
relocalized) on procedural streets, one world seed each, and reports each street's figures
and their mean. ``--settle-road both`` runs each street with the road plane settled and
checked (the default) and picked once (``ATDN_VO_SETTLE_ROAD=false``), one after the other.
Each street takes about 75 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import REPO, command_line, machine, write_json

MODES = {"on": "true", "off": "false"}
FIGURES = (
    ("odometry_a", "t_err_percent", "A's t_err %"),
    ("map_ate_m", "after", "map ATE m"),
    ("reloc_median_m", "after", "reloc median m"),
    ("reloc_within_5m", "after", "reloc within 5 m"),
)


def figures(summary: dict[str, Any]) -> dict[str, float]:
    """The figures of one demo's ``summary.json`` that the table reports."""
    return {label: float(summary[group][key]) for group, key, label in FIGURES}


def means(rows: list[dict[str, float]]) -> dict[str, float]:
    """Each figure's mean over the streets."""
    return {label: float(np.mean([r[label] for r in rows])) for _, _, label in FIGURES}


def run_street(seed: int, mode: str, frames: int, out: Path) -> dict[str, Any]:
    """One ``app.demo`` run; its summary, or a SystemExit naming the log when it failed."""
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.log"
    env = {**os.environ, "ATDN_VO_SETTLE_ROAD": MODES[mode]}
    cmd = [sys.executable, "-m", "app.demo", "--seed", str(seed), "--frames", str(frames), "--out", str(out / "demo")]
    with log.open("w") as f:
        rc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=REPO).returncode
    summary = out / "demo" / "summary.json"
    if rc or not summary.exists():
        raise SystemExit(f"bench.demo_streets: the demo of seed {seed} ({mode}) failed (exit {rc}); see {log}")
    return dict(json.loads(summary.read_text()))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="501,502,503,504,505,506", help="world seeds, comma-separated")
    parser.add_argument("--frames", type=int, default=400, help="frames of each street")
    parser.add_argument("--settle-road", choices=("on", "off", "both"), default="on")
    parser.add_argument("--work", type=Path, default=None, help="where the demos write (default: a temp folder)")
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "demo_streets.json")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds: comma-separated integers, got {args.seeds!r}")
    modes = ["on", "off"] if args.settle_road == "both" else [args.settle_road]
    work = args.work or Path(tempfile.mkdtemp(prefix="atdn-bench-streets-"))

    rows: dict[str, dict[int, dict[str, float]]] = {m: {} for m in modes}
    summaries: dict[str, dict[int, dict[str, Any]]] = {m: {} for m in modes}
    for seed in seeds:
        for mode in modes:
            s = run_street(seed, mode, args.frames, work / f"{seed}-{mode}")
            summaries[mode][seed], rows[mode][seed] = s, figures(s)
            cells = "  ".join(f"{k} {v:.3f}" for k, v in rows[mode][seed].items())
            print(f"seed {seed}, road settled {mode}: {cells}  ({s['seconds']:.0f} s)", flush=True)

    labels = [label for _, _, label in FIGURES]
    print("\n| seed | road settled | " + " | ".join(labels) + " |")
    print("|---|---|" + "---:|" * len(labels))
    for seed in seeds:
        for mode in modes:
            print(f"| {seed} | {mode} | " + " | ".join(f"{rows[mode][seed][k]:.3f}" for k in labels) + " |")
    mean = {mode: means(list(rows[mode].values())) for mode in modes}
    for mode in modes:
        print(f"| **mean** | {mode} | " + " | ".join(f"{mean[mode][k]:.3f}" for k in labels) + " |")
    write_json(
        args.json,
        {
            "command": command_line("bench.demo_streets", argv),
            "machine": machine(),
            "streets": {mode: {str(k): v for k, v in summaries[mode].items()} for mode in modes},
            "mean": mean,
        },
    )
    print(f"json: {args.json}")


if __name__ == "__main__":
    main()
