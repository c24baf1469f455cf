"""What ``bench.ingest`` and ``bench.reloc_latency`` share: settings, a rendered drive, a live server.

Everything here is the real thing: the renderer of ``models.data.synth``, the service's own
``Settings``/``create_app``, and uvicorn on a loopback port in a background thread (as
``tests/app/api/test_restart_and_server.py`` runs it). Nothing is faked or hard-coded.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shlex
import socket
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_WEIGHTS = REPO / "models" / "weights"


def heldout_arguments(parser: Any) -> None:
    """The options of every benchmark on the held-out KITTI-00 route: where the shared data is,
    where its renders are cached, and which weights to load."""
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared")
    parser.add_argument("--work", type=Path, default=REPO / "runs" / "weights" / "heldout")
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)


def set_threads(n: int = 2) -> None:
    """Torch (and FAISS's OpenMP) on ``n`` threads: the benchmark machine has 2 cores."""
    import torch

    torch.set_num_threads(n)
    try:
        import faiss

        faiss.omp_set_num_threads(n)
    except (ImportError, AttributeError):
        pass


def quiet_index_log() -> None:
    """Hide the index manager's "rebuilding the index of map N" warnings: every fresh map of a
    benchmark logs one (its first keyframes, or the rebuild the benchmark asks for)."""
    logging.getLogger("app.index.manager").setLevel(logging.ERROR)


def command_line(module: str, argv: Sequence[str] | None) -> str:
    """The exact command that reproduces this run, from the repository root."""
    args = list(argv) if argv is not None else sys.argv[1:]
    return " ".join(["python", "-m", module, *(shlex.quote(a) for a in args)])


def machine() -> dict[str, Any]:
    """Where the figures come from (they mean little without the load average)."""
    import torch

    return {
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
    }


def check_weights(weights: Path) -> tuple[Path, Path]:
    """(vo.pt, mapper.pt) of a weights folder; exits with a clear message if one is missing."""
    vo, mapper = weights / "vo.pt", weights / "mapper.pt"
    missing = [str(p) for p in (vo, mapper) if not p.is_file()]
    if missing:
        sys.exit(f"weights not found: {', '.join(missing)} (pass --weights DIR holding vo.pt and mapper.pt)")
    return vo, mapper


def service_settings(
    data_dir: Path, *, weights: Path, database_url: str | None, vo_mode: str | None = None, **overrides: Any
) -> Any:
    """``Settings.explicit`` for the benchmarks: the given weights and database, defaults otherwise
    (API keys off: the benchmarks measure the pipeline, not the one indexed key lookup)."""
    from app.core.config import Settings

    vo, mapper = check_weights(weights)
    values: dict[str, Any] = {
        "data_dir": data_dir,
        "vo_weights": vo,
        "mapper_weights": mapper,
        "auth": False,
        **overrides,
    }
    if database_url:
        values["database_url"] = database_url
    if vo_mode is not None:
        values["vo_mode"] = vo_mode
    return Settings.explicit(**values)


def default_vo_mode() -> str:
    from app.core.config import Settings

    return str(Settings.model_fields["vo_mode"].default)


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Drive:
    """A rendered drive (KITTI layout): its image files, their PNG bytes, times, poses, camera."""

    root: Path
    paths: tuple[Path, ...]
    pngs: list[bytes]
    times: np.ndarray
    poses: np.ndarray  # (N, 3, 4) ground truth T_world_camera
    intrinsics: Any  # models.data.kitti.Intrinsics

    @property
    def camera(self) -> dict[str, float | int]:
        k = self.intrinsics
        return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}

    def __len__(self) -> int:
        return len(self.pngs)


def render_drive(
    root: Path, *, frames: int, seed: int, width: int = 416, height: int = 128, workers: int = 2
) -> tuple[Drive, float]:
    """Render a procedural drive with the real renderer; returns it and the seconds it took."""
    from models.data.kitti import KittiSequence
    from models.data.synth.generate import generate_sequence

    t0 = time.perf_counter()
    generate_sequence(
        root,
        "00",
        frames=frames,
        width=width,
        height=height,
        seed=seed,
        photometric=True,
        vibration=True,
        workers=workers,
        progress=False,
    )
    seconds = time.perf_counter() - t0
    seq = KittiSequence.open(root, "00")
    drive = Drive(
        root=root,
        paths=seq.image_paths,
        pngs=[p.read_bytes() for p in seq.image_paths],
        times=np.asarray(seq.times, dtype=np.float64),
        poses=seq.require_poses(),
        intrinsics=seq.intrinsics,
    )
    return drive, seconds


# --------------------------------------------------------------------------- server


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class LiveServer:
    base_url: str
    app: Any  # the FastAPI app; ``app.state.services`` once started

    @property
    def services(self) -> Any:
        return self.app.state.services


@contextmanager
def live_server(settings: Any, *, pipeline: Any = None, start_timeout_s: float = 300.0) -> Iterator[LiveServer]:
    """``create_app(settings, pipeline=...)`` served by uvicorn on 127.0.0.1 in a background thread."""
    import uvicorn

    from app.main import create_app

    app = create_app(settings, pipeline=pipeline)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + start_timeout_s
        while not server.started:
            if not thread.is_alive():
                raise RuntimeError("uvicorn exited during start-up (see the log above)")
            if time.monotonic() > deadline:
                raise RuntimeError(f"uvicorn did not start within {start_timeout_s:.0f} s")
            time.sleep(0.05)
        yield LiveServer(base_url=f"http://127.0.0.1:{port}", app=app)
    finally:
        server.should_exit = True
        thread.join(timeout=120)


# --------------------------------------------------------------------------- output


def percentiles(values: Sequence[float], qs: Sequence[float] = (50, 99)) -> dict[str, float | None]:
    """``{"p50": ..., "p99": ...}`` (numpy's linear interpolation); None for no values."""
    arr = np.asarray(values, dtype=np.float64)
    return {f"p{q:g}": (float(np.percentile(arr, q)) if arr.size else None) for q in qs}


def fmt(value: float | None, digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def write_json(path: Path, payload: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)
    return path


def stage_seconds(pipeline: Any) -> dict[str, dict[str, float | int]]:
    """A copy of ``pipeline.times``: seconds and frame counts per stage since start."""
    seconds, counts = pipeline.times.snapshot()
    return {k: {"seconds": round(seconds[k], 4), "frames": int(counts.get(k, 0))} for k in sorted(seconds)}


def stage_delta(
    after: dict[str, dict[str, float | int]], before: dict[str, dict[str, float | int]]
) -> dict[str, dict[str, float | int]]:
    """What the pipeline spent between two :func:`stage_seconds` snapshots."""
    out: dict[str, dict[str, float | int]] = {}
    for k, v in after.items():
        b = before.get(k, {"seconds": 0.0, "frames": 0})
        out[k] = {
            "seconds": round(float(v["seconds"]) - float(b["seconds"]), 4),
            "frames": int(v["frames"]) - int(b["frames"]),
        }
    return out
