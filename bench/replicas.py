"""Replica propagation: how soon what one `atdn serve` ingests is in another one's index.

    python -m bench.replicas [--batches 60] [--batch 4] [--postgres-url URL] [--poll-s 5]

Two `atdn serve` processes, A and B, on one fresh Postgres database (made on the server that
``--postgres-url`` reaches, dropped at the end), each with its own data folder and so its own
FAISS indexes; API keys and the in-process worker off. Batches of a rendered drive go through
A one at a time, each after a random pause (uniform, up to the poll interval in the poll run,
so that the batches do not fall in step with the poll; up to 0.1 s in the notify run). After
each, B's ``/metrics`` is read in a tight loop until B's index of the map holds the batch's
keyframes; the delay runs from A's answer (A commits, and Postgres sends the notification,
just before it answers) to the first read that shows them, so it includes one read of
``/metrics`` (its cost is reported beside it). Two runs, each on its own pair of processes and
its own map:

- **notify**: ``ATDN_REPLICA_POLL_S=600``, so nothing but LISTEN/NOTIFY explains a delay
  under ten minutes;
- **poll**: ``ATDN_REPLICA_LISTEN=false`` and the poll at ``--poll-s`` (the setting's default,
  5 s): the safety net alone, the baseline.

Reported: the delay's p50, p99 and max per run, and A's ingest time per batch, as a markdown
table and ``runs/bench/replicas.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg
from prometheus_client.parser import text_string_to_metric_families
from psycopg import sql

from bench._common import (
    DEFAULT_WEIGHTS,
    REPO,
    Drive,
    check_weights,
    command_line,
    fmt,
    free_port,
    machine,
    percentiles,
    render_drive,
    write_json,
)

MODULE = "bench.replicas"
DEFAULT_POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, default=60, help="batches measured per run (at least 50 for a p99)")
    parser.add_argument("--batch", type=int, default=4, help="frames per batch")
    parser.add_argument("--poll-s", type=float, default=None, help="the poll of the baseline (default: the setting's)")
    parser.add_argument("--postgres-url", default=DEFAULT_POSTGRES, help="a maintenance database of the server")
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "replicas.json")
    args = parser.parse_args(argv)
    from app.core.config import Settings

    poll_s = args.poll_s if args.poll_s is not None else float(Settings.model_fields["replica_poll_s"].default)
    vo, mapper = check_weights(args.weights)
    command = command_line(MODULE, argv)
    t_start = time.perf_counter()
    runs: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="atdn-replicas-") as tmp:
        work = Path(tmp)
        print(f"command: {command}")
        # one batch more than those measured: the first only loads B's index
        drive, render_s = render_drive(work / "drive", frames=(args.batches + 1) * args.batch, seed=505)
        print(f"rendered {len(drive)} frames in {render_s:.1f} s")
        with fresh_database(args.postgres_url) as database_url:
            from app.db import migrate

            migrate.upgrade(database_url)
            base = {
                "ATDN_DATABASE_URL": database_url,
                "ATDN_VO_WEIGHTS": str(vo),
                "ATDN_MAPPER_WEIGHTS": str(mapper),
                "ATDN_WORKER": "false",
                "ATDN_AUTH": "off",
                "ATDN_MIGRATE_ON_START": "false",
            }
            modes = {
                "notify": {"ATDN_REPLICA_LISTEN": "true", "ATDN_REPLICA_POLL_S": "600"},
                "poll": {"ATDN_REPLICA_LISTEN": "false", "ATDN_REPLICA_POLL_S": str(poll_s)},
            }
            for mode, settings in modes.items():
                envs = [{**base, **settings, "ATDN_DATA_DIR": str(work / mode / name)} for name in ("a", "b")]
                jitter_s = poll_s if mode == "poll" else 0.1
                with serve_pair(envs, work / mode) as (a_url, b_url):
                    runs[mode] = measure(
                        a_url, b_url, drive, batches=args.batches, batch=args.batch, name=mode, jitter_s=jitter_s
                    )
                runs[mode]["settings"] = settings
                delay = runs[mode]["delay_ms"]
                print(f"  {mode}: p50 {fmt(delay['p50'])} ms, p99 {fmt(delay['p99'])} ms")
    seconds = time.perf_counter() - t_start
    print()
    print("\n".join(table(runs, poll_s)))
    payload = {
        "command": command,
        "machine": machine(),
        "drive": {"frames": len(drive), "width": 416, "height": 128, "render_s": round(render_s, 1)},
        "batch_frames": args.batch,
        "runs": runs,
        "seconds": round(seconds, 1),
    }
    out = write_json(args.json, payload)
    print(f"\nran {seconds:.0f} s; wrote {out}")


def measure(
    a_url: str, b_url: str, drive: Drive, *, batches: int, batch: int, name: str, jitter_s: float
) -> dict[str, Any]:
    """Upload ``batches`` batches through A, each after a pause of up to ``jitter_s`` and timed
    until B's index holds its keyframes."""
    rng = np.random.default_rng(7)
    delays: list[float] = []
    ingests: list[float] = []
    metric_reads: list[float] = []
    without_keyframes = 0
    with httpx.Client(base_url=a_url, timeout=120) as on_a, httpx.Client(base_url=b_url, timeout=120) as on_b:
        map_id = on_a.post("/v1/maps", json={"name": f"replicas-{name}"}).json()["id"]
        sid = on_a.post(f"/v1/maps/{map_id}/sessions", json={"vehicle_id": "car", "camera": drive.camera}).json()["id"]
        _upload(on_a, sid, drive, 0, batch)
        r = on_b.post(f"/v1/maps/{map_id}/relocalize", files={"image": ("q.png", drive.pngs[0], "image/png")})
        r.raise_for_status()  # B now holds the map (its index and poses), as a replica that served it does
        held = index_vectors(on_b, map_id)
        if held is None:
            sys.exit(f"B did not load map {map_id}'s index on a relocalization")
        for start in range(batch, (batches + 1) * batch, batch):
            time.sleep(float(rng.uniform(0.0, jitter_s)))
            t0 = time.perf_counter()
            added = _upload(on_a, sid, drive, start, start + batch)["keyframes_added"]
            t_answer = time.perf_counter()
            ingests.append((t_answer - t0) * 1000)
            if not added:
                without_keyframes += 1
                continue
            held += added
            while True:
                t_read = time.perf_counter()
                seen = index_vectors(on_b, map_id) or 0
                metric_reads.append((time.perf_counter() - t_read) * 1000)
                if seen >= held:
                    break
            delays.append((time.perf_counter() - t_answer) * 1000)
    return {
        "batches": batches,
        "pause_s": [0.0, jitter_s],
        "measured": len(delays),
        "without_keyframes": without_keyframes,
        "delay_ms": {**percentiles(delays, (50, 95, 99)), "max": max(delays, default=None)},
        "ingest_ms": percentiles(ingests, (50, 99)),
        "metrics_read_ms": percentiles(metric_reads, (50, 99)),
        "delays_ms": [round(d, 2) for d in delays],
    }


