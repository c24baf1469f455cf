"""Relocalization racing ingest on one map: a keyframe committed between the query's pose
snapshot and its FAISS search must not fail the query (it was a 422 or a 500)."""

from __future__ import annotations

from fastapi.testclient import TestClient

from app.services.relocalize import KeyframePoseCache, RelocHeads, relocalize
from tests.utils.service import Drive, frames_form


class _Stale(KeyframePoseCache):
    """A pose cache frozen at the moment before the second batch committed."""

    def __init__(self, snapshot) -> None:  # type: ignore[no-untyped-def]
        super().__init__()
        self.snapshot = snapshot

    def get(self, services, map_id, revision):  # type: ignore[no-untyped-def,override]
        return self.snapshot


def test_a_keyframe_committed_after_the_pose_snapshot_is_left_out(client: TestClient, drive: Drive, tmp_path) -> None:  # type: ignore[no-untyped-def]
    services = client.app.state.services  # type: ignore[attr-defined]
    m = client.post("/v1/maps", json={"name": "race"}).json()
    sid = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": drive.camera}).json()["id"]
    files, data = frames_form(drive, 0, 12)
    assert client.post(f"/v1/sessions/{sid}/frames", files=files, data=data).status_code == 200
    snapshot = KeyframePoseCache().get(services, m["id"], 0)
    files, data = frames_form(drive, 12, 32)
    later = client.post(f"/v1/sessions/{sid}/frames", files=files, data=data).json()
    new_ids = {f["keyframe_id"] for f in later["frames"] if f["keyframe_id"] is not None}
    assert new_ids and not new_ids & set(snapshot.ids.tolist())
    # a query at the end of the drive: its nearest keyframes are the ones the snapshot lacks
    body, _ = relocalize(
        services, map_id=m["id"], image=drive.pngs[30], pose_cache=_Stale(snapshot), heads=RelocHeads(tmp_path)
    )
    assert body["keyframe_id"] in set(snapshot.ids.tolist())
    assert all(c["keyframe_id"] in set(snapshot.ids.tolist()) for c in body["candidates"])
