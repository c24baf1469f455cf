"""A real `atdn serve` SIGKILLed mid-upload, three times: the vehicle's retry of the same batch
with the same Idempotency-Key succeeds within seconds, nothing acknowledged is lost, nothing is
doubled, and the index holds exactly the database's keyframes."""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from app.core.config import Settings
from app.db import repositories as repo
from app.db.engine import engine_from_settings, session_factory
from app.index.manager import IndexManager
from tests.utils.service import Drive, frames_form, serve_env

BATCH = 8
RETRY_WITHIN_S = 30.0


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(env: dict[str, str], port: int, log: Path) -> subprocess.Popen[bytes]:
    out = log.open("ab")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--log-level", "warning"],
        env=env,
        stdout=out,
        stderr=out,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"atdn serve exited: {log.read_text()[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError("atdn serve did not start")


def _batch(drive: Drive, start: int) -> tuple[list, dict[str, str]]:
    files, data = frames_form(drive, start, start + BATCH)
    return files, data


def test_sigkill_mid_upload_then_the_retry_succeeds_within_seconds(  # type: ignore[no-untyped-def]
    migrated_url: str, tmp_path: Path, drive: Drive
) -> None:
    data_dir = tmp_path / "data"
    env = serve_env(data_dir, migrated_url)
    port = _port()
    url = f"http://127.0.0.1:{port}"
    log = tmp_path / "serve.log"
    proc = _start(env, port, log)
    rng = np.random.default_rng(11)
    retry_seconds = []
    try:
        m = httpx.post(f"{url}/v1/maps", json={"name": "crash"}).json()
        sid = httpx.post(f"{url}/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": drive.camera}).json()[
            "id"
        ]
        acknowledged = 0
        for crash in range(3):
            start = acknowledged
            files, data = _batch(drive, start)
            key = f"batch-{start}"

            def doomed(files=files, data=data, key=key) -> None:  # type: ignore[no-untyped-def]
                # the server dies under it: the vehicle never sees an answer
                with contextlib.suppress(httpx.HTTPError):
                    httpx.post(
                        f"{url}/v1/sessions/{sid}/frames",
                        files=files,
                        data=data,
                        headers={"Idempotency-Key": key},
                        timeout=60,
                    )

            sender = threading.Thread(target=doomed)
            sender.start()
            time.sleep(float(rng.uniform(0.05, 0.4)))  # somewhere inside the request
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            sender.join(30)
            proc = _start(env, port, log)
            t0 = time.monotonic()
            while True:
                r = httpx.post(
                    f"{url}/v1/sessions/{sid}/frames",
                    files=files,
                    data=data,
                    headers={"Idempotency-Key": key},
                    timeout=60,
                )
                if r.status_code == 200:
                    break
                assert r.status_code == 409 and r.json()["code"] == "idempotency_in_flight", r.text
                assert time.monotonic() - t0 < RETRY_WITHIN_S, "the dead request's claim was never taken over"
                time.sleep(0.5)
            retry_seconds.append(time.monotonic() - t0)
            body = r.json()
            assert [f["index"] for f in body["frames"]] == list(range(start, start + BATCH)), crash
            acknowledged += BATCH
            # a replay of the acknowledged batch is the stored answer, not a second ingest
            again = httpx.post(
                f"{url}/v1/sessions/{sid}/frames", files=files, data=data, headers={"Idempotency-Key": key}
            )
            assert again.status_code == 200 and again.json() == body
        session = httpx.get(f"{url}/v1/sessions/{sid}").json()
        assert session["frame_count"] == acknowledged and session["next_index"] == acknowledged
        traj = httpx.get(f"{url}/v1/sessions/{sid}/trajectory").json()["frames"]
        assert [f["index"] for f in traj] == list(range(acknowledged))  # nothing lost, nothing doubled
    finally:
        proc.send_signal(signal.SIGINT)  # a clean stop saves the indexes
        proc.wait(60)
    assert max(retry_seconds) < RETRY_WITHIN_S, retry_seconds
    print(f"retry succeeded {', '.join(f'{s:.1f}' for s in retry_seconds)} s after each restart")

    settings = Settings.explicit(data_dir=data_dir, database_url=migrated_url)
    engine = engine_from_settings(settings)
    try:
        factory = session_factory(engine)
        with factory() as db:
            kf = repo.keyframes_after(db, map_id=m["id"], after_id=-1, limit=10_000)
        index = IndexManager.from_settings(settings, factory).index(m["id"])
        assert index is not None
        assert sorted(index.ids().tolist()) == sorted(kf.ids.tolist())
    finally:
        engine.dispose()
