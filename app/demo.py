"""``make demo``: the main job end to end, on the embedded default (SQLite).

1. Make an admin API key (``atdn keys create``) and start the service (``atdn serve``, a real
   uvicorn on a loopback port), with its in-process map-building worker off, so that the map
   can be shown before and after the worker runs.
2. Render a synthetic street (``atdn synth``) three times over: vehicle A's drive, vehicle B's
   (other exposure and noise) and a third pass whose frames are never uploaded (the queries).
3. Upload A's drive, then B's, which starts where A is midway, in its own frame.
4. Before the worker: B is ``aligned: false``; the map's keyframe ATE against the truth and
   the relocalization error of the third pass against the truth.
5. Run ``atdn worker --once`` (loop closure, the GTSAM pose graph, multi-vehicle alignment)
   and print when B is aligned; the same figures after; a plot of both drives, before and after,
   beside the truth.
6. Export the map bundle and A's KITTI trajectory; evaluate it with ``atdn eval odometry``.
7. Print a summary and stop the service.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from clients.schemas import pose_matrix
from models import geometry as G  # noqa: N812 (the maths module, as everywhere in models/)
from models.data.kitti import KittiSequence, read_kitti_poses

REPO = Path(__file__).resolve().parents[1]
ATDN = [sys.executable, "-m", "app.cli"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _say(text: str) -> None:
    print(f"\n== {text}", flush=True)


def _run(args: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
    print("$ atdn " + " ".join(args[3:]), flush=True)
    return subprocess.run(args, check=True, text=True, **kwargs)  # type: ignore[call-overload]


def _run_together(commands: list[list[str]]) -> None:
    """Run the commands at once (their start-up overlaps) and wait for all; any failure stops the demo."""
    procs = []
    for args in commands:
        print("$ atdn " + " ".join(args[3:]) + " &", flush=True)
        procs.append(subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    failed = []
    for args, proc in zip(commands, procs, strict=True):
        _, err = proc.communicate()
        if proc.returncode:
            failed.append(f"atdn {' '.join(args[3:])} exited {proc.returncode}: {err.strip()[-500:]}")
    if failed:
        raise SystemExit("\n".join(failed))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "demo", help="where everything is written")
    parser.add_argument("--frames", type=int, default=400, help="frames of the synthetic street")
    parser.add_argument("--seed", type=int, default=501, help="world seed of the street")
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared", help="unused; kept for make")
    args = parser.parse_args(argv)

    from clients import Camera, MapClient

    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    data, drives = out / "service-data", out / "drives"
    out.mkdir(parents=True)
    t_start = time.time()
    n = args.frames
    a_frames, b_frames = (0, int(n * 0.65)), (int(n * 0.35), n)  # B starts where A is midway

    _say(f"1. start the service (SQLite in {data}; its in-process worker off for this demo)")
    port = _free_port()
    env = {
        **os.environ,
        "ATDN_DATA_DIR": str(data),
        "ATDN_VO_MODE": os.environ.get("ATDN_VO_MODE", "geometric"),
        "ATDN_WORKER": "false",
    }
    env.pop("ATDN_DATABASE_URL", None)
    # API keys are on, as in any `atdn serve`: the demo makes its own admin key
    made = subprocess.run(
        [*ATDN, "keys", "create", "--role", "admin", "--name", "make demo"],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    api_key = made.stdout.strip().splitlines()[-1]
    print(f"made an admin API key: {api_key[:13]}… (atdn keys create --role admin)")
    log = (out / "service.log").open("w")
    server = subprocess.Popen(
        [*ATDN, "serve", "--port", str(port), "--log-level", "warning"], env=env, stdout=log, stderr=log
    )
    url = f"http://127.0.0.1:{port}"
    try:
        _say(f"2. render a {n}-frame synthetic street three times: vehicle A, vehicle B, and held-out queries")
        common = ["--out", str(drives), "--frames", str(n), "--seed", str(args.seed), "--photometric", "--vibration"]
        _run_together(
            [
                [*ATDN, "synth", "--sequence", "01", *common],
                [*ATDN, "synth", "--sequence", "02", *common, "--photo-seed", str(args.seed + 1000)],
                [*ATDN, "synth", "--sequence", "03", *common, "--photo-seed", str(args.seed + 2000)],
            ]
        )
        seq_a, seq_b, seq_q = (KittiSequence.open(drives, s) for s in ("01", "02", "03"))
        gt = seq_a.require_poses()  # the three passes drive the same poses

        with MapClient(base_url=url, timeout=120, api_key=api_key) as client:
            deadline = time.time() + 120
            while True:
                try:
                    health = client.health()
                    break
                except Exception:
                    if server.poll() is not None or time.time() > deadline:
                        raise SystemExit(f"the service did not start; see {out / 'service.log'}") from None
                    time.sleep(0.5)
            print(f"service up at {url}: {health.database}, models {health.models}")

            _say("3. upload vehicle A's drive, then vehicle B's, which starts where A is midway")
            k = seq_a.intrinsics
            camera = Camera(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height)
            m = client.create_map("demo street", description=f"atdn synth --seed {args.seed}")
            sessions, uploads = {}, {}
            for name, seq, (first, stop) in (("A", seq_a, a_frames), ("B", seq_b, b_frames)):
                session = client.create_session(m.id, vehicle_id=f"demo-car-{name}", camera=camera)
                summary = client.upload_sequence(
                    session, list(seq.image_paths[first:stop]), batch_size=32, timestamps=list(seq.times[first:stop])
                )
                sessions[name], uploads[name] = session, summary
                print(
                    f"vehicle {name}: frames {first}-{stop - 1}, {summary.frames_sent} frames in "
                    f"{summary.seconds:.1f} s ({summary.frames_per_s:.0f} frames/s), "
                    f"{summary.keyframes_added} keyframes"
                )
            starts = {sessions["A"].id: a_frames[0], sessions["B"].id: b_frames[0]}

            def judge(stage: str) -> dict[str, float]:
                """Map ATE and relocalization error of the third pass, both against the truth."""
                kfs = list(client.iter_keyframes(m.id, page_size=1000))
                est = np.array([pose_matrix(kf.pose)[:, 3] for kf in kfs])
                truth = np.array([gt[starts[kf.session_id] + kf.frame_index][:3, 3] for kf in kfs])
                R, t, _ = G.umeyama_alignment(est, truth, with_scale=False)
                ate = float(np.sqrt(np.mean(np.sum((est @ R.T + t - truth) ** 2, axis=1))))
                errors = []
                for i in range(5, n, max(1, n // 30)):
                    ans = client.relocalize(m.id, seq_q.image_paths[i])
                    pos = pose_matrix(ans.pose)[:, 3] @ R.T + t
                    errors.append(float(np.linalg.norm(pos - gt[i][:3, 3])))
                e = np.array(errors)
                b = client.get_session(sessions["B"].id)
                got = client.get_map(m.id)
                print(
                    f"{stage}: B aligned {b.aligned}; map components {got.components}, loop edges {got.loop_edges}, "
                    f"revision {got.revision}"
                )
                print(
                    f"  keyframe ATE against the truth {ate:.2f} m (one rigid alignment of the whole map); "
                    f"relocalization of {len(e)} held-out frames: median {np.median(e):.2f} m from the truth, "
                    f"{np.mean(e <= 5):.0%} within 5 m"
                )
                return {"ate": ate, "reloc_median": float(np.median(e)), "reloc_5m": float(np.mean(e <= 5))}

            _say("4. before the map-building worker: each vehicle in its own frame")
            before = judge("before")
            kf_before = {kf.id: pose_matrix(kf.pose) for kf in client.iter_keyframes(m.id, page_size=1000)}

            _say("5. run the map-building worker: loop closure, GTSAM pose graph, multi-vehicle alignment")
            worker = subprocess.Popen([*ATDN, "worker"], env=env, stdout=log, stderr=log)
            t0 = time.time()
            try:
                while not client.get_session(sessions["B"].id).aligned:
                    if worker.poll() is not None or time.time() - t0 > 300:
                        raise SystemExit(f"the worker did not align vehicle B; see {out / 'service.log'}")
                    time.sleep(0.2)
                print(f"vehicle B aligned into the map frame {time.time() - t0:.1f} s after the worker started")
                while client.get_map(m.id).worker_lag_keyframes > 0:
                    time.sleep(0.2)
            finally:
                worker.send_signal(signal.SIGINT)
                worker.wait(timeout=60)
            after = judge("after")
            kfs = list(client.iter_keyframes(m.id, page_size=1000))
            _plot(out / "shared_map.png", kfs, kf_before, starts, gt)
            print(f"wrote {out / 'shared_map.png'}")

            _say("6. export the map bundle and A's KITTI trajectory (map frame)")
            bundle = client.export_map(m.id, "bundle", dest=out / "map.atdn.zip")
            (out / "trajectory.txt").write_text(client.trajectory(sessions["A"].id, "kitti"))
            print(f"wrote {bundle} and {out / 'trajectory.txt'}")

        (out / "gt.txt").write_text("".join(_kitti_line(p) for p in gt[a_frames[0] : a_frames[1]]))
        est = read_kitti_poses(out / "trajectory.txt")
        aligned = np.stack([gt[0] @ p for p in est])  # the map frame is A's first camera
        from models.data.kitti import write_kitti_poses

        write_kitti_poses(out / "trajectory_world.txt", aligned)
        res = _run(
            [
                *ATDN,
                "eval",
                "odometry",
                "--gt",
                str(out / "gt.txt"),
                "--est",
                str(out / "trajectory_world.txt"),
                "--json",
                "--plot",
                str(out / "trajectory.png"),
            ],
            capture_output=True,
        )
        metrics = json.loads(res.stdout.strip().splitlines()[-1])
        print(json.dumps(metrics))

        _say("7. summary")
        length = G.path_lengths(gt)[-1]
        print(f"street           {n} frames, {length:.0f} m, world seed {args.seed}; A {a_frames}, B {b_frames}")
        print(
            f"upload           A {uploads['A'].frames_per_s:.0f}, B {uploads['B'].frames_per_s:.0f} frames/s "
            "through HTTP"
        )
        print(
            f"odometry (A)     t_err {metrics['t_err_percent']:.2f} %  r_err {metrics['r_err_deg_per_m']:.4f} deg/m  "
            f"ATE {metrics['ate_rmse_m']:.2f} m"
        )
        for label, key, unit in (("map ATE", "ate", " m"), ("reloc median", "reloc_median", " m")):
            print(f"{label:<16} before {before[key]:.2f}{unit}, after {after[key]:.2f}{unit} (against the truth)")
        print(f"reloc within 5 m before {before['reloc_5m']:.0%}, after {after['reloc_5m']:.0%}")
        took = time.time() - t_start
        summary_json = {
            "seed": args.seed,
            "frames": n,
            "length_m": round(float(length), 1),
            "odometry_a": {k: metrics[k] for k in ("t_err_percent", "r_err_deg_per_m", "ate_rmse_m")},
            "map_ate_m": {"before": before["ate"], "after": after["ate"]},
            "reloc_median_m": {"before": before["reloc_median"], "after": after["reloc_median"]},
            "reloc_within_5m": {"before": before["reloc_5m"], "after": after["reloc_5m"]},
            "upload_frames_per_s": {k: u.frames_per_s for k, u in uploads.items()},
            "seconds": round(took, 1),
        }
        (out / "summary.json").write_text(json.dumps(summary_json, indent=1))
        print(
            f"files            {out}: map.atdn.zip, shared_map.png, trajectory.txt, trajectory.png, service.log, "
            "summary.json"
        )
        print(f"took             {took:.0f} s")
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()
        print("service stopped")


def _kitti_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(T)[:3, :4].reshape(12)) + "\n"


def _plot(path: Path, kfs: list, before: dict[int, np.ndarray], starts: dict[int, int], gt: np.ndarray) -> None:
    """Both drives' keyframes before and after the worker, beside the truth (bird's-eye, x-z)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = np.array([gt[starts[kf.session_id] + kf.frame_index][:3, 3] for kf in kfs])
    after = np.array([pose_matrix(kf.pose)[:, 3] for kf in kfs])
    R, t, _ = G.umeyama_alignment(after, truth, with_scale=False)
    fig, ax = plt.subplots(figsize=(8, 7))
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], color="0.7", lw=4, label="truth")
    for sid, colour, name in zip(sorted(starts), ("tab:blue", "tab:orange"), ("A", "B"), strict=True):
        rows = [i for i, kf in enumerate(kfs) if kf.session_id == sid]
        old = np.array([before[kfs[i].id][:, 3] for i in rows]) @ R.T + t
        new = after[rows] @ R.T + t
        ax.plot(old[:, 0], old[:, 2], ls="--", lw=1, color=colour, label=f"vehicle {name}, own frame (before)")
        ax.plot(new[:, 0], new[:, 2], lw=1.5, color=colour, label=f"vehicle {name}, aligned (after)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    ax.set_title("make demo: two vehicles in one map")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
