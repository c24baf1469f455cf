"""Ingest throughput: the vision pipeline alone, the in-process ingest, and HTTP with the client.

    .venv/bin/python -m bench.ingest                            # 512 frames at 416x128, batches 1, 8, 32
    .venv/bin/python -m bench.ingest --quick --weights /tmp/interim   # a seconds-long smoke run

One drive is rendered with the real renderer (``models.data.synth``) and its PNG bytes are
kept in memory. The same frames then go, once per batch size and row, through:

1. **pipeline**: ``decode_image`` (the service's decoder) + ``resize_for_network`` +
   ``Pipeline.process_batch`` (flow, VO, encoder, keyframe choice), called directly: the
   baseline, with no database and no HTTP;
2. **ingest**: ``app.services.ingest.ingest_frames`` in process (decoding, the pipeline, the
   SQLite/Postgres transaction, the FAISS add), with an Idempotency-Key per batch as the
   client sends, so its database work is the HTTP path's;
3. **http**: a real uvicorn on a loopback port (a background thread of this process) serving
   ``create_app(settings, pipeline=...)`` on a fresh data dir, fed by
   ``clients.MapClient.upload_sequence`` (multipart, Idempotency-Key, JSON answers), twice:
   as deployed, with the map-building worker verifying loops beside the uploads, and with the
   worker off (``ATDN_WORKER=false``), which separates what HTTP costs from what the worker takes.

All three share one loaded ``Pipeline``, so the models and their weights are the same, and all
three compute off the main thread: the service runs ``process_batch`` in a worker thread of
its thread pool, so rows 1 and 2 run in one worker thread of their own. (torch's OpenMP
threads can behave very differently when called from the main thread: on a loaded 2-core box
the same encoder call ran 10x slower there than in a worker thread.)
frames/s = frames / wall seconds of the whole run of a row; before each row one small batch
warms it up (a throwaway selector or session). HTTP+DB overhead = 1 - http fps / pipeline fps.
The numbers also go to ``--json``; the command, the load average, the VO mode and the
pipeline's own stage seconds (``pipeline.times``) are printed with the table.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import uuid
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from bench._common import (
    DEFAULT_WEIGHTS,
    REPO,
    Drive,
    check_weights,
    command_line,
    default_vo_mode,
    fmt,
    live_server,
    machine,
    quiet_index_log,
    render_drive,
    service_settings,
    set_threads,
    stage_delta,
    stage_seconds,
    write_json,
)

MODULE = "bench.ingest"
DEFAULT_JSON = REPO / "runs" / "bench" / "ingest.json"
WARMUP_FRAMES = 8


def _warmup_frames(batch: int, n: int) -> int:
    """Frames of a row's warm-up: one batch of up to WARMUP_FRAMES, and at least 2 so that VO
    runs (a first batch of one frame has no pair; at batch size 1 the warm-up is 2 batches)."""
    return min(max(batch, 2), WARMUP_FRAMES, n)


def _batches(n: int, size: int) -> list[range]:
    return [range(s, min(s + size, n)) for s in range(0, n, size)]


# --------------------------------------------------------------------------- 1. the pipeline alone


def _pipeline_pass(pipeline: Any, drive: Drive, frames: Sequence[int], batch: int, max_pixels: int) -> int:
    """Decode + resize + process_batch over ``frames`` in batches; returns the keyframes chosen."""
    from app.services.images import decode_image
    from app.services.pipeline import resize_for_network
    from models.keyframes import KeyframeSelector

    size = (drive.intrinsics.width, drive.intrinsics.height)
    net_size = pipeline.image_size
    intrinsics = drive.intrinsics.scaled(*net_size)
    version = pipeline.default_encoder_version
    selector = KeyframeSelector(pipeline.keyframe_config)
    tail_image = tail_pose = None
    keyframes = 0
    for chunk in _batches(len(frames), batch):
        rgb = [
            decode_image(drive.pngs[frames[k]], name=f"frame {frames[k]}", max_pixels=max_pixels, expect_size=size)
            for k in chunk
        ]
        images = resize_for_network(rgb, net_size)
        out = pipeline.process_batch(
            images=images,
            intrinsics=intrinsics,
            tail_image=tail_image,
            tail_pose=tail_pose,
            selector=selector,
            encoder_version=version,
        )
        tail_image, tail_pose = images[-1], out.poses[-1]
        keyframes += len(out.keyframes)
    return keyframes


def run_pipeline(pipeline: Any, drive: Drive, batch: int, max_pixels: int) -> dict[str, Any]:
    n = len(drive)
    _pipeline_pass(pipeline, drive, list(range(_warmup_frames(batch, n))), batch, max_pixels)
    before = stage_seconds(pipeline)
    t0 = time.perf_counter()
    keyframes = _pipeline_pass(pipeline, drive, list(range(n)), batch, max_pixels)
    wall = time.perf_counter() - t0
    return {
        "frames": n,
        "wall_s": round(wall, 4),
        "fps": n / wall,
        "keyframes": keyframes,
        "stages": stage_delta(stage_seconds(pipeline), before),
    }


# --------------------------------------------------------------------------- 2. ingest_frames in process


def _ingest_pass(services: Any, drive: Drive, session_id: int, frames: range, batch: int) -> int:
    from app.services.ingest import Upload, ingest_frames
    from clients._base import batch_digest, idempotency_key
    from clients.schemas import FrameMeta

    keyframes = 0
    for chunk in _batches(len(frames), batch):
        idx = [frames[k] for k in chunk]
        images = [drive.pngs[i] for i in idx]
        metas = [FrameMeta(i, float(drive.times[i])) for i in idx]
        key = idempotency_key(session_id, idx[0], batch_digest(images, metas))
        code, body = ingest_frames(
            services,
            session_id=session_id,
            uploads=[Upload(filename=f"{i:06d}.png", data=d) for i, d in zip(idx, images, strict=True)],
            meta=json.dumps({"frames": [m.to_json() for m in metas]}),
            idempotency_key=key,
        )
        if code != 200 or len(body["frames"]) != len(idx):
            raise RuntimeError(f"ingest of frames {idx[0]}..{idx[-1]} answered {code}: {str(body)[:200]}")
        keyframes += int(body["keyframes_added"])
    return keyframes


def run_ingest(services: Any, drive: Drive, batch: int, tag: str) -> dict[str, Any]:
    from app.services import maps

    n = len(drive)
    m = maps.create_map(services, name=f"bench-ingest-b{batch}-{tag}")
    warm_session = maps.create_session(services, map_id=m["id"], vehicle_id="warm-up", camera=drive.camera)
    _ingest_pass(services, drive, warm_session["id"], range(_warmup_frames(batch, n)), batch)
    session = maps.create_session(services, map_id=m["id"], vehicle_id=f"car-b{batch}", camera=drive.camera)
    before = stage_seconds(services.pipeline)
    t0 = time.perf_counter()
    keyframes = _ingest_pass(services, drive, session["id"], range(n), batch)
    wall = time.perf_counter() - t0
    return {
        "frames": n,
        "wall_s": round(wall, 4),
        "fps": n / wall,
        "keyframes": keyframes,
        "map_id": m["id"],
        "stages": stage_delta(stage_seconds(services.pipeline), before),
    }


# --------------------------------------------------------------------------- 3. HTTP + the client


def run_http(client: Any, pipeline: Any, drive: Drive, batch: int, tag: str) -> dict[str, Any]:
    from clients.schemas import Camera

    n = len(drive)
    camera = Camera(**drive.camera)
    m = client.create_map(f"bench-http-b{batch}-{tag}")
    warm_session = client.create_session(m.id, vehicle_id="warm-up", camera=camera)
    w = _warmup_frames(batch, n)
    client.upload_sequence(
        warm_session, list(drive.paths[:w]), batch_size=batch, timestamps=list(drive.times[:w]), progress=False
    )
    session = client.create_session(m.id, vehicle_id=f"car-b{batch}", camera=camera)
    before = stage_seconds(pipeline)
    t0 = time.perf_counter()
    summary = client.upload_sequence(
        session, list(drive.paths), batch_size=batch, timestamps=[float(t) for t in drive.times], progress=False
    )
    wall = time.perf_counter() - t0
    if summary.frames_sent != n:
        raise RuntimeError(f"upload_sequence stored {summary.frames_sent} of {n} frames")
    return {
        "frames": n,
        "wall_s": round(wall, 4),
        "fps": n / wall,
        "keyframes": summary.keyframes_added,
        "batches": summary.batches,
        "retries": summary.retries,
        "client_seconds": round(summary.seconds, 4),
        "map_id": m.id,
        "stages": stage_delta(stage_seconds(pipeline), before),
    }


# --------------------------------------------------------------------------- report


def _table(rows: list[dict[str, Any]], frames: int) -> list[str]:
    lines = [
        f"Ingest throughput, {frames} frames per row (frames/s = frames / wall s; one run per row after a warm-up)",
        "",
        "| batch size | in-process pipeline fps | in-process ingest (with DB) fps | HTTP+client fps "
        "| HTTP+DB overhead % | HTTP, worker off, fps | its overhead % |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['batch_size']} | {fmt(r['pipeline']['fps'], 2)} | {fmt(r['ingest']['fps'], 2)} "
            f"| {fmt(r['http']['fps'], 2)} | {fmt(r['http_overhead_pct'], 1)} "
            f"| {fmt(r['http_no_worker']['fps'], 2)} | {fmt(r['http_no_worker_overhead_pct'], 1)} |"
        )
    lines += [
        "",
        "| batch size | row | wall s | keyframes | VO s | encoder s |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        for mode in ("pipeline", "ingest", "http", "http_no_worker"):
            x = r[mode]
            st = x["stages"]
            lines.append(
                f"| {r['batch_size']} | {mode} | {x['wall_s']:.2f} | {x['keyframes']} "
                f"| {st.get('vo', {}).get('seconds', 0.0):.2f} | {st.get('encoder', {}).get('seconds', 0.0):.2f} |"
            )
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m bench.ingest", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=None, help="frames of the rendered drive (default 512)")
    ap.add_argument("--batch-sizes", default="1,8,32", help="comma-separated batch sizes (default 1,8,32)")
    ap.add_argument("--width", type=int, default=416)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0, help="world / route seed of the rendered drive")
    ap.add_argument("--render-workers", type=int, default=2)
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS, help="folder with vo.pt and mapper.pt")
    ap.add_argument(
        "--vo-mode", choices=("net", "hybrid", "geometric"), default=None, help="default: the Settings default"
    )
    ap.add_argument("--database-url", default=None, help="SQLAlchemy URL; default: SQLite in a temp data dir")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument(
        "--plain-flow",
        action="store_true",
        help="VO's rotation on the plain flow, without the warp pass (ATDN_VO_WARP_REFINE=false; before 21 December)",
    )
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON, help=f"where the numbers go (default {DEFAULT_JSON})")
    ap.add_argument("--quick", action="store_true", help="a seconds-long smoke run: --frames defaults to 32")
    args = ap.parse_args(argv)

    if args.frames is None:  # an explicit --frames wins over --quick
        args.frames = 32 if args.quick else 512
    sizes = sorted({int(s) for s in args.batch_sizes.split(",") if s.strip()})
    from app.core.config import Settings

    most = int(Settings.model_fields["max_batch_frames"].default)
    if args.frames < 2 or not sizes or min(sizes) < 1 or max(sizes) > most:
        ap.error(f"--frames must be >= 2 and every batch size in 1..{most} (the service's max_batch_frames)")
    command = command_line(MODULE, argv)
    check_weights(args.weights)  # before minutes of rendering
    set_threads(args.threads)
    quiet_index_log()

    from app.services.container import build_pipeline, build_services
    from clients import MapClient

    tag = uuid.uuid4().hex[:8]  # map names stay unique on a shared --database-url
    with tempfile.TemporaryDirectory(prefix="bench_ingest_") as tmp_name:
        tmp = Path(tmp_name)
        before_load = machine()
        print(f"command: {command}")
        print(f"machine: {before_load['cpus']} CPUs, load average {before_load['load_average']}")
        drive, render_s = render_drive(
            tmp / "drive",
            frames=args.frames,
            seed=args.seed,
            width=args.width,
            height=args.height,
            workers=args.render_workers,
        )
        print(f"rendered {len(drive)} frames {args.width}x{args.height} in {render_s:.1f} s")

        def settings_for(name: str, **overrides: Any) -> Any:
            return service_settings(
                tmp / name,
                weights=args.weights,
                database_url=args.database_url,
                vo_mode=args.vo_mode,
                vo_warp_refine=not args.plain_flow,
                **overrides,
            )

        base = settings_for("pipeline")
        pipeline = build_pipeline(base)
        t0 = time.perf_counter()
        pipeline.load()
        print(f"models loaded in {time.perf_counter() - t0:.1f} s: {pipeline.versions()}")
        print(
            f"vo_mode: {base.vo_mode} (Settings default: {default_vo_mode()}); database: "
            f"{'given --database-url' if args.database_url else 'SQLite in a temp data dir'}"
        )

        rows: list[dict[str, Any]] = [{"batch_size": b} for b in sizes]
        worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bench-worker")
        for r in rows:
            r["pipeline"] = worker.submit(
                run_pipeline, pipeline, drive, r["batch_size"], base.max_image_pixels
            ).result()
            print(f"  pipeline  batch {r['batch_size']:>3}: {r['pipeline']['fps']:.2f} frames/s")

        services = build_services(settings_for("ingest"), pipeline)
        try:
            database_kind = services.database_kind
            for r in rows:
                r["ingest"] = worker.submit(run_ingest, services, drive, r["batch_size"], tag).result()
                print(f"  ingest    batch {r['batch_size']:>3}: {r['ingest']['fps']:.2f} frames/s")
            if args.database_url:
                from app.services import maps

                for r in rows:
                    maps.delete_map(services, map_id=r["ingest"]["map_id"])
        finally:
            services.close()
            worker.shutdown()

        # the service as deployed runs the map-building worker beside the uploads; the same
        # service without it separates what HTTP costs from what the worker takes
        for mode, overrides in (("http", {}), ("http_no_worker", {"worker": False})):
            with (
                live_server(settings_for(mode, **overrides), pipeline=pipeline) as server,
                MapClient(base_url=server.base_url, timeout=600.0, retries=0) as client,
            ):
                for r in rows:
                    r[mode] = run_http(client, pipeline, drive, r["batch_size"], f"{tag}-{mode}")
                    print(f"  {mode:<15} batch {r['batch_size']:>3}: {r[mode]['fps']:.2f} frames/s")
                if args.database_url:
                    for r in rows:
                        client.delete_map(r[mode]["map_id"])

        for r in rows:
            r["http_overhead_pct"] = 100.0 * (1.0 - r["http"]["fps"] / r["pipeline"]["fps"])
            r["http_no_worker_overhead_pct"] = 100.0 * (1.0 - r["http_no_worker"]["fps"] / r["pipeline"]["fps"])
            r["ingest_overhead_pct"] = 100.0 * (1.0 - r["ingest"]["fps"] / r["pipeline"]["fps"])

        after = machine()
        print()
        print("\n".join(_table(rows, len(drive))))
        print()
        print(
            f"vo_mode: {base.vo_mode}; database: {database_kind}; image {args.width}x{args.height}; "
            f"torch threads {after['torch_threads']}; load average after: {after['load_average']}"
        )
        print(f"pipeline.times (whole run, warm-ups included): {json.dumps(stage_seconds(pipeline))}")
        print(
            "uvicorn runs in a thread of this process (client and server share its GIL and cores); "
            "the in-process rows run in a worker thread, as the service's requests do."
        )
        print(f"command: {command}")

        payload = {
            "benchmark": MODULE,
            "command": command,
            "frames": len(drive),
            "image_size": [args.width, args.height],
            "seed": args.seed,
            "render_seconds": round(render_s, 2),
            "vo_mode": base.vo_mode,
            "database": database_kind,
            "weights": str(args.weights),
            "models": pipeline.versions(),
            "warmup_frames": WARMUP_FRAMES,
            "machine_before": before_load,
            "machine_after": after,
            "rows": rows,
            "pipeline_times_total": stage_seconds(pipeline),
        }
    out = write_json(args.json, payload)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
