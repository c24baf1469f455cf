"""The real service for tests: settings on a test database, a rendered drive, upload helpers."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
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


def street_twice(root: Path, *, frames: int, seed: int) -> tuple[Drive, Drive]:
    """One procedural street (416x128) rendered twice, the second with other exposure and
    noise: two vehicles' drives through one world, as sequences 00 and 01 under ``root``."""
    from models.data.synth.generate import generate_sequence

    for seq, photo in (("00", None), ("01", 99)):
        generate_sequence(
            root,
            seq,
            frames=frames,
            width=416,
            height=128,
            seed=seed,
            photometric=True,
            photo_seed=photo,
            progress=False,
        )
    return Drive.open(root, "00"), Drive.open(root, "01")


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


@dataclass(frozen=True)
class ServeProcess:
    """A real `atdn serve` in a process of its own, on a loopback port; its output goes to ``log``."""

    proc: subprocess.Popen[bytes]
    url: str
    log: Path


def serve_env(data_dir: Path, database_url: str, **settings: object) -> dict[str, str]:
    """The environment of an `atdn serve` process on this database, with the test weights, API
    keys off and the worker off (as ``service_settings``), and ``settings`` as ``ATDN_*``."""
    env = {
        **os.environ,
        "ATDN_DATA_DIR": str(data_dir),
        "ATDN_DATABASE_URL": database_url,
        "ATDN_VO_WEIGHTS": str(weights_dir() / "vo.pt"),
        "ATDN_MAPPER_WEIGHTS": str(weights_dir() / "mapper.pt"),
        "ATDN_WORKER": "false",
        "ATDN_AUTH": "off",
    }
    env.update({f"ATDN_{name.upper()}": str(value) for name, value in settings.items()})
    return env


@contextmanager
def serve_processes(
    envs: Sequence[dict[str, str]], log_dir: Path, start_timeout_s: float = 180.0
) -> Iterator[list[ServeProcess]]:
    """One `atdn serve` per environment, started side by side on free loopback ports; yields
    them once each answers /health, and SIGTERMs them (then SIGKILLs) at the end."""
    servers: list[ServeProcess] = []
    try:
        for i, env in enumerate(envs):
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = int(s.getsockname()[1])
            log = log_dir / f"serve-{i}.log"
            with log.open("ab") as out:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--log-level", "warning"],
                    env=env,
                    stdout=out,
                    stderr=out,
                )
            servers.append(ServeProcess(proc, f"http://127.0.0.1:{port}", log))
        deadline = time.monotonic() + start_timeout_s
        for server in servers:
            while True:
                if server.proc.poll() is not None:
                    raise AssertionError(f"atdn serve exited: {server.log.read_text()[-2000:]}")
                try:
                    if httpx.get(f"{server.url}/health", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise AssertionError(f"atdn serve did not start within {start_timeout_s:.0f} s")
                time.sleep(0.1)
        yield servers
    finally:
        for server in servers:
            server.proc.terminate()
        for server in servers:
            try:
                server.proc.wait(30)
            except subprocess.TimeoutExpired:
                server.proc.kill()
                server.proc.wait(10)
