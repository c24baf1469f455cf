"""Cost curves of the map service as a map grows (issue 9): index, memory, storage, start-up, ingest.

    .venv/bin/python -m bench.cost_curves            # indexes to 1M vectors, maps to 100k keyframes (about 25 min)
    .venv/bin/python -m bench.cost_curves --quick    # under 2 minutes: indexes to 10k, maps to 2k keyframes
    .venv/bin/python -m bench.cost_curves --index-sizes 100000 --map-sizes 0,10000

One drive (``--frames``, 512) is rendered with the real renderer; its even frames are embedded
by the service's encoder and its odd frames are the queries, as in ``bench.reloc_latency``
(whose ``MapSource``, ``build_map`` and ``ask`` this reuses). The in-process map-building
worker is off throughout (``worker=False``): it would claim the benchmark's maps and run place
recognition over their keyframes while they are timed.

1. **Index** (no database): ``MapIndex`` of ``app.index``, Flat and HNSW (the service's
   ``IndexParams``: M 32, efSearch 128; the service itself uses Flat up to ``index_flat_max``,
   20,000, and HNSW above), at ``--index-sizes`` (1k, 10k, 100k, 1M) vectors from
   ``MapSource.rows`` (real embeddings, then noise clouds around them; 128 floats, so 1M vectors
   are 512 MB), added in pages of ``--chunk`` (2,000, as an index rebuild adds them). Per size
   and kind: build seconds, the index file's size (``MapIndex.to_bytes``, what
   ``IndexManager.save`` writes) and the seconds to serialise it, process RSS growth (the index
   plus the squared norms ``distances_to_all`` keeps); per query embedding of the odd frames
   (real encoder embeddings of frames the map never saw): p50/p99 ms of one k=5 ``search``; of
   ``distances_to_all`` over all N (the Fig. 6 distribution the outlier test reads); of that
   distribution as the service reads it (``relocalize``'s ``_FaissAdapter`` with the service's
   settings, filtered by the pose snapshot: all N, or a sample where the settings ask for one);
   and of the service's whole index step of a loose query: with the map's ``KeyframeSet``
   (which the service's pose cache builds once), ``relocalize`` asks its adapter for the 8 nearest (the nearest
   keyframe's camera), and ``relocalize_loose`` asks it for its nearest and the distribution
   and runs ``match_statistics`` (everything but decode, embed, the database reads and VO;
   whatever the service's code does when the benchmark runs). Timed queries stop after
   ``--query-budget-s`` per size and kind (at least 20). Recall of HNSW against exact Flat
   search over all query embeddings: recall@1 (same top-1 id), 5@5 (overlap of the top 5) and
   how often the top-1 distance is within 1 % of the exact one (the noise clouds hold many
   near-equal neighbours).
2. **Memory of a loaded map in the service**: a fresh process (``spawn``) starts the service
   (``create_app`` under uvicorn in a thread, as ``bench._common.live_server``) on the database
   of part 5, and reads its RSS (``/proc/self/status``) when ``/health`` answers, after the
   largest map's index is loaded (``services.index.index``), after its keyframe poses are
   loaded (the relocalize pose cache), and after the first relocalize answer: the work the first
   query does, one step at a time.
3. **Storage**: a fresh service (own SQLite file) ingests the whole drive through
   ``ingest_frames`` (batch ``--batch``); the database's growth (after a WAL checkpoint),
   per table and index (SQLite's ``dbstat``) and per column (JPEG, embedding, poses), the index
   file, and each export format (``app.services.bundles``: bundle, colmap, kitti, tum, json),
   per keyframe and per km of the drive's true path (its pose file). Embedding-only bytes (4 D
   per keyframe) stand beside the full bytes with images: the paper's compact-map claim. The
   bench-filled database of part 5 (keyframe rows only) and a bundle of its middle map give the
   same per keyframe at 10k and 100k.
4. **Start-up** (the process of part 2): seconds to import the service, from building the app
   to the end of its lifespan start (migrations, database, models) and to ``/health``, then the
   first query's loads: the index (read the file, check it against the database, catch up on
   keyframes committed since it was saved; the consistency query alone is timed before it), the
   poses, the first answer; how the index came to be (``IndexManager.report``), a few warm
   queries, and the shutdown (which saves the caught-up index). Indexes persist: an index is
   loaded lazily on a map's first use, and rebuilt from the database only when its file is
   missing or does not check out; the rebuild's seconds are part 5's ``index build s``
   (``services.index.rebuild``, as ``build_map`` does it).
5. **Ingest into a growing map**: maps of ``--map-sizes`` keyframes (0, 10k, 100k), filled with
   the repositories (``build_map``: one map ``create_map``-ed empty for 0), share one SQLite file;
   ``--ingest-frames`` (256) of the drive are ingested into a new session of each map at batch
   ``--batch`` (32) after a warm-up, ``--rounds`` times in turn, in the default VO mode. Per
   map: frames/s (median of the rounds), the pipeline's database and index stages per frame,
   and the seconds of ``IndexManager.save`` of the map's index, which ingest does every
   ``index_save_every`` (500) new keyframes, amortised per frame.

Everything lives under ``$TMPDIR`` (about 15 kB of JPEG per keyframe: 1.6 GB for 110k on
SQLite) and is removed at the end; the 1M index exists only in memory (no database holds 1M
keyframes here: that would be some 15 GB). Timings from a machine that also runs other work
are noisy; the load average before and after is in the JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import multiprocessing
import shutil
import statistics
import tempfile
import time
import traceback
import uuid
import zipfile
from pathlib import Path
from queue import Empty
from typing import Any, cast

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
    stage_delta,
    stage_seconds,
    write_json,
)
from bench.reloc_latency import MapSource, ask, build_map

MODULE = "bench.cost_curves"
DEFAULT_JSON = REPO / "runs" / "bench" / "cost_curves.json"
MIN_TIMED = 20  # timed queries per index, whatever the budget
WARMUP = 3  # untimed queries per index first
CAMERA_K = 8  # relocalize() asks for this many neighbours to find the query's camera
FULL: dict[str, Any] = {
    "index_sizes": "1000,10000,100000,1000000",
    "map_sizes": "0,10000,100000",
    "frames": 512,
    "ingest_frames": 256,
    "rounds": 2,
    "query_budget_s": 15.0,
    "max_queries": 200,
}
QUICK: dict[str, Any] = {
    "index_sizes": "1000,10000",
    "map_sizes": "0,2000",
    "frames": 64,
    "ingest_frames": 64,
    "rounds": 1,
    "query_budget_s": 2.0,
    "max_queries": 40,
}


def say(*parts: Any) -> None:
    print(*parts, flush=True)


def rss_bytes() -> int:
    """This process's resident set size (Linux ``/proc/self/status``), in bytes."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status: this benchmark reads RSS the Linux way")


