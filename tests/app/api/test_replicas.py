"""Two real `atdn serve` processes, A and B, on one fresh Postgres database (issue 10 §4).

What goes through A reaches B promptly: a map A creates is usable on B; a keyframe A ingests
is found by a relocalization on B; the worker's optimisation moves B's answer into the map
frame; a map A deletes is 404 on B and gone from B's memory. The poll is set to 60 s, so only
LISTEN/NOTIFY explains what arrives within seconds. B's listener, its backend killed, comes
back on its own. Each replica has its own data folder, so its own FAISS indexes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg
import pytest
from prometheus_client.parser import text_string_to_metric_families

from app.db import migrate
from app.db.notify import libpq_url
from app.services.container import build_services
from app.services.mapbuilder import MapBuilder
from app.services.pipeline import Pipeline
from tests.app.conftest import POSTGRES
from tests.utils.db import POSTGRES_ADMIN_URL
from tests.utils.service import Drive, frames_form, serve_env, serve_processes, service_settings, street_twice

pytestmark = pytest.mark.parametrize("backend", [POSTGRES], indirect=True)  # NOTIFY is Postgres's

FRAMES = 40
A_FRAMES = (0, 26)  # vehicle A
B_FRAMES = (14, 40)  # vehicle B starts where A is midway, in its own frame (as test_shared_map's street)
POLL_S = 60  # the safety-net poll: far beyond every deadline below
PROMPTLY_S = 5.0


@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> tuple[Drive, Drive]:
    """One procedural street rendered twice: the same world, other exposure and noise."""
    return street_twice(tmp_path_factory.mktemp("street"), frames=FRAMES, seed=31)


def _index_vectors(http: httpx.Client, map_id: int) -> int | None:
    """How many vectors the server's index of the map holds (None: the map is not loaded there)."""
    for family in text_string_to_metric_families(http.get("/metrics").text):
        for sample in family.samples:
            if sample.name == "atdn_index_vectors" and sample.labels.get("map_id") == str(map_id):
                return int(sample.value)
    return None


def _within(condition: Callable[[], bool], seconds: float = PROMPTLY_S) -> None:
    """Wait for ``condition()``; fail past ``seconds`` (set far below ``POLL_S``)."""
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < seconds, f"not within {seconds} s"
        time.sleep(0.01)


def _upload(http: httpx.Client, sid: int, drive: Drive, start: int, stop: int, first: int) -> dict[str, Any]:
    files, data = frames_form(drive, start, stop)
    meta = json.loads(data["meta"])
    for f in meta["frames"]:
        f["index"] -= first  # a session's frames count from 0 wherever the drive starts
    r = http.post(f"/v1/sessions/{sid}/frames", files=files, data={"meta": json.dumps(meta)})
    assert r.status_code == 200, r.text
    return dict(r.json())


def _relocalize(http: httpx.Client, map_id: int, png: bytes) -> dict[str, Any]:
    r = http.post(f"/v1/maps/{map_id}/relocalize", files={"image": ("q.png", png, "image/png")})
    assert r.status_code == 200, r.text
    return dict(r.json())


def _listener_pids(db_url: str, application_name: str) -> list[int]:
    with psycopg.connect(libpq_url(db_url), autocommit=True) as conn:
        rows = conn.execute("SELECT pid FROM pg_stat_activity WHERE application_name = %s", [application_name])
        return [int(pid) for (pid,) in rows]


