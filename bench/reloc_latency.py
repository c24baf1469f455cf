"""Relocalization latency through HTTP against maps of 1k, 10k and 100k keyframes.

    .venv/bin/python -m bench.reloc_latency                          # sizes 1000,10000,100000, 200 queries each
    .venv/bin/python -m bench.reloc_latency --method tight --sizes 10000
    .venv/bin/python -m bench.reloc_latency --quick --weights /tmp/interim   # a seconds-long smoke run

The maps are built fast, not through ingest: keyframe rows go straight into the service's
database with the repositories (``create_map``, ``create_session``, ``import_keyframes``,
``begin_write`` first in each write transaction, a commit every ``--chunk`` rows), then
``services.index.rebuild(map_id)`` builds the FAISS index (HNSW past ``index_flat_max``,
20,000 by default, flat below), as a bundle import does.

What the rows hold:

* embeddings: one drive of ``--source-frames`` frames is rendered with the real renderer; its
  even frames are embedded by the service's own encoder (real embeddings, the first rows of
  every map); the other rows are those plus Gaussian noise, re-normalised to the norm of the
  source (unit: the encoder's embeddings are L2-normalised). The noise norm is ``--noise``
  times the median nearest-neighbour distance between the real embeddings, so each real
  embedding gets a cloud of near copies and the distance distribution stays realistic;
* poses: a long synthetic grid, rows of 1,000 keyframes 1.5 m apart (the keyframe spacing),
  rows 20 m apart;
* images: the real JPEG (``encode_jpeg``) of the rendered frame an embedding comes from.

Queries are the drive's odd frames (real rendered PNGs the map never saw; each lies between
two source frames; cycled if ``--queries`` is larger), sent by ``httpx`` to a real uvicorn on
a loopback port (a background thread of this process) after ``--warmup`` untimed ones; the
first query of a map (pose cache load, and for ``tight`` the head training) is reported apart. Per request: the wall
latency, and the ``Server-Timing`` header (decode, embed, faiss, vo, total; ms). Reported:
p50/p99 (numpy linear interpolation) per map size, the index kind and its build time, as a
markdown table and ``--json``. Temporary data live under ``$TMPDIR`` (some 15 kB of JPEG per
keyframe: about 1.5 GB at 100k on SQLite) and are removed at the end.
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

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
    percentiles,
    quiet_index_log,
    render_drive,
    service_settings,
    set_threads,
    stage_seconds,
    write_json,
)
from models.views import mount_rotation

MODULE = "bench.reloc_latency"
DEFAULT_JSON = REPO / "runs" / "bench" / "reloc_latency.json"
ROW_LENGTH = 1_000  # keyframes per grid row
SPACING_M = 1.5  # along a row
ROW_GAP_M = 20.0  # between rows
STAGES = ("decode", "embed", "faiss", "vo", "total")
FULL: dict[str, Any] = {"sizes": "1000,10000,100000", "queries": 200, "warmup": 5, "source_frames": 512}
QUICK: dict[str, Any] = {"sizes": "200,2000", "queries": 10, "warmup": 2, "source_frames": 32}
_TIMING = re.compile(r"\s*([A-Za-z0-9_-]+)\s*;\s*dur\s*=\s*([0-9.eE+-]+)")


def parse_server_timing(header: str | None) -> dict[str, float]:
    """``decode;dur=1.20, embed;dur=3.40`` -> {"decode": 1.2, "embed": 3.4} (ms)."""
    out: dict[str, float] = {}
    for part in (header or "").split(","):
        m = _TIMING.match(part)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


# --------------------------------------------------------------------------- the map's contents


class MapSource:
    """Real embeddings and JPEGs of the rendered source frames, and how to make N rows of them."""

    def __init__(
        self,
        services: Any,
        drive: Drive,
        source_frames: list[int],
        noise: float,
        seed: int,
        turn: tuple[float, float] | None = None,
    ) -> None:
        from app.services.images import decode_image, encode_jpeg
        from app.services.pipeline import resize_for_network

        pipeline = services.pipeline
        self.version = pipeline.default_encoder_version
        net_size = pipeline.image_size
        rgb = [
            decode_image(drive.pngs[i], name=f"frame {i}", max_pixels=services.settings.max_image_pixels)
            for i in source_frames
        ]
        images = resize_for_network(rgb, net_size)
        t0 = time.perf_counter()
        # embedded as ingest embeds a session's keyframes: turned back by its camera's turn
        mount = None if turn is None else mount_rotation(*turn)
        self.embeddings = pipeline.embed(images, self.version, mount=mount).astype(np.float32)
        self.embed_seconds = time.perf_counter() - t0
        self.jpegs = [encode_jpeg(im) for im in images]
        self.frames = source_frames
        self.norms = np.linalg.norm(self.embeddings, axis=1)
        self.unit = bool(np.allclose(self.norms, 1.0, atol=1e-3))
        e = self.embeddings.astype(np.float64)
        sq = np.einsum("ij,ij->i", e, e)
        d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * e @ e.T, 0.0)
        np.fill_diagonal(d2, np.inf)
        self.median_nn = float(np.sqrt(np.median(d2.min(axis=1)))) if len(e) > 1 else 0.0
        self.noise_norm = noise * self.median_nn
        self.seed = seed

    @property
    def count(self) -> int:
        return len(self.frames)

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    def rows(self, start: int, stop: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows start..stop-1: (source of each (n,), embeddings (n, D), poses (n, 3, 4))."""
        i = np.arange(start, stop)
        src = i % self.count
        emb = self.embeddings[src].copy()
        noisy = i >= self.count  # the first copy of each source frame is its real embedding
        if np.any(noisy):
            sigma = self.noise_norm / np.sqrt(self.dim)
            emb[noisy] += rng.normal(0.0, sigma, size=(int(noisy.sum()), self.dim)).astype(np.float32)
            target = 1.0 if self.unit else self.norms[src[noisy]][:, None]
            emb[noisy] *= target / np.linalg.norm(emb[noisy], axis=1, keepdims=True)
        poses = np.zeros((len(i), 3, 4))
        poses[:, :3, :3] = np.eye(3)
        poses[:, 0, 3] = ROW_GAP_M * (i // ROW_LENGTH)
        poses[:, 2, 3] = SPACING_M * (i % ROW_LENGTH)
        return src, emb, poses


def build_map(
    services: Any,
    source: MapSource,
    drive: Drive,
    size: int,
    chunk: int,
    tag: str,
    turn: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Insert ``size`` keyframe rows with the repositories, then rebuild the map's index. With a
    ``turn`` (yaw, pitch), the session's camera has it, as estimated from its drive."""
    from app.db import repositories as repo
    from app.db.engine import begin_write

    rng = np.random.default_rng(source.seed + size)
    t0 = time.perf_counter()
    with services.sessions() as db:
        begin_write(db)
        row = repo.create_map(db, name=f"bench-reloc-{size}-{tag}", encoder_version=source.version, description=MODULE)
        turned: dict[str, Any] = {} if turn is None else {"mount_yaw_deg": turn[0], "mount_pitch_deg": turn[1]}
        session = repo.create_session(
            db,
            map_id=row.id,
            vehicle_id="bench",
            **drive.camera,
            **turned,
            mount_source=None if turn is None else "estimated",
            mount_since_index=None if turn is None else 0,
            closed=True,
            next_index=size,
        )
        db.commit()
        map_id, session_id = int(row.id), int(session.id)
    ids = np.empty(size, dtype=np.int64)
    for start in range(0, size, chunk):
        stop = min(start + chunk, size)
        src, emb, poses = source.rows(start, stop, rng)
        items = [
            repo.ImportedKeyframe(
                session_id=session_id,
                frame_index=start + k,
                timestamp=0.1 * (start + k),
                pose=poses[k],
                embedding=emb[k],
                image_jpeg=source.jpegs[int(src[k])],
            )
            for k in range(stop - start)
        ]
        with services.sessions() as db:
            begin_write(db)
            ids[start:stop] = repo.import_keyframes(db, map_id=map_id, keyframes=items)
            db.commit()
    insert_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = services.index.rebuild(map_id)
    index_s = time.perf_counter() - t0
    index = services.index.index(map_id)
    if index is None or index.ntotal != size:
        raise RuntimeError(f"map {map_id}: the index holds {None if index is None else index.ntotal} of {size}")
    return {
        "map_id": map_id,
        "ids": ids,
        "insert_s": insert_s,
        "index_build_s": index_s,
        "index_kind": index.kind,
        "index_added": report.added,
    }


# --------------------------------------------------------------------------- queries


def ask(http: Any, map_id: int, png: bytes, *, method: str, k: int) -> tuple[float, dict[str, float], dict]:
    """One relocalization: (wall ms, Server-Timing stages in ms, the answer)."""
    t0 = time.perf_counter()
    r = http.post(
        f"/v1/maps/{map_id}/relocalize",
        files={"image": ("query.png", png, "image/png")},
        data={"k": str(k), "method": method},
    )
    wall = (time.perf_counter() - t0) * 1000
    if r.status_code != 200:
        raise RuntimeError(f"relocalize answered {r.status_code}: {r.text[:300]}")
    timing = parse_server_timing(r.headers.get("server-timing"))
    if "total" not in timing:
        raise RuntimeError(f"no Server-Timing total in the answer: {r.headers.get('server-timing')!r}")
    return wall, timing, r.json()


def run_queries(
    http: Any,
    built: dict[str, Any],
    source: MapSource,
    queries: list[tuple[int, bytes]],
    *,
    count: int,
    warmup: int,
    method: str,
    k: int,
) -> dict[str, Any]:
    map_id = built["map_id"]
    first_wall, first_timing, _ = ask(http, map_id, queries[0][1], method=method, k=k)
    for q in range(1, warmup):
        ask(http, map_id, queries[q % len(queries)][1], method=method, k=k)
    walls: list[float] = []
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    adjacent = refined = outliers = 0
    ids = built["ids"]
    for q in range(count):
        frame, png = queries[q % len(queries)]
        wall, timing, body = ask(http, map_id, png, method=method, k=k)
        walls.append(wall)
        for s in STAGES:
            stages[s].append(timing.get(s, 0.0))
        row = int(np.searchsorted(ids, body["keyframe_id"]))
        src_frame = source.frames[row % source.count] if row < len(ids) else -1
        adjacent += abs(src_frame - frame) <= 1  # the source frames either side of the query
        refined += bool(body.get("refined"))
        outliers += bool(body.get("is_outlier"))
    out: dict[str, Any] = {
        "queries": count,
        "first_query_ms": first_wall,
        "first_query_server_ms": first_timing,
        "http_ms": percentiles(walls),
        "http_overhead_ms": percentiles([w - t for w, t in zip(walls, stages["total"], strict=True)]),
        "top1_adjacent_pct": 100.0 * adjacent / max(count, 1),
        "refined_pct": 100.0 * refined / max(count, 1),
        "outlier_pct": 100.0 * outliers / max(count, 1),
    }
    for s in STAGES:
        out[f"{s}_ms"] = percentiles(stages[s])
    out["samples_ms"] = {"http": [round(w, 3) for w in walls], **{s: stages[s] for s in STAGES}}
    return out


# --------------------------------------------------------------------------- report


def _table(results: list[dict[str, Any]], method: str, queries: int) -> list[str]:
    lines = [
        f"Relocalization latency, method={method}, {queries} queries per map after a warm-up "
        "(ms; p50 / p99; server stages from Server-Timing)",
        "",
        "| keyframes | index | insert s | index build s | first query ms | HTTP wall p50 | HTTP wall p99 "
        "| server total p50 | server total p99 | faiss p50 | faiss p99 | embed p50 | embed p99 | vo p50 | vo p99 |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        q = r["latency"]

        def pp(key: str, q: dict[str, Any] = q) -> str:
            return f"{fmt(q[key]['p50'], 2)} | {fmt(q[key]['p99'], 2)}"

        lines.append(
            f"| {r['keyframes']:,} | {r['index_kind']} | {r['insert_s']:.1f} | {r['index_build_s']:.2f} "
            f"| {q['first_query_ms']:.1f} | {pp('http_ms')} | {pp('total_ms')} | {pp('faiss_ms')} "
            f"| {pp('embed_ms')} | {pp('vo_ms')} |"
        )
    lines += ["", "| keyframes | decode p50 | HTTP-minus-server p50 | top-1 next to query % | refined % | outlier % |"]
    lines.append("|---:|---:|---:|---:|---:|---:|")
    for r in results:
        q = r["latency"]
        lines.append(
            f"| {r['keyframes']:,} | {fmt(q['decode_ms']['p50'], 2)} | {fmt(q['http_overhead_ms']['p50'], 2)} "
            f"| {q['top1_adjacent_pct']:.0f} | {q['refined_pct']:.0f} | {q['outlier_pct']:.0f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m bench.reloc_latency",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--sizes", default=None, help="map sizes in keyframes (default 1000,10000,100000)")
    ap.add_argument("--queries", type=int, default=None, help="timed queries per map (default 200)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed queries per map first (default 5, at least 1)")
    ap.add_argument("--method", choices=("loose", "tight"), default="loose")
    ap.add_argument("--k", type=int, default=5, help="candidates per query (the endpoint's default 5)")
    ap.add_argument(
        "--source-frames", type=int, default=None, help="rendered frames: even ones embed, odd ones query (default 512)"
    )
    ap.add_argument(
        "--session-turn",
        default=None,
        metavar="YAW,PITCH",
        help="the map session's camera turned so (degrees), as the service estimates it for a session that "
        "declares none: each query, sent without a camera, is embedded again turned back by it",
    )
    ap.add_argument("--noise", type=float, default=0.5, help="noise norm / median NN distance of real embeddings")
    ap.add_argument("--chunk", type=int, default=2_000, help="keyframe rows per committed transaction")
    ap.add_argument("--index-flat-max", type=int, default=None, help="Settings.index_flat_max (default 20000)")
    ap.add_argument("--width", type=int, default=416)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--render-workers", type=int, default=2)
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS, help="folder with vo.pt and mapper.pt")
    ap.add_argument(
        "--vo-mode", choices=("net", "hybrid", "geometric"), default=None, help="default: the Settings default"
    )
    ap.add_argument("--database-url", default=None, help="SQLAlchemy URL; default: SQLite in a temp data dir")
    ap.add_argument("--threads", type=int, default=2, help="torch / FAISS threads (default 2)")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON, help=f"where the numbers go (default {DEFAULT_JSON})")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="a seconds-long smoke run: defaults become sizes 200,2000, 10 queries, 2 warm-ups, 32 frames",
    )
    args = ap.parse_args(argv)

    defaults = QUICK if args.quick else FULL
    for name, value in defaults.items():
        if getattr(args, name) is None:  # what is given explicitly wins over --quick
            setattr(args, name, value)
    turn: tuple[float, float] | None = None
    if args.session_turn:
        try:
            yaw, pitch = (float(v) for v in args.session_turn.split(","))
        except ValueError:
            ap.error(f"--session-turn: expected YAW,PITCH in degrees, got {args.session_turn!r}")
        turn = (yaw, pitch)
    sizes = [int(s.replace("_", "")) for s in args.sizes.split(",") if s.strip()]
    if not sizes or min(sizes) < 2 or args.queries < 1 or args.warmup < 1 or args.source_frames < 4:
        ap.error("sizes must be >= 2, --queries and --warmup >= 1, --source-frames >= 4")
    if not 1 <= args.k <= 100 or args.chunk < 1:
        ap.error("--k must lie in 1..100 and --chunk be >= 1")
    command = command_line(MODULE, argv)
    check_weights(args.weights)  # before minutes of rendering
    set_threads(args.threads)
    quiet_index_log()

    import httpx

    tag = uuid.uuid4().hex[:8]
    # the map-building worker off: these maps are a grid of repeated keyframes whose "loops"
    # mean nothing, and its verification would hold the pipeline while the queries are timed
    overrides: dict[str, Any] = {"worker": False}
    if args.index_flat_max is not None:
        overrides["index_flat_max"] = args.index_flat_max
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench_reloc_") as tmp_name:
        tmp = Path(tmp_name)
        before = machine()
        print(f"command: {command}")
        print(f"machine: {before['cpus']} CPUs, load average {before['load_average']}")
        drive, render_s = render_drive(
            tmp / "drive",
            frames=args.source_frames,
            seed=args.seed,
            width=args.width,
            height=args.height,
            workers=args.render_workers,
        )
        print(f"rendered {len(drive)} frames {args.width}x{args.height} in {render_s:.1f} s")
        settings = service_settings(
            tmp / "data", weights=args.weights, database_url=args.database_url, vo_mode=args.vo_mode, **overrides
        )
        with live_server(settings) as server, httpx.Client(base_url=server.base_url, timeout=600.0) as http:
            services = server.services
            source = MapSource(services, drive, list(range(0, len(drive), 2)), args.noise, args.seed, turn)
            queries = [(i, drive.pngs[i]) for i in range(1, len(drive), 2)]
            print(
                f"{source.count} real embeddings (dim {source.dim}, unit norm: {source.unit}) in "
                f"{source.embed_seconds:.1f} s; median NN distance {source.median_nn:.4f}, noise norm "
                f"{source.noise_norm:.4f}; JPEG {np.mean([len(j) for j in source.jpegs]) / 1024:.1f} kB; "
                f"{len(queries)} query images"
            )
            print(
                f"vo_mode: {settings.vo_mode} (Settings default: {default_vo_mode()}); database: "
                f"{services.database_kind}; index_flat_max {settings.index_flat_max}, HNSW M {settings.hnsw_m}, "
                f"efSearch {settings.hnsw_ef_search}"
            )
            for size in sizes:
                built = build_map(services, source, drive, size, args.chunk, tag, turn)
                print(
                    f"  {size:>7,} keyframes: inserted in {built['insert_s']:.1f} s, "
                    f"{built['index_kind']} index built in {built['index_build_s']:.2f} s"
                )
                latency = run_queries(
                    http, built, source, queries, count=args.queries, warmup=args.warmup, method=args.method, k=args.k
                )
                print(
                    f"            HTTP p50 {latency['http_ms']['p50']:.1f} ms, p99 {latency['http_ms']['p99']:.1f} ms;"
                    f" faiss p50 {latency['faiss_ms']['p50']:.2f} ms"
                )
                results.append(
                    {
                        "keyframes": size,
                        "map_id": built["map_id"],
                        "index_kind": built["index_kind"],
                        "insert_s": round(built["insert_s"], 3),
                        "index_build_s": round(built["index_build_s"], 4),
                        "latency": latency,
                    }
                )
                if args.database_url:  # leave a shared database as it was
                    http.delete(f"/v1/maps/{built['map_id']}").raise_for_status()
            versions = services.pipeline.versions()
            times = stage_seconds(services.pipeline)
            database_kind = services.database_kind
        after = machine()
        print()
        print("\n".join(_table(results, args.method, args.queries)))
        print()
        print(
            f"vo_mode: {settings.vo_mode}; database: {database_kind}; torch threads {after['torch_threads']}; "
            f"load average after: {after['load_average']}"
        )
        print("uvicorn runs in a thread of this process, so client and server share its GIL and cores.")
        print(f"command: {command}")
        payload = {
            "benchmark": MODULE,
            "command": command,
            "method": args.method,
            "session_turn": turn,
            "k": args.k,
            "queries": args.queries,
            "warmup": args.warmup,
            "vo_mode": settings.vo_mode,
            "database": database_kind,
            "index": {
                "flat_max": settings.index_flat_max,
                "hnsw_m": settings.hnsw_m,
                "hnsw_ef_search": settings.hnsw_ef_search,
            },
            "weights": str(args.weights),
            "models": versions,
            "source": {
                "frames_rendered": len(drive),
                "render_seconds": round(render_s, 2),
                "image_size": [args.width, args.height],
                "seed": args.seed,
                "real_embeddings": source.count,
                "dim": source.dim,
                "unit_norm": source.unit,
                "median_nn_distance": source.median_nn,
                "noise_norm": source.noise_norm,
                "jpeg_bytes_mean": float(np.mean([len(j) for j in source.jpegs])),
                "query_images": len(queries),
                "poses": f"grid: rows of {ROW_LENGTH} keyframes {SPACING_M} m apart, rows {ROW_GAP_M} m apart",
            },
            "pipeline_times_total": times,
            "machine_before": before,
            "machine_after": after,
            "results": results,
        }
    out = write_json(args.json, payload)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
