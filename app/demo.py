"""``make demo``: the main job end to end, on the embedded default (SQLite).

1. Start the service (``atdn serve``, a real uvicorn on a loopback port).
2. Render a synthetic drive (``atdn synth``), and a second pass of the same street with other
   exposure and noise, whose frames are never uploaded: the held-out queries.
3. Upload the drive through the vehicle client, with progress.
4. Relocalize held-out frames and print how far the answers are from the ground truth.
5. Export the map bundle and the KITTI trajectory.
6. Evaluate the trajectory with ``atdn eval odometry`` (and plot it, Fig. 3/4).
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "demo", help="where everything is written")
    parser.add_argument("--frames", type=int, default=400, help="frames of the synthetic drive")
    parser.add_argument("--seed", type=int, default=501, help="world seed of the drive")
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared", help="unused; kept for make")
    args = parser.parse_args(argv)

    from clients import Camera, MapClient
    from models import geometry as G  # noqa: N812 (the maths module, as everywhere in models/)
    from models.data.kitti import KittiSequence, read_kitti_poses

    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    data, drives = out / "service-data", out / "drives"
    out.mkdir(parents=True)
    t_start = time.time()

    _say(f"1. start the service (SQLite in {data})")
    port = _free_port()
    env = {**os.environ, "ATDN_DATA_DIR": str(data), "ATDN_VO_MODE": os.environ.get("ATDN_VO_MODE", "geometric")}
    env.pop("ATDN_DATABASE_URL", None)
    log = (out / "service.log").open("w")
    server = subprocess.Popen(
        [*ATDN, "serve", "--port", str(port), "--log-level", "warning"], env=env, stdout=log, stderr=log
    )
    url = f"http://127.0.0.1:{port}"
    try:
        _say(f"2. render a {args.frames}-frame synthetic drive, and a second pass for held-out queries")
        common = [
            "--out",
            str(drives),
            "--frames",
            str(args.frames),
            "--seed",
            str(args.seed),
            "--photometric",
            "--vibration",
        ]
        _run([*ATDN, "synth", "--sequence", "01", *common])
        _run([*ATDN, "synth", "--sequence", "02", *common, "--photo-seed", str(args.seed + 1000)])

        with MapClient(base_url=url, timeout=120) as client:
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

            _say("3. upload the drive through the vehicle client")
            seq = KittiSequence.open(drives, "01")
            k = seq.intrinsics
            m = client.create_map("demo street", description=f"atdn synth --seed {args.seed}")
            session = client.create_session(
                m.id,
                vehicle_id="demo-car",
                camera=Camera(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height),
            )
            summary = client.upload_sequence(session, list(seq.image_paths), batch_size=32, timestamps=list(seq.times))
            print(
                f"uploaded {summary.frames_sent} frames in {summary.seconds:.1f} s "
                f"({summary.frames_per_s:.0f} frames/s), {summary.keyframes_added} keyframes"
            )

            _say("4. relocalize held-out frames (the second pass: other exposure and noise, never uploaded)")
            gt = seq.require_poses()
            gt_map = np.stack([G.relative_pose(gt[0], p) for p in gt])  # the map frame is the session's first frame
            # the map's own belief of where each place is: the VO pose of the uploaded frame there
            # (the revisit drives the same poses); against the truth the answer also carries the
            # map's drift
            (out / "trajectory.txt").write_text(client.trajectory(session.id, "kitti"))
            vo_map = read_kitti_poses(out / "trajectory.txt")
            revisit = KittiSequence.open(drives, "02")
            errors, drift_errors, outliers = [], [], 0
            print("  frame  keyframe  confidence  off the map's pose  off the truth")
            for i in range(7, args.frames, max(1, args.frames // 24)):
                ans = client.relocalize(m.id, revisit.image_paths[i])
                pose = G.to_homogeneous(np.array(ans.pose))
                err = float(np.linalg.norm(pose[:3, 3] - vo_map[i][:3, 3]))
                err_gt = float(np.linalg.norm(pose[:3, 3] - gt_map[i][:3, 3]))
                errors.append(err)
                drift_errors.append(err_gt)
                outliers += int(ans.is_outlier)
                flag = "  outlier" if ans.is_outlier else ""
                print(f"  {i:5d}  {ans.keyframe_id:8d}  {ans.confidence:10.2f}  {err:15.2f} m  {err_gt:10.2f} m{flag}")
            errs, errs_gt = np.array(errors), np.array(drift_errors)

            _say("5. export the map bundle and the KITTI trajectory")
            bundle = client.export_map(m.id, "bundle", dest=out / "map.atdn.zip")
            print(f"wrote {bundle} and {out / 'trajectory.txt'}")

        _say("6. evaluate the trajectory with atdn eval odometry")
        (out / "gt.txt").write_text((drives / "poses" / "01.txt").read_text())
        est = read_kitti_poses(out / "trajectory.txt")
        aligned = np.stack([gt[0] @ p for p in est])  # back into the world frame of the ground truth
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
        print(f"drive            {args.frames} frames, {G.path_lengths(gt)[-1]:.0f} m, world seed {args.seed}")
        print(f"upload           {summary.frames_per_s:.0f} frames/s through HTTP, {summary.keyframes_added} keyframes")
        print(
            f"odometry         t_err {metrics['t_err_percent']:.2f} %  r_err {metrics['r_err_deg_per_m']:.4f} deg/m  "
            f"ATE {metrics['ate_rmse_m']:.2f} m"
        )
        print(
            f"relocalization   {len(errs)} held-out queries: median {np.median(errs):.2f} m from the map's pose "
            f"({np.mean(errs < 5):.0%} within 5 m), {np.median(errs_gt):.2f} m from the truth (map drift included), "
            f"{outliers} flagged as outliers"
        )
        print(f"files            {out}: map.atdn.zip, trajectory.txt, trajectory.png, service.log")
        print(f"took             {time.time() - t_start:.0f} s")
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()
        print("service stopped")


if __name__ == "__main__":
    main()
