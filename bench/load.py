"""Load test: N vehicles uploading and M clients relocalizing against a real uvicorn on loopback.

    python -m bench.load [--vehicles 8] [--relocalizers 4] [--seconds 60] [--database-url URL]

The service runs as `atdn serve` does (API keys on, the map-building worker in-process), in
a thread of this process on 127.0.0.1, on a fresh SQLite file or the given Postgres database.
Each vehicle drives its own session of a rendered drive in batches of 16 frames with an
Idempotency-Key, and starts the drive over in a new session when it runs out of frames; each
relocalizer queries frames of the drive. Loops are bounded by ``--seconds`` and stop by
themselves. Reported: requests and frames per second, p50/p95/p99 latency per kind, every
error, and a final check that the database and the index hold exactly what was acknowledged.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench._common import (
    DEFAULT_WEIGHTS,
    REPO,
    command_line,
    live_server,
    machine,
    percentiles,
    quiet_index_log,
    render_drive,
    service_settings,
    set_threads,
    write_json,
)

BATCH = 16


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicles", type=int, default=8)
    parser.add_argument("--relocalizers", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--frames", type=int, default=96, help="frames of the rendered drive each vehicle uploads")
    parser.add_argument("--database-url", default=None)
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "load.json")
    args = parser.parse_args(argv)
    set_threads(2)
    quiet_index_log()

    from app.services import access

    work = Path(tempfile.mkdtemp(prefix="atdn-load-"))
    drive, _ = render_drive(work / "drive", frames=args.frames, seed=404)
    settings = service_settings(
        work / "data", weights=args.weights, database_url=args.database_url, auth=True, worker=True
    )
    latencies: dict[str, list[float]] = defaultdict(list)
    errors: list[str] = []
    acknowledged: dict[int, int] = defaultdict(int)  # session id -> frames acknowledged
    lock = threading.Lock()
    with live_server(settings) as server:
        key = access.create_key(server.services.sessions, role="admin", name="load").key
        headers = {"Authorization": f"Bearer {key}"}
        with httpx.Client(base_url=server.base_url, headers=headers, timeout=300) as http:
            map_id = http.post("/v1/maps", json={"name": "load"}).json()["id"]
        stop_at = time.monotonic() + args.seconds

        def record(kind: str, seconds: float, response: httpx.Response | None, what: str) -> None:
            with lock:
                latencies[kind].append(seconds)
                if response is None or response.status_code >= 400:
                    errors.append(f"{what}: {'no answer' if response is None else response.status_code}")

        def vehicle(v: int) -> None:
            with httpx.Client(base_url=server.base_url, headers=headers, timeout=300) as c:
                while time.monotonic() < stop_at:
                    s = c.post(f"/v1/maps/{map_id}/sessions", json={"vehicle_id": f"car-{v}", "camera": drive.camera})
                    sid = s.json()["id"]
                    for start in range(0, len(drive), BATCH):
                        if time.monotonic() >= stop_at:
                            return
                        stop = min(len(drive), start + BATCH)
                        files = [("images", (f"{i:06d}.png", drive.pngs[i], "image/png")) for i in range(start, stop)]
                        meta = {
                            "frames": [{"index": i, "timestamp": float(drive.times[i])} for i in range(start, stop)]
                        }
                        t0 = time.perf_counter()
                        try:
                            r = c.post(
                                f"/v1/sessions/{sid}/frames",
                                files=files,
                                data={"meta": json.dumps(meta)},
                                headers={"Idempotency-Key": f"{sid}-{start}"},
                            )
                        except httpx.HTTPError as exc:
                            record("upload", time.perf_counter() - t0, None, f"upload ({exc})")
                            return
                        record("upload", time.perf_counter() - t0, r, "upload")
                        if r.status_code == 200:
                            with lock:
                                acknowledged[sid] += stop - start

        def relocalizer(k: int) -> None:
            rng = np.random.default_rng(k)
            with httpx.Client(base_url=server.base_url, headers=headers, timeout=300) as c:
                while time.monotonic() < stop_at:
                    png = drive.pngs[int(rng.integers(len(drive)))]
                    t0 = time.perf_counter()
                    try:
                        r = c.post(f"/v1/maps/{map_id}/relocalize", files={"image": ("q.png", png, "image/png")})
                    except httpx.HTTPError as exc:
                        record("relocalize", time.perf_counter() - t0, None, f"relocalize ({exc})")
                        continue
                    # 404 while the map has no keyframes yet, in the first second
                    if r.status_code == 404 and "no keyframes" in r.text:
                        time.sleep(0.2)
                        continue
                    record("relocalize", time.perf_counter() - t0, r, "relocalize")

        def health() -> None:
            with httpx.Client(base_url=server.base_url, timeout=60) as c:
                while time.monotonic() < stop_at:
                    t0 = time.perf_counter()
                    r = c.get("/health")
                    record("health", time.perf_counter() - t0, r, "health")
                    time.sleep(0.1)

        threads = [threading.Thread(target=vehicle, args=(v,)) for v in range(args.vehicles)]
        threads += [threading.Thread(target=relocalizer, args=(k,)) for k in range(args.relocalizers)]
        threads.append(threading.Thread(target=health))
        t_start = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join(args.seconds + 600)
        wall = time.monotonic() - t_start

        # the final check: what was acknowledged is exactly what is stored and indexed
        with httpx.Client(base_url=server.base_url, headers=headers, timeout=300) as c:
            stored = {sid: c.get(f"/v1/sessions/{sid}").json()["frame_count"] for sid in acknowledged}
            kfs = c.get(f"/v1/maps/{map_id}/keyframes?limit=10000").json()
        index = server.services.index.index(map_id)
        index_ids = set() if index is None else set(index.ids().tolist())
        check = {
            "frames_acknowledged": sum(acknowledged.values()),
            "frames_stored": sum(stored.values()),
            "sessions_match": all(stored[s] == acknowledged[s] for s in acknowledged),
            "keyframes_in_db": kfs["count"],
            "keyframes_in_index": len(index_ids),
            "index_matches_db": index_ids == {k["id"] for k in kfs["data"]},
        }
    out: dict[str, Any] = {
        "command": command_line("bench.load", argv),
        "machine": machine(),
        "database": "sqlite" if args.database_url is None else "postgresql",
        "vehicles": args.vehicles,
        "relocalizers": args.relocalizers,
        "seconds": round(wall, 1),
        "frames_per_s": round(check["frames_acknowledged"] / wall, 1),
        "requests": {k: len(v) for k, v in latencies.items()},
        "requests_per_s": {k: round(len(v) / wall, 2) for k, v in latencies.items()},
        "latency_ms": {
            k: {q: None if x is None else round(1000 * x, 1) for q, x in percentiles(v, (50, 95, 99)).items()}
            for k, v in latencies.items()
        },
        "errors": len(errors),
        "error_samples": errors[:10],
        "final_check": check,
    }
    print(json.dumps(out, indent=1))
    write_json(args.json, out)


if __name__ == "__main__":
    main()
