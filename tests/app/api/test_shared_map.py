"""The shared map through the API: two vehicles aligned into one frame, an island left apart,
merge, and a worker that dies mid-job. Real renders, real weights, SQLite and Postgres."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.db import repositories as repo
from app.main import create_app
from app.services import mapbuilder
from app.services.mapbuilder import MapBuilder
from models.data.synth.generate import generate_sequence
from models.geometry import umeyama_alignment
from tests.utils.service import Drive, frames_form, loopback_server, service_settings, street_twice, weights_dir

FRAMES = 110
A_FRAMES = (0, 70)  # vehicle A
B_FRAMES = (35, 110)  # vehicle B starts where A is midway, in its own frame, on another pass


@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> tuple[Drive, Drive]:
    """One procedural street rendered twice: the same world, other exposure and noise."""
    return street_twice(tmp_path_factory.mktemp("street"), frames=FRAMES, seed=31)


@pytest.fixture(scope="module")
def island(tmp_path_factory: pytest.TempPathFactory) -> Drive:
    """A street of another world: it never meets the first."""
    root = tmp_path_factory.mktemp("island")
    generate_sequence(root, "00", frames=60, width=416, height=128, seed=77, photometric=True, progress=False)
    return Drive.open(root, "00")


def _upload(client: TestClient, map_id: int, drive: Drive, frames: tuple[int, int], vehicle: str) -> int:
    s = client.post(f"/v1/maps/{map_id}/sessions", json={"vehicle_id": vehicle, "camera": drive.camera})
    assert s.status_code == 201, s.text
    sid = int(s.json()["id"])
    first, stop = frames
    for start in range(first, stop, 32):
        files, data = frames_form(drive, start, min(stop, start + 32))
        body = json.loads(data["meta"])
        for f in body["frames"]:
            f["index"] -= first  # a session's frames count from 0 wherever the drive starts
        r = client.post(f"/v1/sessions/{sid}/frames", files=files, data={"meta": json.dumps(body)})
        assert r.status_code == 200, r.text
    return sid


def test_two_overlapping_vehicles_end_up_in_one_frame(make_client, street, island) -> None:  # type: ignore[no-untyped-def]
    client = make_client()
    services = client.app.state.services
    a_drive, b_drive = street
    m = client.post("/v1/maps", json={"name": "shared"}).json()
    a = _upload(client, m["id"], a_drive, A_FRAMES, "A")
    b = _upload(client, m["id"], b_drive, B_FRAMES, "B")
    c = _upload(client, m["id"], island, (0, 60), "C")
    assert client.get(f"/v1/sessions/{a}").json()["aligned"] is True  # the first drive is the map frame
    assert client.get(f"/v1/sessions/{b}").json()["aligned"] is False
    truth = {a: (a_drive, A_FRAMES[0]), b: (b_drive, B_FRAMES[0]), c: (island, 0)}
    ate_before = _map_ate_sessions(services, m["id"], truth, {a, b})

    reports = MapBuilder(services).run_until_idle()
    assert sum(r.loops_accepted for r in reports) >= 3 and any(r.optimised for r in reports)

    got = client.get(f"/v1/maps/{m['id']}").json()
    assert got["revision"] >= 1 and got["optimised_at"] is not None
    assert got["loop_edges"] >= 3 and got["worker_lag_keyframes"] == 0
    assert got["components"] == 2  # A+B, and the island
    assert client.get(f"/v1/sessions/{b}").json()["aligned"] is True
    assert client.get(f"/v1/sessions/{c}").json()["aligned"] is False
    for fmt in ("json", "kitti", "tum", "colmap", "bundle"):  # an optimised map exports in every format
        assert client.get(f"/v1/maps/{m['id']}/export", params={"format": fmt}).status_code == 200, fmt
    exported = client.get(f"/v1/maps/{m['id']}/export", params={"format": "json"}).json()
    stamp = datetime.fromisoformat(exported["map"]["optimised_at"])
    assert stamp == datetime.fromisoformat(got["optimised_at"])
    ate_after = _map_ate_sessions(services, m["id"], truth, {a, b})
    assert ate_before > 10.0, ate_before  # B started in its own frame, tens of metres off
    assert ate_after < 1.5, (ate_before, ate_after)

    # every pose the API returns for B is in the map frame: trajectory, keyframes, relocalization
    traj = client.get(f"/v1/sessions/{b}/trajectory?format=json").json()
    assert traj["aligned"] is True and traj["revision"] == got["revision"]
    est = np.array([np.reshape(f["pose"], (3, 4))[:, 3] for f in traj["frames"]])
    gt_b = b_drive.poses[B_FRAMES[0] : B_FRAMES[1], :3, 3]
    traj_a = client.get(f"/v1/sessions/{a}/trajectory?format=json").json()
    est_a = np.array([np.reshape(f["pose"], (3, 4))[:, 3] for f in traj_a["frames"]])
    R, t, _ = umeyama_alignment(est_a, a_drive.poses[A_FRAMES[0] : A_FRAMES[1], :3, 3], with_scale=False)
    err_b = np.linalg.norm(est @ R.T + t - gt_b, axis=1)  # B judged in A's alignment: one frame
    assert np.median(err_b) < 1.5, np.median(err_b)
    kitti = client.get(f"/v1/sessions/{b}/trajectory?format=kitti").text.strip().splitlines()
    np.testing.assert_allclose(np.array(kitti[-1].split(), float), traj["frames"][-1]["pose"], atol=1e-6)

    query = b_drive.pngs[B_FRAMES[1] - 3]
    r = client.post(f"/v1/maps/{m['id']}/relocalize", files={"image": ("q.png", query, "image/png")}).json()
    assert r["aligned"] is True and r["session_id"] in (a, b)
    pos = np.reshape(r["pose"], (3, 4))[:, 3] @ R.T + t
    assert np.linalg.norm(pos - b_drive.poses[B_FRAMES[1] - 3, :3, 3]) < 2.0
    q_island = island.pngs[30]
    r = client.post(f"/v1/maps/{m['id']}/relocalize", files={"image": ("q.png", q_island, "image/png")}).json()
    assert r["session_id"] == c and r["aligned"] is False

    graph = client.get(f"/v1/maps/{m['id']}/graph").json()
    assert graph["components"][0] == sorted([a, b]) and graph["components"][1] == [c]
    kinds = {e["kind"] for e in graph["edges"]}
    assert {"odometry", "inter_session"} <= kinds
    assert len(graph["nodes"]) == client.get(f"/v1/maps/{m['id']}").json()["keyframe_count"]
    # the raw VO poses are kept beside the optimised ones
    kf = client.get(f"/v1/maps/{m['id']}/keyframes?limit=1000").json()["data"]
    moved = [k for k in kf if k["session_id"] == b and not np.allclose(k["pose"], k["pose_session"])]
    assert moved


def _street_again(root: Path, photo_seed: int, **options: Any) -> Drive:
    """The street of ``street`` (its world, its frames) driven once more with its own exposure
    and noise and the given ``generate_sequence`` options: another camera, another light."""
    generate_sequence(
        root,
        "00",
        frames=FRAMES,
        width=416,
        height=128,
        seed=31,
        photometric=True,
        photo_seed=photo_seed,
        progress=False,
        **options,
    )
    return Drive.open(root, "00")


@pytest.fixture(scope="module")
def narrow_street(tmp_path_factory: pytest.TempPathFactory) -> Drive:
    """The street of ``street`` driven once more by a van: a 60-degree lens 2.3 m up, turned a
    little, with its own exposure and noise."""
    return _street_again(
        tmp_path_factory.mktemp("narrow"),
        photo_seed=55,
        camera_yaw_deg=2.0,
        camera_pitch_deg=-1.0,
        mount_height_m=2.3,
        fov_deg=60.0,
    )


def test_a_second_vehicle_with_a_narrow_lens_on_a_higher_mount_is_aligned(  # type: ignore[no-untyped-def]
    make_client, street, narrow_street
) -> None:
    """Another vehicle's camera differs in every respect. Its VO must take its speeds from the
    road (the net, trained on KITTI's camera, reads them 40 % short here), and the pair's
    geometry must be measured in the view both cameras see (DIS does not follow a zoom of 1.35)."""
    client = make_client()
    services = client.app.state.services
    a_drive, _ = street
    m = client.post("/v1/maps", json={"name": "two-cameras"}).json()
    a = _upload(client, m["id"], a_drive, A_FRAMES, "A")
    s = client.post(
        f"/v1/maps/{m['id']}/sessions",
        json={"vehicle_id": "van", "camera": {**narrow_street.camera, "mount_height_m": 2.3}},
    )
    assert s.status_code == 201, s.text
    b = int(s.json()["id"])
    for start in range(B_FRAMES[0], B_FRAMES[1], 32):
        files, data = frames_form(narrow_street, start, min(B_FRAMES[1], start + 32))
        body = json.loads(data["meta"])
        for f in body["frames"]:
            f["index"] -= B_FRAMES[0]
        assert client.post(f"/v1/sessions/{b}/frames", files=files, data={"meta": json.dumps(body)}).status_code == 200
    # the van's own trajectory has the right length before any alignment
    traj = client.get(f"/v1/sessions/{b}/trajectory?format=json").json()
    est = np.array([np.reshape(f["pose"], (3, 4))[:, 3] for f in traj["frames"]])
    gt = narrow_street.poses[B_FRAMES[0] : B_FRAMES[1], :3, 3]
    length = np.linalg.norm(np.diff(est, axis=0), axis=1).sum() / np.linalg.norm(np.diff(gt, axis=0), axis=1).sum()
    assert abs(length - 1.0) < 0.1, length

    MapBuilder(services).run_until_idle()
    assert client.get(f"/v1/sessions/{b}").json()["aligned"] is True
    graph = client.get(f"/v1/maps/{m['id']}/graph").json()
    assert any(e["kind"] == "inter_session" and e["status"] == "accepted" for e in graph["edges"])
    truth = {a: (a_drive, A_FRAMES[0]), b: (narrow_street, B_FRAMES[0])}
    assert _map_ate_sessions(services, m["id"], truth, {a, b}) < 1.5


@pytest.fixture(scope="module")
def dusk_street(tmp_path_factory: pytest.TempPathFactory) -> Drive:
    """The street of ``street`` driven once more at dusk, with its own exposure and noise."""
    return _street_again(tmp_path_factory.mktemp("dusk"), photo_seed=56, condition="dusk")


def test_a_vehicle_driving_at_dusk_joins_the_day_map(make_client, street, dusk_street) -> None:  # type: ignore[no-untyped-def]
    """Between a day frame and a dusk one the flow closes too few round trips as taken; the
    worker's pairs run again on equalized images (ATDN_LOOP_EQUALIZE), and B joins A's map, and
    a map of the dusk drive merges into one of the day's. Without them neither does."""
    a_drive, _ = street
    for equalize in (True, False):
        client = make_client(loop_equalize=equalize)
        services = client.app.state.services
        m = client.post("/v1/maps", json={"name": f"dusk-{equalize}"}).json()
        a = _upload(client, m["id"], a_drive, A_FRAMES, "A")
        b = _upload(client, m["id"], dusk_street, B_FRAMES, "B")
        day = client.post("/v1/maps", json={"name": f"day-{equalize}"}).json()
        night = client.post("/v1/maps", json={"name": f"night-{equalize}"}).json()
        a2 = _upload(client, day["id"], a_drive, A_FRAMES, "A")
        b2 = _upload(client, night["id"], dusk_street, B_FRAMES, "B")
        MapBuilder(services).run_until_idle()
        aligned = client.get(f"/v1/sessions/{b}").json()["aligned"]
        merged = client.post(f"/v1/maps/{day['id']}/merge", json={"source_map_id": night["id"]})
        if not equalize:
            assert aligned is False
            assert merged.status_code == 409 and merged.json()["code"] == "no_overlap", merged.text
            continue
        assert aligned is True
        truth = {a: (a_drive, A_FRAMES[0]), b: (dusk_street, B_FRAMES[0])}
        assert _map_ate_sessions(services, m["id"], truth, {a, b}) < 1.5
        assert merged.status_code == 200, merged.text
        assert client.get(f"/v1/sessions/{b2}").json()["aligned"] is True
        truth = {a2: (a_drive, A_FRAMES[0]), b2: (dusk_street, B_FRAMES[0])}
        assert _map_ate_sessions(services, day["id"], truth, {a2, b2}) < 1.5


def _map_ate_sessions(services, map_id: int, truth: dict[int, tuple[Drive, int]], only: set[int]) -> float:
    with services.sessions() as db:
        kfs = repo.graph_keyframes(db, map_id=map_id)
    keep = np.isin(kfs.sessions, list(only))
    gt = np.array(
        [
            truth[int(s)][0].poses[truth[int(s)][1] + int(f)][:3, 3]
            for s, f in zip(kfs.sessions[keep], kfs.frame_index[keep], strict=True)
        ]
    )
    est = kfs.poses[keep, :3, 3]
    R, t, _ = umeyama_alignment(est, gt, with_scale=False)
    return float(np.sqrt(np.mean(np.sum((est @ R.T + t - gt) ** 2, axis=1))))


def test_a_worker_giving_way_to_uploads_keeps_its_claim(make_client, street) -> None:  # type: ignore[no-untyped-def]
    """Giving way to an upload stretches a job past its lease: the worker renews it as it goes,
    so a second worker cannot take the map over and void the job."""
    import threading

    lease_s = 1.5  # the heartbeat beats every 0.5 s; the job below lasts several leases on any machine
    client = make_client(worker_lease_s=lease_s)
    services = client.app.state.services
    a_drive, b_drive = street
    m = client.post("/v1/maps", json={"name": "slow"}).json()
    _upload(client, m["id"], a_drive, A_FRAMES, "A")
    b = _upload(client, m["id"], b_drive, B_FRAMES, "B")
    slow, other = MapBuilder(services), MapBuilder(services)
    # waits 15x each verification (at 7x the job took 2.5-3.3 s on a faster machine, 24 December)
    slow.busy_share = 0.0625
    done: list[list[mapbuilder.JobReport]] = []
    taken = []
    with services.activity.upload():  # an upload in flight all along
        job = threading.Thread(target=lambda: done.append(slow.run_until_idle()))
        slow._background = job  # the job's thread plays `atdn serve`'s
        t0 = time.perf_counter()
        job.start()
        while job.is_alive():  # the slow worker claims the map first
            with services.sessions() as db:
                if repo.builder_lag(db, map_id=m["id"]).lease_owner == slow.owner:
                    break
            time.sleep(0.01)
        while job.is_alive():
            if (r := other.run_once()) is not None:
                taken.append(r)
            time.sleep(0.05)
        job.join()
        took = time.perf_counter() - t0
        print(f"the slow job took {took:.1f} s against a lease of {lease_s} s")
    assert not taken, "another worker took the map over while its job was giving way"
    assert took > 2 * lease_s, f"the job ({took:.1f} s) did not outlast its lease twice: nothing was tested"
    assert done and sum(r.loops_accepted for r in done[0]) >= 3
    assert client.get(f"/v1/sessions/{b}").json()["aligned"] is True


def test_merge_joins_two_maps_and_refuses_maps_that_never_meet(make_client, street, island) -> None:  # type: ignore[no-untyped-def]
    client = make_client()
    a_drive, b_drive = street
    m1 = client.post("/v1/maps", json={"name": "one"}).json()
    m2 = client.post("/v1/maps", json={"name": "two"}).json()
    m3 = client.post("/v1/maps", json={"name": "far"}).json()
    a = _upload(client, m1["id"], a_drive, A_FRAMES, "A")
    b = _upload(client, m2["id"], b_drive, B_FRAMES, "B")
    _upload(client, m3["id"], island, (0, 60), "C")
    MapBuilder(client.app.state.services).run_until_idle()

    before = client.get(f"/v1/maps/{m1['id']}").json()
    refused = client.post(f"/v1/maps/{m1['id']}/merge", json={"source_map_id": m3["id"]})
    assert refused.status_code == 409, refused.text
    assert refused.json()["code"] == "no_overlap" and "overlap" in refused.json()["detail"]
    assert client.get(f"/v1/maps/{m3['id']}").status_code == 200  # nothing changed
    assert client.get(f"/v1/maps/{m1['id']}").json()["keyframe_count"] == before["keyframe_count"]

    merged = client.post(f"/v1/maps/{m1['id']}/merge", json={"source_map_id": m2["id"]})
    assert merged.status_code == 200, merged.text
    body = merged.json()
    assert client.get(f"/v1/maps/{m2['id']}").status_code == 404
    assert body["session_count"] == 2 and body["components"] == 1 and body["loop_edges"] >= 3
    assert client.get(f"/v1/sessions/{b}").json()["aligned"] is True
    truth = {a: (a_drive, A_FRAMES[0]), b: (b_drive, B_FRAMES[0])}
    assert _map_ate_sessions(client.app.state.services, m1["id"], truth, {a, b}) < 1.5
    # the merged map answers from its re-built index
    r = client.post(
        f"/v1/maps/{m1['id']}/relocalize", files={"image": ("q.png", b_drive.pngs[100], "image/png")}
    ).json()
    assert r["aligned"] is True
    assert client.post(f"/v1/maps/{m1['id']}/merge", json={"source_map_id": m1["id"]}).status_code == 422


def test_a_downloaded_bundle_merges_into_a_map(make_client, street, island) -> None:  # type: ignore[no-untyped-def]
    client = make_client()
    a_drive, b_drive = street
    m1 = client.post("/v1/maps", json={"name": "mine"}).json()
    m2 = client.post("/v1/maps", json={"name": "theirs"}).json()
    m3 = client.post("/v1/maps", json={"name": "elsewhere"}).json()
    _upload(client, m1["id"], a_drive, A_FRAMES, "A")
    _upload(client, m2["id"], b_drive, B_FRAMES, "B")
    _upload(client, m3["id"], island, (0, 60), "C")
    MapBuilder(client.app.state.services).run_until_idle()
    far = client.get(f"/v1/maps/{m3['id']}/export?format=bundle").content
    theirs = client.get(f"/v1/maps/{m2['id']}/export?format=bundle").content
    maps_before = client.get("/v1/maps").json()["count"]

    refused = client.post(
        "/v1/maps/import", files={"bundle": ("far.zip", far, "application/zip")}, data={"merge_into": str(m1["id"])}
    )
    assert refused.status_code == 409, refused.text
    assert client.get("/v1/maps").json()["count"] == maps_before  # the staged import was removed again

    merged = client.post(
        "/v1/maps/import", files={"bundle": ("b.zip", theirs, "application/zip")}, data={"merge_into": str(m1["id"])}
    )
    assert merged.status_code == 201, merged.text
    body = merged.json()
    assert body["id"] == m1["id"] and body["session_count"] == 2 and body["components"] == 1
    assert client.get("/v1/maps").json()["count"] == maps_before
    missing = client.post(
        "/v1/maps/import", files={"bundle": ("b.zip", theirs, "application/zip")}, data={"merge_into": "999999"}
    )
    assert missing.status_code == 404


def test_a_job_that_dies_mid_optimisation_loses_nothing(make_client, street, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    client = make_client(worker_lease_s=1.0)
    services = client.app.state.services
    a_drive, b_drive = street
    m = client.post("/v1/maps", json={"name": "crash"}).json()
    _upload(client, m["id"], a_drive, A_FRAMES, "A")
    b = _upload(client, m["id"], b_drive, B_FRAMES, "B")

    real = mapbuilder.optimise_pose_graph

    def dies(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt("worker killed mid-optimisation")

    monkeypatch.setattr(mapbuilder, "optimise_pose_graph", dies)
    with pytest.raises(KeyboardInterrupt):
        MapBuilder(services).run_until_idle()
    with services.sessions() as db:
        crashed_edges = repo.graph_edges(db, map_id=m["id"], statuses=["accepted", "outlier"])
        lag = repo.builder_lag(db, map_id=m["id"])
    # the dying job's transaction never committed: no loop edge, no pose, no revision, and its
    # claim was released (earlier jobs, which found nothing to optimise, may have committed)
    got = client.get(f"/v1/maps/{m['id']}").json()
    assert got["revision"] == 0 and client.get(f"/v1/sessions/{b}").json()["aligned"] is False
    assert not [e for e in crashed_edges if e.kind != "odometry"]
    assert lag.lease_owner is None and lag.pending_keyframes > 0

    monkeypatch.setattr(mapbuilder, "optimise_pose_graph", real)
    reports = MapBuilder(services).run_until_idle()
    assert any(r.optimised for r in reports)
    with services.sessions() as db:
        edges = repo.graph_edges(db, map_id=m["id"])
        kfs = repo.graph_keyframes(db, map_id=m["id"])
        lag = repo.builder_lag(db, map_id=m["id"])
    assert lag.pending_keyframes == 0
    keys = [(e.source_id, e.target_id, e.kind) for e in edges]
    assert len(keys) == len(set(keys))  # nothing doubled
    odometry = [e for e in edges if e.kind == "odometry"]
    assert len(odometry) == len(kfs.ids) - 2  # one per consecutive pair of each of the two sessions
    assert client.get(f"/v1/sessions/{b}").json()["aligned"] is True
    # the raw poses are untouched: they are the frames' own VO poses
    traj = client.get(f"/v1/sessions/{b}/trajectory?format=json").json()["frames"]
    assert len(traj) == B_FRAMES[1] - B_FRAMES[0]


def test_a_worker_process_sigkilled_mid_job_resumes_with_nothing_lost(  # type: ignore[no-untyped-def]
    make_client, migrated_url, data_dir, street
) -> None:
    """`atdn worker` in its own process, SIGKILLed while it holds a map's claim, three times."""
    client = make_client()
    services = client.app.state.services
    a_drive, b_drive = street
    m = client.post("/v1/maps", json={"name": "killed"}).json()
    a = _upload(client, m["id"], a_drive, A_FRAMES, "A")
    b = _upload(client, m["id"], b_drive, B_FRAMES, "B")
    env = {
        **os.environ,
        "ATDN_DATABASE_URL": migrated_url,
        "ATDN_DATA_DIR": str(data_dir),
        "ATDN_VO_WEIGHTS": str(weights_dir() / "vo.pt"),
        "ATDN_MAPPER_WEIGHTS": str(weights_dir() / "mapper.pt"),
        "ATDN_WORKER_LEASE_S": "1",
        "ATDN_WORKER_BATCH_KEYFRAMES": "12",  # many small jobs: kills land mid-job and between
        "ATDN_MIGRATE_ON_START": "false",
    }
    rng = np.random.default_rng(3)
    kills = 0
    for _ in range(3):
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "worker"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and proc.poll() is None:
                with services.sessions() as db:
                    if repo.builder_lag(db, map_id=m["id"]).lease_owner is not None:
                        break
                time.sleep(0.02)
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            time.sleep(float(rng.uniform(0.0, 0.3)))  # somewhere inside the job
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            kills += 1
    with services.sessions() as db:
        mid = repo.builder_lag(db, map_id=m["id"])
    assert kills == 3 and mid.pending_keyframes > 0  # work was left, and a dead worker's lease with it
    time.sleep(1.2)  # the lease runs out
    done = subprocess.run(
        [sys.executable, "-m", "app.cli", "worker", "--once"], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    with services.sessions() as db:
        edges = repo.graph_edges(db, map_id=m["id"])
        kfs = repo.graph_keyframes(db, map_id=m["id"])
        lag = repo.builder_lag(db, map_id=m["id"])
    assert lag.pending_keyframes == 0 and lag.lease_owner is None
    keys = [(e.source_id, e.target_id, e.kind) for e in edges]
    assert len(keys) == len(set(keys))  # nothing doubled
    assert len([e for e in edges if e.kind == "odometry"]) == len(kfs.ids) - 2  # nothing lost
    assert client.get(f"/v1/sessions/{b}").json()["aligned"] is True
    truth = {a: (a_drive, A_FRAMES[0]), b: (b_drive, B_FRAMES[0])}
    assert _map_ate_sessions(services, m["id"], truth, {a, b}) < 1.5


def test_the_service_aligns_a_second_vehicle_by_itself(migrated_url, data_dir, pipeline, street) -> None:  # type: ignore[no-untyped-def]
    """With the in-process worker on (the default of `atdn serve`), through a real uvicorn: its
    lifespan is the only one, so the worker that aligns B is the served process's own."""
    app = create_app(service_settings(data_dir, migrated_url, worker=True, worker_poll_s=0.2), pipeline=pipeline)
    a_drive, b_drive = street
    with loopback_server(app) as url, httpx.Client(base_url=url, timeout=60) as http:
        m = http.post("/v1/maps", json={"name": "live"}).json()
        _upload(http, m["id"], a_drive, A_FRAMES, "A")  # type: ignore[arg-type]
        b = _upload(http, m["id"], b_drive, B_FRAMES, "B")  # type: ignore[arg-type]
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not http.get(f"/v1/sessions/{b}").json()["aligned"]:
            time.sleep(0.2)
        assert http.get(f"/v1/sessions/{b}").json()["aligned"] is True
        got = http.get(f"/v1/maps/{m['id']}").json()
        assert got["components"] == 1 and got["revision"] >= 1