def table(runs: dict[str, Any], poll_s: float) -> list[str]:
    label = {"notify": "LISTEN/NOTIFY (poll 600 s)", "poll": f"poll only, every {poll_s:g} s (NOTIFY off)"}
    lines = [
        "| A's answer → B's index holds the batch | batches | p50 ms | p99 ms | max ms | A's ingest p50 ms "
        "| one /metrics read p50 ms |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for mode, run in runs.items():
        d = run["delay_ms"]
        lines.append(
            f"| {label[mode]} | {run['measured']} | {fmt(d['p50'])} | {fmt(d['p99'])} | {fmt(d['max'])} "
            f"| {fmt(run['ingest_ms']['p50'], 0)} | {fmt(run['metrics_read_ms']['p50'])} |"
        )
    return lines


def index_vectors(http: httpx.Client, map_id: int) -> int | None:
    """How many vectors the server's index of the map holds (None: not loaded there)."""
    for family in text_string_to_metric_families(http.get("/metrics").text):
        for sample in family.samples:
            if sample.name == "atdn_index_vectors" and sample.labels.get("map_id") == str(map_id):
                return int(sample.value)
    return None


def _upload(http: httpx.Client, sid: int, drive: Drive, start: int, stop: int) -> dict[str, Any]:
    files = [("images", (f"{i:06d}.png", drive.pngs[i], "image/png")) for i in range(start, stop)]
    meta = {"frames": [{"index": i, "timestamp": float(drive.times[i])} for i in range(start, stop)]}
    r = http.post(f"/v1/sessions/{sid}/frames", files=files, data={"meta": json.dumps(meta)})
    r.raise_for_status()
    return dict(r.json())


# --------------------------------------------------------------------------- processes and database


@contextmanager
def serve_pair(envs: list[dict[str, str]], log_dir: Path, start_timeout_s: float = 300.0) -> Iterator[list[str]]:
    """`atdn serve` once per environment, side by side on loopback ports; yields their URLs."""
    log_dir.mkdir(parents=True, exist_ok=True)
    procs: list[tuple[subprocess.Popen[bytes], str, Path]] = []
    try:
        for i, env in enumerate(envs):
            port = free_port()
            log = log_dir / f"serve-{i}.log"
            with log.open("ab") as out:
                cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--log-level", "warning"]
                proc = subprocess.Popen(cmd, env={**os.environ, **env}, stdout=out, stderr=out, cwd=REPO)
            procs.append((proc, f"http://127.0.0.1:{port}", log))
        deadline = time.monotonic() + start_timeout_s
        for proc, url, log in procs:
            while True:
                if proc.poll() is not None:
                    sys.exit(f"atdn serve exited during start-up: {log.read_text()[-2000:]}")
                try:
                    if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    sys.exit(f"atdn serve did not start within {start_timeout_s:.0f} s: {log.read_text()[-2000:]}")
                time.sleep(0.1)
        yield [url for _, url, _ in procs]
    finally:
        for proc, _, _ in procs:
            proc.terminate()
        for proc, _, _ in procs:
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)


@contextmanager
def fresh_database(maintenance_url: str) -> Iterator[str]:
    """A new database on the server of ``maintenance_url``; yields its SQLAlchemy URL, drops it after."""
    from sqlalchemy.engine import make_url

    from app.db.notify import libpq_url

    name = f"atdn_bench_{uuid.uuid4().hex[:12]}"
    try:
        admin = psycopg.connect(libpq_url(maintenance_url), autocommit=True, connect_timeout=5)
    except psycopg.Error as exc:
        sys.exit(f"cannot reach Postgres at {make_url(maintenance_url).render_as_string()}: {exc}")
    with admin:
        admin.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
    try:
        yield make_url(maintenance_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(libpq_url(maintenance_url), autocommit=True) as admin:
            admin.execute(sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name)))


if __name__ == "__main__":
    main()