def test_what_one_replica_commits_the_other_serves_promptly(
    db_url: str, tmp_path: Path, street: tuple[Drive, Drive], pipeline: Pipeline
) -> None:
    a_drive, b_drive = street
    migrate.upgrade(db_url)  # once, before two processes start on it
    envs = [serve_env(tmp_path / name, db_url, replica_poll_s=POLL_S, migrate_on_start="false") for name in ("a", "b")]
    with (
        serve_processes(envs, tmp_path) as (a, b),
        httpx.Client(base_url=a.url, timeout=60) as on_a,
        httpx.Client(base_url=b.url, timeout=60) as on_b,
    ):
        listener = f"atdn-listener-{b.proc.pid}"
        assert len(_listener_pids(db_url, listener)) == 1

        # a map made on A is usable on B; B loads its index with the first batch in it
        map_id = on_a.post("/v1/maps", json={"name": "replicated"}).json()["id"]
        s = on_b.post(f"/v1/maps/{map_id}/sessions", json={"vehicle_id": "A", "camera": a_drive.camera})
        assert s.status_code == 201, s.text
        sid_a = s.json()["id"]
        _upload(on_a, sid_a, a_drive, 0, 16, 0)
        assert _relocalize(on_b, map_id, a_drive.pngs[8])["keyframe_id"] is not None
        held = _index_vectors(on_b, map_id)
        assert held == on_a.get(f"/v1/maps/{map_id}").json()["keyframe_count"]

        # a keyframe ingested through A is found by a relocalization on B, the same id
        body = _upload(on_a, sid_a, a_drive, 16, A_FRAMES[1], 0)
        total = on_a.get(f"/v1/maps/{map_id}").json()["keyframe_count"]
        assert held is not None and total > held
        _within(lambda: _index_vectors(on_b, map_id) == total)
        newest = [f for f in body["frames"] if f["keyframe_id"] is not None][-1]
        found = _relocalize(on_b, map_id, a_drive.pngs[newest["index"]])
        assert found["keyframe_id"] == newest["keyframe_id"]

        # vehicle B, in its own frame until the worker aligns it; the worker's commit moves B's answer
        s = on_a.post(f"/v1/maps/{map_id}/sessions", json={"vehicle_id": "B", "camera": b_drive.camera})
        sid_b = s.json()["id"]
        for start in range(B_FRAMES[0], B_FRAMES[1], 16):
            _upload(on_a, sid_b, b_drive, start, min(B_FRAMES[1], start + 16), B_FRAMES[0])
        total = on_a.get(f"/v1/maps/{map_id}").json()["keyframe_count"]
        _within(lambda: _index_vectors(on_b, map_id) == total)
        query = b_drive.pngs[B_FRAMES[1] - 3]  # seen by vehicle B only
        before = _relocalize(on_b, map_id, query)
        assert (before["session_id"], before["aligned"]) == (sid_b, False)
        worker = build_services(service_settings(tmp_path / "worker", db_url, migrate_on_start=False), pipeline)
        try:
            reports = MapBuilder(worker).run_until_idle()
        finally:
            worker.close()
        assert any(r.optimised for r in reports)
        after = _relocalize(on_b, map_id, query)
        assert after["aligned"] is True and after["session_id"] == sid_b
        optimised = {
            k["id"]: k["pose"] for k in on_a.get(f"/v1/maps/{map_id}/keyframes", params={"limit": 1000}).json()["data"]
        }
        for c in after["candidates"]:  # B's cached keyframe poses are the worker's
            np.testing.assert_allclose(c["pose"], optimised[c["keyframe_id"]], atol=1e-6)
        moved = np.linalg.norm(np.reshape(after["pose"], (3, 4))[:, 3] - np.reshape(before["pose"], (3, 4))[:, 3])
        assert moved > 5.0, moved  # from B's own frame into A's, metres along the street

        # B's listener, its backend killed, reconnects and listens again
        (killed,) = _listener_pids(db_url, listener)
        with psycopg.connect(libpq_url(POSTGRES_ADMIN_URL), autocommit=True) as admin:
            assert admin.execute("SELECT pg_terminate_backend(%s)", [killed]).fetchone() == (True,)
        _within(lambda: _listener_pids(db_url, listener) not in ([], [killed]))
        _upload(on_a, sid_a, a_drive, A_FRAMES[1], FRAMES, 0)
        total = on_a.get(f"/v1/maps/{map_id}").json()["keyframe_count"]
        _within(lambda: _index_vectors(on_b, map_id) == total)

        # a map deleted on A is 404 on B, and B lets go of its index
        assert on_a.delete(f"/v1/maps/{map_id}").status_code == 204
        assert on_b.get(f"/v1/maps/{map_id}").status_code == 404
        r = on_b.post(f"/v1/maps/{map_id}/relocalize", files={"image": ("q.png", query, "image/png")})
        assert r.status_code == 404
        _within(lambda: _index_vectors(on_b, map_id) is None)
    for server in (a, b):
        assert "Traceback" not in server.log.read_text(), server.log.read_text()[-3000:]