def settled_rss() -> int:
    """RSS after a garbage collection and glibc's ``malloc_trim`` (freed heap back to the system),
    so that growth between two readings is what was kept, not what the allocator holds on to."""
    import ctypes
    import ctypes.util

    gc.collect()
    name = ctypes.util.find_library("c")
    if name:
        with contextlib.suppress(OSError, AttributeError):  # not glibc: the plain reading
            ctypes.CDLL(name).malloc_trim(0)
    return rss_bytes()


def path_length_m(poses: np.ndarray) -> float:
    """Length of a trajectory's camera path (sum of steps). Shape: poses (N, 3, 4)."""
    t = np.asarray(poses)[:, :3, 3]
    return float(np.linalg.norm(np.diff(t, axis=0), axis=1).sum())


# --------------------------------------------------------------------------- 1. the index alone


class _HeldIndex:
    """What ``_FaissAdapter`` asks of ``services.index`` (an ``IndexManager``), for one ``MapIndex``
    held without a database: part 1's indexes have no map rows behind them."""

    def __init__(self, index: Any) -> None:
        self._index = index

    def index(self, map_id: int) -> Any:
        return self._index

    def search(self, map_id: int, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        return cast(tuple[np.ndarray, np.ndarray], self._index.search(query, k))

    def distances_to_all(self, map_id: int, query: np.ndarray, *args: Any) -> tuple[np.ndarray, np.ndarray]:
        return cast(tuple[np.ndarray, np.ndarray], self._index.distances_to_all(query, *args))


def map_vectors(source: MapSource, size: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids 1..size, embeddings (size, D) float32, poses (size, 4, 4)) of a map of ``size`` keyframes."""
    from models.geometry import to_homogeneous

    rng = np.random.default_rng(seed + size)
    vectors = np.empty((size, source.dim), dtype=np.float32)
    poses = np.empty((size, 4, 4))
    for start in range(0, size, 50_000):
        stop = min(start + 50_000, size)
        _, emb, p = source.rows(start, stop, rng)
        vectors[start:stop] = emb
        poses[start:stop] = to_homogeneous(p)
    return np.arange(1, size + 1, dtype=np.int64), vectors, poses


def build_index(kind: str, ids: np.ndarray, vectors: np.ndarray, params: Any, *, chunk: int, version: str) -> Any:
    """A ``MapIndex`` of one kind over these vectors, added a page at a time; with its costs."""
    import dataclasses

    from app.index import MapIndex

    if kind == "flat":  # the service turns Flat into HNSW past flat_max; the curve wants Flat at every size
        params = dataclasses.replace(params, flat_max=max(params.flat_max, len(ids)))
    rss0 = settled_rss()
    index = MapIndex(map_id=0, dim=vectors.shape[1], encoder_version=version, params=params, kind=cast(Any, kind))
    seconds = 0.0
    step = max(len(ids) // 5, chunk)
    for start in range(0, len(ids), chunk):
        stop = min(start + chunk, len(ids))
        t0 = time.perf_counter()
        index.add(ids[start:stop], vectors[start:stop])
        seconds += time.perf_counter() - t0
        if len(ids) >= 100_000 and stop % step < chunk and stop < len(ids):
            say(f"      {kind} {len(ids):,}: {stop:,} added in {seconds:.0f} s")
    index.distances_to_all(vectors[0])  # the squared norms it keeps for that are part of its memory
    return index, seconds, settled_rss() - rss0


def service_index_step(services: Any, keyframes: Any, query: np.ndarray) -> Any:
    """What ``relocalize`` does with the index for one loose query, without decode, embed, database
    or VO; ``keyframes`` is the map's ``KeyframeSet``, which the service's pose cache keeps."""
    from app.services.relocalize import _FaissAdapter
    from models.reloc import LooseRelocConfig, relocalize_loose

    adapter = _FaissAdapter(services, 0, keyframes)
    adapter.search(query[None], CAMERA_K)  # the nearest keyframe's session camera (the query gave none)
    return relocalize_loose(keyframes, query_embedding=query, index=adapter, conf=LooseRelocConfig(k=5))


def time_queries(
    index: Any,
    ids: np.ndarray,
    poses: np.ndarray,
    queries: np.ndarray,
    *,
    settings: Any,
    budget_s: float,
    max_queries: int,
) -> dict[str, Any]:
    """p50/p99 ms per query of: search k=5; the exact distances to all N; the distance distribution
    as the service's adapter reads it (its settings, filtered by the pose snapshot); the whole index step."""
    from types import SimpleNamespace

    from app.services.relocalize import _FaissAdapter
    from models.reloc import KeyframeSet

    services = SimpleNamespace(index=_HeldIndex(index), settings=settings)
    keyframes = KeyframeSet(poses=poses, ids=ids)
    adapter = _FaissAdapter(cast(Any, services), 0, keyframes)
    steps: dict[str, Any] = {
        "search_k5": lambda q: index.search(q, 5),
        "distances_to_all": lambda q: index.distances_to_all(q),
        "service_distribution": lambda q: adapter.distances_to_all(q),
        "service_index_step": lambda q: service_index_step(services, keyframes, q),
    }
    for q in queries[:WARMUP]:
        for fn in steps.values():
            fn(q)
    samples: dict[str, list[float]] = {name: [] for name in steps}
    deadline = time.perf_counter() + budget_s
    outliers = 0
    for n in range(max_queries):
        q = queries[n % len(queries)]
        for name, fn in steps.items():
            t0 = time.perf_counter()
            out = fn(q)
            samples[name].append((time.perf_counter() - t0) * 1000)
            if name == "service_index_step":
                outliers += bool(out.is_outlier)
        if n + 1 >= MIN_TIMED and time.perf_counter() > deadline:
            break
    count = len(samples["search_k5"])
    return {
        "queries": count,
        **{f"{name}_ms": percentiles(v) for name, v in samples.items()},
        "outlier_pct": 100.0 * outliers / count,
    }


def recall(exact: tuple[np.ndarray, np.ndarray], approx: tuple[np.ndarray, np.ndarray]) -> dict[str, float]:
    """HNSW against exact search over the same queries (both (Q, 5): squared distances, ids)."""
    d_exact, i_exact = exact
    d_approx, i_approx = approx
    overlap = [len(set(a.tolist()) & set(e.tolist())) / e.shape[0] for a, e in zip(i_approx, i_exact, strict=True)]
    within = np.sqrt(d_approx[:, 0]) <= 1.01 * np.sqrt(d_exact[:, 0]) + 1e-9
    return {
        "recall_at_1": float(np.mean(i_approx[:, 0] == i_exact[:, 0])),
        "recall_5_at_5": float(np.mean(overlap)),
        "top1_within_1pct": float(np.mean(within)),
    }


def index_costs(
    source: MapSource, queries: np.ndarray, size: int, settings: Any, args: argparse.Namespace
) -> list[dict[str, Any]]:
    """Part 1 at one size: Flat then HNSW over the same vectors (Flat's answers are the truth)."""
    from app.index import IndexParams

    params = IndexParams.from_settings(settings)
    ids, vectors, poses = map_vectors(source, size, args.seed)
    exact: tuple[np.ndarray, np.ndarray] | None = None
    rows: list[dict[str, Any]] = []
    for kind in ("flat", "hnsw"):
        index, build_s, rss_growth = build_index(kind, ids, vectors, params, chunk=args.chunk, version=source.version)
        answers = index.search(queries, 5)
        latency = time_queries(
            index,
            ids,
            poses,
            queries,
            settings=settings,
            budget_s=args.query_budget_s,
            max_queries=args.max_queries,
        )
        t0 = time.perf_counter()
        file_bytes = len(index.to_bytes())
        serialize_s = time.perf_counter() - t0
        row: dict[str, Any] = {
            "vectors": size,
            "kind": kind,
            "service_default": kind == ("hnsw" if size > params.flat_max else "flat"),
            "build_s": round(build_s, 3),
            "file_bytes": file_bytes,
            "file_bytes_per_vector": round(file_bytes / size, 1),
            "serialize_s": round(serialize_s, 3),
            "rss_growth_bytes": rss_growth,
            "latency": latency,
        }
        if exact is None:
            exact = answers
        else:
            row["recall"] = recall(exact, answers)
        rows.append(row)
        extra = f", recall@1 {row['recall']['recall_at_1']:.3f}" if "recall" in row else ""
        say(
            f"    {size:>9,} {kind:<4}: built in {build_s:.1f} s, file {file_bytes / 1e6:.1f} MB, "
            f"RSS +{rss_growth / 1e6:.0f} MB; search p50 {latency['search_k5_ms']['p50']:.2f} ms, "
            f"all-distances {latency['distances_to_all_ms']['p50']:.2f} ms, "
            f"index step {latency['service_index_step_ms']['p50']:.2f} ms ({latency['queries']} queries){extra}"
        )
        del index
        gc.collect()
    return rows


# --------------------------------------------------------------------------- ingest (parts 3 and 5)


def ingest_drive(services: Any, map_id: int, drive: Drive, frames: int, batch: int, vehicle: str) -> dict[str, Any]:
    """A new session of ``map_id`` with the drive's first ``frames`` frames, through ``ingest_frames``."""
    from app.services import maps
    from app.services.ingest import Upload, ingest_frames

    sid = int(maps.create_session(services, map_id=map_id, vehicle_id=vehicle, camera=drive.camera)["id"])
    before = stage_seconds(services.pipeline)
    keyframes = 0
    t0 = time.perf_counter()
    for i in range(0, frames, batch):
        j = min(i + batch, frames)
        uploads = [Upload(drive.paths[n].name, drive.pngs[n]) for n in range(i, j)]
        meta = {"frames": [{"index": n, "timestamp": float(drive.times[n])} for n in range(i, j)]}
        _, body = ingest_frames(services, session_id=sid, uploads=uploads, meta=json.dumps(meta))
        keyframes += int(body["keyframes_added"])
    seconds = time.perf_counter() - t0
    stages = stage_delta(stage_seconds(services.pipeline), before)
    return {
        "session_id": sid,
        "frames": frames,
        "keyframes": keyframes,
        "seconds": round(seconds, 3),
        "fps": frames / seconds,
        "stage_ms_per_frame": {k: round(1000 * float(v["seconds"]) / frames, 3) for k, v in stages.items()},
    }


# --------------------------------------------------------------------------- 3. storage


def sqlite_bytes(services: Any) -> int:
    """The SQLite file's size after a WAL checkpoint (plus whatever WAL is left)."""
    with services.engine.connect() as c:
        c.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
    db = Path(str(services.engine.url.database))
    wal = db.with_name(db.name + "-wal")
    return db.stat().st_size + (wal.stat().st_size if wal.exists() else 0)


def sqlite_tables(services: Any) -> dict[str, int]:
    """Bytes of every table and index on disk (SQLite's dbstat), largest first."""
    with services.engine.connect() as c:
        rows = c.exec_driver_sql("SELECT name, SUM(pgsize) FROM dbstat GROUP BY name ORDER BY 2 DESC").all()
    return {str(name): int(size) for name, size in rows}


def column_bytes(services: Any, map_id: int) -> dict[str, int]:
    """Payload bytes of a map's rows by what they hold (SQL ``length`` of each value)."""
    with services.engine.connect() as c:
        kf = c.exec_driver_sql(
            "SELECT COUNT(*), SUM(LENGTH(image_jpeg)), SUM(LENGTH(embedding)), SUM(LENGTH(pose)), "
            "SUM(LENGTH(pose_session)) FROM keyframes WHERE map_id = ?",
            (map_id,),
        ).one()
        fr = c.exec_driver_sql(
            "SELECT COUNT(*), SUM(LENGTH(f.pose)) FROM frames f JOIN sessions s ON f.session_id = s.id "
            "WHERE s.map_id = ?",
            (map_id,),
        ).one()
        se = c.exec_driver_sql(
            "SELECT SUM(LENGTH(tail_image)), SUM(LENGTH(speed_track)) FROM sessions WHERE map_id = ?", (map_id,)
        ).one()
    return {
        "keyframes": int(kf[0]),
        "keyframe_jpeg": int(kf[1] or 0),
        "keyframe_embedding": int(kf[2] or 0),
        "keyframe_poses": int((kf[3] or 0) + (kf[4] or 0)),
        "frames": int(fr[0]),
        "frame_poses": int(fr[1] or 0),
        "session_tail_png_and_speed": int((se[0] or 0) + (se[1] or 0)),
    }


def keyframe_count(services: Any, map_id: int | None = None) -> int:
    """Keyframes in the database (of one map, if given)."""
    from sqlalchemy import func, select

    from app.db.models import Keyframe

    query = select(func.count(Keyframe.id))
    if map_id is not None:
        query = query.where(Keyframe.map_id == map_id)
    with services.sessions() as db:
        return int(db.scalar(query) or 0)


def _zip_members(fh: Any) -> dict[str, int]:
    """Bytes in an archive per member kind (every ``images/*.jpg`` as one)."""
    out: dict[str, int] = {}
    with zipfile.ZipFile(fh) as z:
        for info in z.infolist():
            name = "images/" if info.filename.startswith("images/") else info.filename
            out[name] = out.get(name, 0) + info.compress_size
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def export_sizes(services: Any, map_id: int, formats: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """Bytes and seconds of each export format of the map (``app.services.bundles``)."""
    from app.services import bundles

    out: dict[str, dict[str, Any]] = {}
    for fmt_name in formats:
        t0 = time.perf_counter()
        if fmt_name in ("bundle", "colmap"):
            export = bundles.export_bundle if fmt_name == "bundle" else bundles.export_colmap
            fh, _ = export(services, map_id=map_id)
            with fh:
                seconds = time.perf_counter() - t0
                size = fh.seek(0, 2)
                fh.seek(0)
                out[fmt_name] = {"bytes": size, "seconds": round(seconds, 3), "members": _zip_members(fh)}
        else:
            body, _ = bundles.export_text(services, map_id=map_id, fmt=fmt_name)
            out[fmt_name] = {"bytes": len(body.encode()), "seconds": round(time.perf_counter() - t0, 3)}
    return out


def storage_costs(pipeline: Any, drive: Drive, root: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Part 3: one real drive ingested into a fresh database; what it costs there and in each export."""
    from app.services import maps
    from app.services.container import build_services

    settings = service_settings(root, weights=args.weights, database_url=None, vo_mode=args.vo_mode, worker=False)
    services = build_services(settings, pipeline=pipeline)
    try:
        empty = sqlite_bytes(services)
        empty_tables = sqlite_tables(services)
        map_id = int(maps.create_map(services, name=f"cost-storage-{uuid.uuid4().hex[:8]}")["id"])
        ingest = ingest_drive(services, map_id, drive, len(drive), args.batch, "storage")
        saved = services.index.save(map_id)
        index_file = saved.stat().st_size if saved is not None else 0
        total = sqlite_bytes(services)
        tables = {k: v - empty_tables.get(k, 0) for k, v in sqlite_tables(services).items()}
        columns = column_bytes(services, map_id)
        exports = export_sizes(services, map_id, ("bundle", "colmap", "kitti", "tum", "json"))
    finally:
        services.close()
    keyframes = columns["keyframes"]
    km = path_length_m(drive.poses) / 1000
    dim = columns["keyframe_embedding"] // max(4 * keyframes, 1)
    mapper = exports["bundle"]["members"].get("mapper.pt", 0)
    figures = {
        "database (growth)": total - empty,
        "  keyframe JPEGs": columns["keyframe_jpeg"],
        "  keyframe embeddings": columns["keyframe_embedding"],
        "  keyframe poses (map + session)": columns["keyframe_poses"],
        "  frame poses (every frame)": columns["frame_poses"],
        "  session tail image and speed track": columns["session_tail_png_and_speed"],
        "index file": index_file,
        "embeddings only (4 D bytes a keyframe)": keyframes * 4 * dim,
        **{f"export {k}": v["bytes"] for k, v in exports.items()},
        "export bundle without mapper.pt": exports["bundle"]["bytes"] - mapper,
    }
    say(
        f"  storage: {len(drive)} frames, {keyframes} keyframes over {km * 1000:.0f} m; "
        f"database +{(total - empty) / 1e6:.1f} MB, "
        f"bundle {exports['bundle']['bytes'] / 1e6:.1f} MB ({mapper / 1e6:.1f} MB of it mapper.pt)"
    )
    return {
        "frames": len(drive),
        "keyframes": keyframes,
        "path_m": round(km * 1000, 2),
        "embedding_dim": dim,
        "ingest": ingest,
        "database_empty_bytes": empty,
        "database_bytes": total,
        "tables_bytes": tables,
        "columns_bytes": columns,
        "index_file_bytes": index_file,
        "exports": exports,
        "figures": {
            name: {
                "bytes": b,
                "bytes_per_keyframe": round(b / max(keyframes, 1), 1),
                "mb_per_km": round(b / 1e6 / km, 3) if km > 0 else None,
            }
            for name, b in figures.items()
        },
    }


# --------------------------------------------------------------------------- 2 and 4. a fresh service process


def startup_probe(data_dir: str, weights: str, vo_mode: str | None, map_id: int, png: bytes, threads: int) -> dict:
    """In a fresh process: start the service on ``data_dir`` and load map ``map_id`` step by step."""
    t_import = time.perf_counter()
    set_threads(threads)
    quiet_index_log()
    import httpx

    from app.db import repositories as repo
    from app.main import create_app  # noqa: F401  (the service's imports, timed here rather than below)

    out: dict[str, Any] = {"import_s": time.perf_counter() - t_import, "rss_bytes": {"imported": rss_bytes()}}
    rss = out["rss_bytes"]
    settings = service_settings(Path(data_dir), weights=Path(weights), database_url=None, vo_mode=vo_mode, worker=False)
    t0 = time.perf_counter()
    with live_server(settings) as server:
        out["app_started_s"] = time.perf_counter() - t0  # lifespan: migrations, database, models
        with httpx.Client(base_url=server.base_url, timeout=600.0) as http:
            http.get("/health").raise_for_status()
            out["health_s"] = time.perf_counter() - t0
            rss["health"] = settled_rss()
            services = server.services
            with services.sessions() as db:
                row = repo.get_map(db, map_id=map_id)
                version, revision = row.encoder_version, int(row.revision)
                t = time.perf_counter()
                stats = repo.keyframe_stats(db, map_id=map_id, encoder_version=version)
                out["consistency_query_s"] = time.perf_counter() - t
            out["keyframes"] = stats.count
            t = time.perf_counter()
            index = services.index.index(map_id)
            out["index_load_s"] = time.perf_counter() - t
            report = services.index.report(map_id)
            out["index_report"] = None if report is None else {"outcome": report.outcome, "added": report.added}
            out["index_kind"] = None if index is None else index.kind
            rss["index"] = settled_rss()
            t = time.perf_counter()
            poses = server.app.state.pose_cache.get(services, map_id, revision)
            out["pose_load_s"] = time.perf_counter() - t
            out["pose_cache_bytes"] = int(poses.ids.nbytes + poses.poses.nbytes + poses.sessions.nbytes)
            rss["poses"] = settled_rss()
            t = time.perf_counter()
            _, timing, _ = ask(http, map_id, png, method="loose", k=5)
            out["first_query_s"] = time.perf_counter() - t
            out["first_query_server_ms"] = timing
            out["first_answer_s"] = time.perf_counter() - t0
            rss["first_answer"] = settled_rss()
            warm = [ask(http, map_id, png, method="loose", k=5) for _ in range(5)]
            out["warm_query_ms"] = statistics.median(w for w, _, _ in warm)
            out["warm_server_ms"] = {k: statistics.median(st[k] for _, st, _ in warm) for k in warm[0][1]}
        t_exit = time.perf_counter()
    out["shutdown_s"] = time.perf_counter() - t_exit  # the lifespan's end saves the indexes changed since load
    return out


def _probe_child(queue: Any, *args: Any) -> None:
    try:
        queue.put({"ok": startup_probe(*args)})
    except BaseException:
        queue.put({"error": traceback.format_exc()})


def run_probe(data_dir: Path, args: argparse.Namespace, map_id: int, png: bytes) -> dict[str, Any]:
    """``startup_probe`` in a spawned process (its RSS is the service's alone); raises on its failure."""
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    child_args = (str(data_dir), str(args.weights), args.vo_mode, map_id, png, args.threads)
    proc = ctx.Process(target=_probe_child, args=(queue, *child_args), name="startup-probe")
    t0 = time.perf_counter()
    proc.start()
    result: dict[str, Any] | None = None
    while result is None:
        try:
            result = queue.get(timeout=2)
        except Empty:
            if not proc.is_alive():
                raise RuntimeError(f"the start-up probe exited with code {proc.exitcode} and no result") from None
    proc.join(timeout=120)
    if "error" in result:
        raise RuntimeError(f"the start-up probe failed:\n{result['error']}")
    probe: dict[str, Any] = result["ok"]
    probe["process_s"] = time.perf_counter() - t0
    return probe


# --------------------------------------------------------------------------- report


def _pp(d: dict[str, Any], digits: int = 2) -> str:
    return f"{fmt(d['p50'], digits)} / {fmt(d['p99'], digits)}"


def _table(payload: dict[str, Any]) -> list[str]:
    lines: list[str] = []
    idx = payload["index"]
    lines += [
        f"1. Index alone (app.index.MapIndex; HNSW M {idx['params']['hnsw_m']}, efSearch "
        f"{idx['params']['hnsw_ef_search']}; the service uses Flat up to {idx['params']['flat_max']:,}); "
        "ms p50 / p99 per query; 'index step' = what relocalize() does with the index for a loose query",
        "",
        "| vectors | index | service default | build s | file MB | bytes/vector | RSS growth MB | search k=5 "
        "| distances to all N | distribution as served | index step | queries | recall@1 | recall 5@5 "
        "| top-1 within 1 % |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in idx["results"]:
        q = r["latency"]
        rc = r.get("recall")
        rec = (
            f"{rc['recall_at_1']:.3f} | {rc['recall_5_at_5']:.3f} | {rc['top1_within_1pct']:.3f}"
            if rc
            else "exact | exact | exact"
        )
        lines.append(
            f"| {r['vectors']:,} | {r['kind']} | {'yes' if r['service_default'] else ''} | {r['build_s']:.2f} "
            f"| {r['file_bytes'] / 1e6:.1f} | {r['file_bytes_per_vector']:.0f} | {r['rss_growth_bytes'] / 1e6:.0f} "
            f"| {_pp(q['search_k5_ms'])} | {_pp(q['distances_to_all_ms'])} | {_pp(q['service_distribution_ms'])} "
            f"| {_pp(q['service_index_step_ms'])} "
            f"| {q['queries']} | {rec} |"
        )
    probe = payload["startup"]
    n = probe["keyframes"]
    rss = probe["rss_bytes"]
    lines += [
        "",
        f"2. Memory of the service process (fresh process, uvicorn thread) loading a map of {n:,} keyframes (MB RSS)",
        "",
        "| service up (/health) | + index | + poses | after first answer | map loaded (index + poses) "
        "| per 100k keyframes |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    loaded = rss["poses"] - rss["health"]
    lines.append(
        f"| {rss['health'] / 1e6:.0f} | {(rss['index'] - rss['health']) / 1e6:+.0f} "
        f"| {(rss['poses'] - rss['index']) / 1e6:+.0f} | {rss['first_answer'] / 1e6:.0f} | {loaded / 1e6:.0f} "
        f"| {loaded / 1e6 * 100_000 / max(n, 1):.0f} |"
    )
    st = payload["storage"]
    lines += [
        "",
        f"3. Storage of one ingested drive ({st['frames']} frames, {st['keyframes']} keyframes, {st['path_m']:.0f} m "
        f"of true path; embeddings {st['embedding_dim']} float32)",
        "",
        "| what | bytes | bytes / keyframe | MB / km |",
        "|---|---:|---:|---:|",
    ]
    for name, f in st["figures"].items():
        lines.append(f"| {name} | {f['bytes']:,} | {f['bytes_per_keyframe']:,.0f} | {fmt(f['mb_per_km'], 3)} |")
    lines += [
        "",
        "| database growth by table and index (SQLite dbstat) | bytes | bytes / keyframe |",
        "|---|---:|---:|",
    ]
    for name, b in st["tables_bytes"].items():
        if b > 0:
            lines.append(f"| {name} | {b:,} | {b / max(st['keyframes'], 1):,.0f} |")
    big = payload["bench_database"]
    lines += [
        "",
        "| bench-filled database (keyframe rows only) | keyframes | bytes | bytes / keyframe |",
        "|---|---:|---:|---:|",
        f"| SQLite file, every map of part 5 | {big['keyframes']:,} | {big['bytes']:,} "
        f"| {big['bytes_per_keyframe']:,.0f} |",
    ]
    if big.get("bundle"):
        b = big["bundle"]
        lines.append(
            f"| bundle export of the {b['keyframes']:,}-keyframe map ({b['seconds']:.1f} s) | {b['keyframes']:,} "
            f"| {b['bytes']:,} | {b['bytes'] / b['keyframes']:,.0f} |"
        )
    report = probe.get("index_report") or {}
    lines += [
        "",
        f"4. Start-up with a map of {n:,} keyframes ({probe['index_kind']} index; "
        f"its file {report.get('outcome')}, {report.get('added')} keyframes caught up)",
        "",
        "| step | s |",
        "|---|---:|",
        f"| import the service (Python, torch, app) | {probe['import_s']:.2f} |",
        f"| build the app to lifespan started (migrations, database, models) | {probe['app_started_s']:.2f} |",
        f"| build the app to /health answered | {probe['health_s']:.2f} |",
        f"| first query: index load (file, check, catch-up) | {probe['index_load_s']:.2f} |",
        f"|   of it, the check's keyframe_stats query (timed alone first) | {probe['consistency_query_s']:.2f} |",
        f"| first query: keyframe poses into the pose cache | {probe['pose_load_s']:.2f} |",
        f"| first query: the answer itself (decode, embed, search, VO) | {probe['first_query_s']:.2f} |",
        f"| build the app to first relocalize answer | {probe['first_answer_s']:.2f} |",
        f"| a warm query after (median of 5, HTTP) | {probe['warm_query_ms'] / 1000:.3f} |",
        f"| shutdown (saves the caught-up index) | {probe['shutdown_s']:.2f} |",
    ]
    rebuild = [m for m in payload["maps"] if m["keyframes"] == n]
    if rebuild and rebuild[0].get("index_build_s") is not None:
        lines.append(
            "| rebuild from the database instead (no or bad index file; in-process) "
            f"| {rebuild[0]['index_build_s']:.2f} |"
        )
    lines += [
        "",
        f"5. Ingest into a map that already holds N keyframes ({payload['ingest_frames']} frames a session, batch "
        f"{payload['batch']}, VO {payload['vo_mode']}, {payload['rounds']} round(s); fps median and range)",
        "",
        "| map keyframes | index | ingest fps | range | database ms/frame | index ms/frame | index save s "
        "| save amortised ms/frame |",
        "|---:|---|---:|---|---:|---:|---:|---:|",
    ]
    for m in payload["maps"]:
        fps = [r["fps"] for r in m["ingest"]]
        db_ms = statistics.median(r["stage_ms_per_frame"].get("database", 0.0) for r in m["ingest"])
        ix_ms = statistics.median(r["stage_ms_per_frame"].get("index", 0.0) for r in m["ingest"])
        lines.append(
            f"| {m['keyframes']:,} | {m['index_kind']} | {statistics.median(fps):.1f} | {min(fps):.1f}–{max(fps):.1f} "
            f"| {db_ms:.2f} | {ix_ms:.2f} | {fmt(m['save_s'], 2)} | {fmt(m['save_ms_per_frame'], 2)} |"
        )
    return lines


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m bench.cost_curves", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--index-sizes", default=None, help="part 1 sizes (default 1000,10000,100000,1000000)")
    ap.add_argument("--map-sizes", default=None, help="database maps of part 5 (default 0,10000,100000)")
    ap.add_argument("--frames", type=int, default=None, help="frames of the rendered drive (default 512)")
    ap.add_argument("--ingest-frames", type=int, default=None, help="frames ingested per session (default 256)")
    ap.add_argument("--rounds", type=int, default=None, help="ingest rounds over the maps (default 2)")
    ap.add_argument("--batch", type=int, default=32, help="frames per ingest batch (default 32)")
    ap.add_argument("--query-budget-s", type=float, default=None, help="timed query seconds per index (default 15)")
    ap.add_argument("--max-queries", type=int, default=None, help="timed queries per index at most (default 200)")
    ap.add_argument("--noise", type=float, default=0.5, help="noise norm / median NN distance of real embeddings")
    ap.add_argument("--chunk", type=int, default=2_000, help="vectors per index add, keyframe rows per transaction")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS, help="folder with vo.pt and mapper.pt")
    ap.add_argument(
        "--vo-mode", choices=("net", "hybrid", "geometric"), default=None, help="default: the Settings default"
    )
    ap.add_argument("--threads", type=int, default=2, help="torch / FAISS threads (default 2)")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON, help=f"where the numbers go (default {DEFAULT_JSON})")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="under 2 minutes: indexes of 1k and 10k, maps of 0 and 2k keyframes, a 64-frame drive",
    )
    args = ap.parse_args(argv)
    for name, value in (QUICK if args.quick else FULL).items():
        if getattr(args, name) is None:  # what is given explicitly wins over --quick
            setattr(args, name, value)
    index_sizes = [int(s.replace("_", "")) for s in args.index_sizes.split(",") if s.strip()]
    map_sizes = sorted(int(s.replace("_", "")) for s in args.map_sizes.split(",") if s.strip())
    if not index_sizes or min(index_sizes) < 10 or not map_sizes or min(map_sizes) < 0 or max(map_sizes) < 1:
        ap.error("--index-sizes must be >= 10, --map-sizes >= 0 with one above 0")
    if args.frames < 8 or not 1 <= args.ingest_frames <= args.frames or args.rounds < 1 or args.batch < 1:
        ap.error("--frames must be >= 8, --ingest-frames in 1..frames, --rounds and --batch >= 1")
    command = command_line(MODULE, argv)
    check_weights(args.weights)
    set_threads(args.threads)
    quiet_index_log()

    from app.index import IndexParams
    from app.services import maps as map_service
    from app.services.container import build_services
    from models.reloc import LooseRelocConfig

    tag = uuid.uuid4().hex[:8]
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_cost_") as tmp_name:
        tmp = Path(tmp_name)
        before = machine()
        free = shutil.disk_usage(tmp).free
        say(f"command: {command}")
        say(f"machine: {before['cpus']} CPUs, load average {before['load_average']}; {free / 1e9:.1f} GB free in {tmp}")
        drive, render_s = render_drive(tmp / "drive", frames=args.frames, seed=args.seed)
        km = path_length_m(drive.poses) / 1000
        say(f"rendered {len(drive)} frames in {render_s:.1f} s ({km * 1000:.0f} m of true path)")
        settings = service_settings(
            tmp / "data", weights=args.weights, database_url=None, vo_mode=args.vo_mode, worker=False
        )
        services = build_services(settings)
        try:
            source = MapSource(services, drive, list(range(0, len(drive), 2)), args.noise, args.seed)
            queries = MapSource(services, drive, list(range(1, len(drive), 2)), args.noise, args.seed).embeddings
            jpeg_mean = float(np.mean([len(j) for j in source.jpegs]))
            need = 1.3 * sum(map_sizes) * (jpeg_mean + 600)
            if free < need:
                raise SystemExit(
                    f"{tmp} has {free / 1e9:.1f} GB free; maps of {map_sizes} need about {need / 1e9:.1f} GB"
                )
            params = IndexParams.from_settings(settings)
            say(
                f"{source.count} real embeddings (dim {source.dim}, unit norm {source.unit}), {len(queries)} query "
                f"embeddings; noise norm {source.noise_norm:.4f}; JPEG {jpeg_mean / 1024:.1f} kB; vo_mode "
                f"{settings.vo_mode} (default {default_vo_mode()}); index_flat_max {params.flat_max}, HNSW M "
                f"{params.hnsw_m}, efSearch {params.hnsw_ef_search}"
            )

            say("part 1: the index alone")
            index_rows: list[dict[str, Any]] = []
            for size in index_sizes:
                index_rows += index_costs(source, queries, size, settings, args)
            gc.collect()

            say("part 3: storage of one ingested drive")
            storage = storage_costs(services.pipeline, drive, tmp / "storage", args)
            shutil.rmtree(tmp / "storage", ignore_errors=True)

            say(f"part 5: maps of {map_sizes} keyframes in one database, then ingest")
            built: list[dict[str, Any]] = []
            for size in map_sizes:
                if size == 0:
                    row = map_service.create_map(services, name=f"bench-cost-empty-{tag}")
                    built.append({"map_id": int(row["id"]), "insert_s": 0.0, "index_build_s": None})
                else:
                    built.append(build_map(services, source, drive, size, args.chunk, tag))
                say(
                    f"  {size:>7,} keyframes: inserted in {built[-1]['insert_s']:.1f} s, index built from the "
                    f"database in {fmt(built[-1]['index_build_s'], 2)} s"
                )
            warm_map = int(map_service.create_map(services, name=f"bench-cost-warmup-{tag}")["id"])
            ingest_drive(services, warm_map, drive, min(args.ingest_frames, 2 * args.batch), args.batch, "warmup")
            runs: dict[int, list[dict[str, Any]]] = {size: [] for size in map_sizes}
            for r in range(args.rounds):
                for size, b in zip(map_sizes, built, strict=True):
                    run = ingest_drive(services, b["map_id"], drive, args.ingest_frames, args.batch, f"round-{r}")
                    runs[size].append(run)
                    say(
                        f"  round {r + 1}, map of {size:>7,}: {run['fps']:.1f} frames/s, {run['keyframes']} "
                        f"keyframes; database {run['stage_ms_per_frame'].get('database', 0):.2f} ms/frame, "
                        f"index {run['stage_ms_per_frame'].get('index', 0):.2f} ms/frame"
                    )

            big = built[-1]
            say(f"parts 2 and 4: a fresh service process loads the map of {map_sizes[-1]:,} keyframes")
            probe = run_probe(tmp / "data", args, int(big["map_id"]), drive.pngs[1])
            rss = probe["rss_bytes"]
            say(
                f"  /health after {probe['health_s']:.1f} s, index loaded in {probe['index_load_s']:.2f} s "
                f"({probe['index_report']}), poses in {probe['pose_load_s']:.2f} s, first answer after "
                f"{probe['first_answer_s']:.1f} s; RSS {rss['health'] / 1e6:.0f} -> {rss['poses'] / 1e6:.0f} MB"
            )

            maps_out: list[dict[str, Any]] = []
            save_every = settings.index_save_every
            for size, b in zip(map_sizes, built, strict=True):
                index = services.index.index(b["map_id"])
                t0 = time.perf_counter()
                saved = services.index.save(b["map_id"])
                save_s = time.perf_counter() - t0
                kf_per_frame = sum(r["keyframes"] for r in runs[size]) / sum(r["frames"] for r in runs[size])
                maps_out.append(
                    {
                        "keyframes": size,
                        "map_id": b["map_id"],
                        "index_kind": None if index is None else index.kind,
                        "insert_s": round(b["insert_s"], 3),
                        "index_build_s": None if b["index_build_s"] is None else round(b["index_build_s"], 3),
                        "index_file_bytes": saved.stat().st_size if saved is not None else None,
                        "save_s": round(save_s, 4),
                        # ingest saves the index every save_every keyframes: that many keyframes' frames share one save
                        "save_ms_per_frame": round(1000 * save_s * kf_per_frame / save_every, 4)
                        if kf_per_frame
                        else None,
                        "ingest": runs[size],
                    }
                )

            db_bytes = sqlite_bytes(services)
            total_kf = keyframe_count(services)
            bench_db: dict[str, Any] = {
                "keyframes": total_kf,
                "bytes": db_bytes,
                "bytes_per_keyframe": db_bytes / max(total_kf, 1),
            }
            middle = [b for size, b in zip(map_sizes, built, strict=True) if 0 < size < map_sizes[-1]]
            if middle:  # a bundle of the bench-filled maps too, but not of the largest (1.5 GB at 100k)
                map_id = int(middle[-1]["map_id"])
                bundle = export_sizes(services, map_id, ("bundle",))["bundle"]
                bench_db["bundle"] = {**bundle, "keyframes": keyframe_count(services, map_id)}
                say(f"  bundle of map {map_id}: {bundle['bytes'] / 1e6:.1f} MB in {bundle['seconds']:.1f} s")
            versions = services.pipeline.versions()
            database_kind = services.database_kind
        finally:
            services.close()
        after = machine()
        payload: dict[str, Any] = {
            "benchmark": MODULE,
            "command": command,
            "quick": bool(args.quick),
            "vo_mode": settings.vo_mode,
            "database": database_kind,
            "worker": False,
            "batch": args.batch,
            "ingest_frames": args.ingest_frames,
            "rounds": args.rounds,
            "weights": str(args.weights),
            "models": versions,
            "source": {
                "frames_rendered": len(drive),
                "render_seconds": round(render_s, 2),
                "path_m": round(km * 1000, 2),
                "seed": args.seed,
                "real_embeddings": source.count,
                "query_embeddings": len(queries),
                "dim": source.dim,
                "unit_norm": source.unit,
                "median_nn_distance": source.median_nn,
                "noise_norm": source.noise_norm,
                "jpeg_bytes_mean": jpeg_mean,
            },
            "index": {
                "params": {
                    "flat_max": params.flat_max,
                    "hnsw_m": params.hnsw_m,
                    "hnsw_ef_search": params.hnsw_ef_search,
                },
                "chunk": args.chunk,
                "query_budget_s": args.query_budget_s,
                # what the service's query path read when this ran (None: not a setting then)
                "reloc_distribution_rows": getattr(settings, "reloc_distribution_rows", None),
                "loose_search_k": getattr(LooseRelocConfig(), "search_k", None),
                "results": index_rows,
            },
            "storage": storage,
            "maps": maps_out,
            "bench_database": bench_db,
            "startup": probe,
            "wall_s": round(time.perf_counter() - started, 1),
            "machine_before": before,
            "machine_after": after,
        }
    say()
    say("\n".join(_table(payload)))
    say()
    say(
        f"vo_mode {payload['vo_mode']}; SQLite; worker off; torch threads {after['torch_threads']}; load average "
        f"before {before['load_average']}, after {after['load_average']}; {payload['wall_s']:.0f} s in all"
    )
    say(f"command: {command}")
    say(f"wrote {write_json(args.json, payload)}")


if __name__ == "__main__":
    main()
