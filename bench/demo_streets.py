"""``make demo``'s job on several streets: the map and relocalization against the truth, per world seed.

    python -m bench.demo_streets [--seeds 501,502,503,504,505,506] [--settle-road on|off|both]
                                 [--reject-moving on|off|both] [--warp-refine on|off|both]
                                 [--mount-estimate on|off|both] [--loop-equalize on|off|both]

The held-out KITTI-00 route is one world. A change to VO or the loop closer that helps there
can cost elsewhere (BENCHMARKS §3: the road plane settled everywhere was better on the route
and worse on all six of these streets), so this runs the whole demo (``app.demo``: a real
service on a loopback port, two vehicles through the vehicle client, the worker, a third pass
relocalized) on procedural streets, one world seed each, and reports each street's figures
and their mean. ``--settle-road both`` runs each street with the road plane settled and
checked (the default) and picked once (``ATDN_VO_SETTLE_ROAD=false``), one after the other;
``--reject-moving both`` the same with the moving points rejected from VO's fit (the default)
and kept (``ATDN_VO_REJECT_MOVING=false``), ``--warp-refine both`` with VO's epipolar fit
on the flow after the warp pass and on the plain flow (``ATDN_VO_WARP_REFINE``), and
``--mount-estimate both`` with each session's camera turn estimated from its drive and not
(``ATDN_MOUNT_ESTIMATE_PAIRS`` 100 and 0), and ``--loop-equalize both`` with the loop closer's
pairs that close too few correspondences run again on equalized images and not
(``ATDN_LOOP_EQUALIZE``).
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

BOOLEAN = {"on": "true", "off": "false"}
# the settings a run can vary: its option, the environment variable, the word in a row's label,
# and the variable's value for on and off
SWITCHES = (
    ("settle_road", "ATDN_VO_SETTLE_ROAD", "road settled", BOOLEAN),
    ("reject_moving", "ATDN_VO_REJECT_MOVING", "moving rejected", BOOLEAN),
    ("warp_refine", "ATDN_VO_WARP_REFINE", "warp pass", BOOLEAN),
    ("mount_estimate", "ATDN_MOUNT_ESTIMATE_PAIRS", "turn estimated", {"on": "100", "off": "0"}),
    ("loop_equalize", "ATDN_LOOP_EQUALIZE", "loop pairs equalized", BOOLEAN),
)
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


def variants(choices: dict[str, str]) -> list[tuple[str, dict[str, str]]]:
    """Each combination of the switches' ``choices`` (option -> on, off or both): its label and
    its environment. A switch left ``on`` (each one's default), or not given, is not named in the label."""
    out: list[tuple[list[str], dict[str, str]]] = [([], {})]
    for option, variable, words, values in SWITCHES:
        choice = choices.get(option, "on")
        modes = ["on", "off"] if choice == "both" else [choice]
        out = [
            (names if choice == "on" else [*names, f"{words} {m}"], {**env, variable: values[m]})
            for names, env in out
            for m in modes
        ]
    return [(", ".join(names) or "default", env) for names, env in out]


def run_street(seed: int, env_changes: dict[str, str], frames: int, out: Path) -> dict[str, Any]:
    """One ``app.demo`` run; its summary, or a SystemExit naming the log when it failed."""
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.log"
    env = {**os.environ, **env_changes}
    cmd = [sys.executable, "-m", "app.demo", "--seed", str(seed), "--frames", str(frames), "--out", str(out / "demo")]
    with log.open("w") as f:
        rc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=REPO).returncode
    summary = out / "demo" / "summary.json"
    if rc or not summary.exists():
        settings = env_changes or "the defaults"
        raise SystemExit(f"bench.demo_streets: the demo of seed {seed} ({settings}) failed (exit {rc}); see {log}")
    return dict(json.loads(summary.read_text()))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="501,502,503,504,505,506", help="world seeds, comma-separated")
    parser.add_argument("--frames", type=int, default=400, help="frames of each street")
    parser.add_argument("--settle-road", choices=("on", "off", "both"), default="on")
    parser.add_argument("--reject-moving", choices=("on", "off", "both"), default="on")
    parser.add_argument("--warp-refine", choices=("on", "off", "both"), default="on")
    parser.add_argument(
        "--mount-estimate", choices=("on", "off", "both"), default="on", help="ATDN_MOUNT_ESTIMATE_PAIRS 100 or 0"
    )
    parser.add_argument(
        "--loop-equalize", choices=("on", "off", "both"), default="on", help="ATDN_LOOP_EQUALIZE true or false"
    )
    parser.add_argument("--work", type=Path, default=None, help="where the demos write (default: a temp folder)")
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "demo_streets.json")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds: comma-separated integers, got {args.seeds!r}")
    runs = variants(
        {
            "settle_road": args.settle_road,
            "reject_moving": args.reject_moving,
            "warp_refine": args.warp_refine,
            "mount_estimate": args.mount_estimate,
            "loop_equalize": args.loop_equalize,
        }
    )
    modes = [label for label, _ in runs]
    work = args.work or Path(tempfile.mkdtemp(prefix="atdn-bench-streets-"))

    rows: dict[str, dict[int, dict[str, float]]] = {m: {} for m in modes}
    summaries: dict[str, dict[int, dict[str, Any]]] = {m: {} for m in modes}
    for seed in seeds:
        for k, (mode, env) in enumerate(runs):
            s = run_street(seed, env, args.frames, work / f"{seed}-{k}")
            summaries[mode][seed], rows[mode][seed] = s, figures(s)
            cells = "  ".join(f"{k} {v:.3f}" for k, v in rows[mode][seed].items())
            print(f"seed {seed}, {mode}: {cells}  ({s['seconds']:.0f} s)", flush=True)

    labels = [label for _, _, label in FIGURES]
    print("\n| seed | settings | " + " | ".join(labels) + " |")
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
