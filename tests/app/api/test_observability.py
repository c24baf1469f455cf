"""/metrics counts what the service did; every request has an id and one JSON log line."""

from __future__ import annotations

import json
import logging
import threading
import time

import cv2
import numpy as np
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from app.api.observability import JsonFormatter
from app.services import access
from tests.utils.service import Drive, frames_form


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_metrics_count_uploads_relocalizations_and_requests(client: TestClient, session_id: int, drive: Drive) -> None:
    # the pipeline (and its stage timings) is shared by every app of a test run: compare deltas
    before = _samples(client.get("/metrics").text)
    files, data = frames_form(drive, 0, 8)
    body = client.post(f"/v1/sessions/{session_id}/frames", files=files, data=data).json()
    map_id = client.get(f"/v1/sessions/{session_id}").json()["map_id"]
    places = 0
    for _ in range(2):  # the same query twice: its keyframe's image is read once, then remembered
        r = client.post(f"/v1/maps/{map_id}/relocalize", files={"image": ("q.png", drive.pngs[3], "image/png")})
        assert r.status_code == 200
        places += r.json()["places_verified"]
    m = _samples(client.get("/metrics").text)
    assert places >= 2 and m[("atdn_reloc_places_verified_total", ())] == places
    assert m[("atdn_reloc_answers_moved_total", ())] == 0  # a frame of the map's own drive
    assert m[("atdn_reloc_pairs_equalized_total", ())] == 0  # ... under the map's own light
    # the same frame, dark, as if taken at night: its pair closes only on the equalized images
    frame = cv2.imdecode(np.frombuffer(drive.pngs[3], np.uint8), cv2.IMREAD_COLOR)
    dark = cv2.imencode(".png", (frame.astype(np.float32) * 0.1).round().astype(np.uint8))[1].tobytes()
    r = client.post(f"/v1/maps/{map_id}/relocalize", files={"image": ("dark.png", dark, "image/png")})
    assert r.status_code == 200
    m = _samples(client.get("/metrics").text)
    assert m[("atdn_reloc_pairs_equalized_total", ())] >= 1
    assert m[("atdn_frames_ingested_total", ())] == 8
    assert m[("atdn_keyframes_added_total", ())] == body["keyframes_added"] > 0
    outcomes = {o: m[("atdn_relocalizations_total", (("outcome", o),))] for o in ("match", "outlier")}
    assert sum(outcomes.values()) == 3
    reads = {o: m[("atdn_keyframe_image_reads_total", (("outcome", o),))] for o in ("hit", "miss")}
    assert reads["miss"] >= 1 and reads["hit"] >= 1, reads
    route = (("method", "POST"), ("route", "/v1/sessions/{session_id}/frames"), ("status", "200"))
    assert m[("atdn_http_requests_total", route)] == 1  # the template, not the id
    assert m[("atdn_http_request_seconds_count", route[:2])] == 1
    assert m[("atdn_index_vectors", (("map_id", str(map_id)),))] == body["keyframes_added"]
    # the worker is off in tests: every keyframe is still ahead of it
    assert m[("atdn_worker_lag_keyframes", (("map_id", str(map_id)),))] == body["keyframes_added"]
    for stage in ("decode", "vo", "encoder", "database", "index", "vo_flow", "vo_essential", "vo_road"):
        key = ("atdn_stage_seconds_total", (("stage", stage),))
        assert m[key] > before.get(key, 0.0), stage
    key = ("atdn_stage_frames_total", (("stage", "decode"),))
    assert m[key] - before.get(key, 0.0) == 8
    # each lane counts its callers' waits: the upload took its lane once, the query its own
    # twice or more a query (the embedding, then each pair it refines against)
    waits = {
        lane: m[("atdn_stage_frames_total", (("stage", f"{lane}_wait"),))]
        - before.get(("atdn_stage_frames_total", (("stage", f"{lane}_wait"),)), 0.0)
        for lane in ("uploads", "queries")
    }
    assert waits["uploads"] == 1 and waits["queries"] >= 4, waits
    for lane in ("uploads", "queries"):
        assert m[("atdn_inference_waiting", (("lane", lane),))] == 0  # nothing queued now


def test_metrics_show_an_upload_queued_behind_another(client: TestClient, session_id: int, drive: Drive) -> None:
    """While one upload holds the lane of uploads, a second one waits, and /metrics counts it."""
    pipeline = client.app.state.services.pipeline  # type: ignore[attr-defined]
    uploads, _ = pipeline.lanes()
    files, data = frames_form(drive, 0, 4)
    answers: list[int] = []
    with pipeline.inference():  # an upload batch in progress
        waiting = threading.Thread(
            target=lambda: answers.append(
                client.post(f"/v1/sessions/{session_id}/frames", files=files, data=data).status_code
            )
        )
        waiting.start()
        deadline = time.monotonic() + 30
        while uploads.waiting < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        m = _samples(client.get("/metrics").text)
        assert m[("atdn_inference_waiting", (("lane", "uploads"),))] == 1
        assert m[("atdn_inference_waiting", (("lane", "queries"),))] == 0
    waiting.join(120)
    assert answers == [200]
    assert _samples(client.get("/metrics").text)[("atdn_inference_waiting", (("lane", "uploads"),))] == 0


def test_every_request_has_an_id_and_one_json_log_line(client: TestClient, caplog) -> None:  # type: ignore[no-untyped-def]
    with caplog.at_level(logging.INFO, logger="atdn.request"):
        given = client.get("/v1/maps/12345", headers={"X-Request-ID": "vehicle-7.batch-3"})
        made = client.get("/health")
        hostile = client.get("/health", headers={"X-Request-ID": "no spaces\\nor newlines"})
    assert given.headers["x-request-id"] == "vehicle-7.batch-3" and given.status_code == 404
    assert len(made.headers["x-request-id"]) == 32
    assert hostile.headers["x-request-id"] != "no spaces\\nor newlines"
    lines = [json.loads(JsonFormatter().format(r)) for r in caplog.records if r.name == "atdn.request"]
    mine = next(line for line in lines if line["request_id"] == "vehicle-7.batch-3")
    assert mine["route"] == "/v1/maps/{map_id}" and mine["status"] == 404 and mine["method"] == "GET"
    assert mine["level"] == "info" and mine["ms"] >= 0
    assert len([line for line in lines if line["path"] == "/health"]) == 2


def test_metrics_need_an_admin_key_when_keys_are_on(make_client) -> None:  # type: ignore[no-untyped-def]
    client = make_client(auth=True)
    services = client.app.state.services
    admin = access.create_key(services.sessions, role="admin").key
    h = {"Authorization": f"Bearer {admin}"}
    m = client.post("/v1/maps", json={"name": "watched"}, headers=h).json()
    vehicle = access.create_key(services.sessions, role="vehicle", map_ids=[m["id"]]).key
    assert client.get("/metrics").status_code == 401
    assert client.get("/metrics", headers={"Authorization": f"Bearer {vehicle}"}).status_code == 403
    assert client.get("/metrics", headers=h).status_code == 200
