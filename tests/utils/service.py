"""The real service for tests: settings on a test database, a rendered drive, upload helpers."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.core.config import Settings
from models.data.kitti import KittiSequence


@dataclass(frozen=True)
class Drive:
    """A rendered drive: PNG bytes of every frame, its times, ground truth and camera."""

    root: Path
    sequence: str
    pngs: list[bytes]
    times: np.ndarray
    poses: np.ndarray
    camera: dict[str, float | int]

    @classmethod
    def open(cls, root: Path, sequence: str) -> Drive:
        seq = KittiSequence.open(root, sequence)
        k = seq.intrinsics
        camera = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}
        return cls(root, sequence, [p.read_bytes() for p in seq.image_paths], seq.times, seq.require_poses(), camera)


def weights_dir() -> Path:
    """The weights the service tests load: the bundled ones, or ``ATDN_TEST_WEIGHTS_DIR``."""
    from app.services.pipeline import DEFAULT_WEIGHTS_DIR

    return Path(os.environ.get("ATDN_TEST_WEIGHTS_DIR", DEFAULT_WEIGHTS_DIR))


def service_settings(data_dir: Path, database_url: str, **overrides: object) -> Settings:
    values: dict[str, object] = {
        "vo_weights": weights_dir() / "vo.pt",
        "mapper_weights": weights_dir() / "mapper.pt",
        # tests run the map-building worker explicitly (MapBuilder.run_until_idle), so that what
        # they assert does not race a background thread; the shared-map tests also run it live
        "worker": False,
        # API keys are off here, as with `atdn serve --insecure-dev`; tests/app/api/test_auth.py
        # turns them on and walks every route with every kind of caller
        "auth": False,
        **overrides,
    }
    return Settings.explicit(data_dir=data_dir, database_url=database_url, **values)


def frames_form(drive: Drive, start: int, stop: int) -> tuple[list[tuple[str, tuple[str, bytes, str]]], dict[str, str]]:
    """The multipart ``files`` and ``data`` of one upload batch of frames start..stop-1."""
    files = [("images", (f"{i:06d}.png", drive.pngs[i], "image/png")) for i in range(start, stop)]
    meta = {"frames": [{"index": i, "timestamp": float(drive.times[i])} for i in range(start, stop)]}
    return files, {"meta": json.dumps(meta)}


@contextmanager
def loopback_server(app: Any, start_timeout_s: float = 30.0) -> Iterator[str]:
    """A real uvicorn serving ``app`` on a free loopback port, in a thread; yields its base URL."""
    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + start_timeout_s
        while not server.started:
            if time.monotonic() > deadline or not thread.is_alive():
                raise RuntimeError(f"uvicorn did not start on 127.0.0.1:{port}")
            time.sleep(0.05)
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
