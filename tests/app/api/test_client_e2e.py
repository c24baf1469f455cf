"""The vehicle client against the real service: in-process (ASGITransport) and over loopback TCP."""

import asyncio

import httpx
import numpy as np
import pytest

from app.main import create_app
from clients import AsyncMapClient, Camera, ConflictError, FrameMeta, MapClient, NotFoundError, pose_matrix
from models.data.kitti import KittiSequence
from tests.utils.service import Drive, loopback_server, service_settings


def _camera(drive: Drive) -> Camera:
    return Camera(**drive.camera)  # type: ignore[arg-type]


def test_async_client_in_process(make_client, drive: Drive) -> None:
    app = make_client().app  # a started app: its lifespan ran

    async def scenario() -> None:
        transport = httpx.ASGITransport(app=app)
        async with AsyncMapClient(base_url="http://atdn.test", transport=transport, backoff_s=0.01) as client:
            health = await client.health()
            assert health.status == "ok"
            m = await client.create_map("async map")
            s = await client.create_session(m.id, vehicle_id="bot", camera=_camera(drive))
            paths = list(KittiSequence.open(drive.root, drive.sequence).image_paths)
            summary = await client.upload_sequence(s, paths[:20], batch_size=8, progress=False)
            assert summary.frames_sent == 20
            assert summary.batches == 3
            # a second run resumes at next_index and sends nothing twice
            again = await client.upload_sequence(s, paths[:20], batch_size=8, progress=False)
            assert again.frames_sent == 0
            assert (await client.get_session(s.id)).next_index == 20
            turned = Camera(**drive.camera, mount_yaw_deg=4.0, mount_pitch_deg=-3.0)  # type: ignore[arg-type]
            other = await client.create_session(m.id, vehicle_id="bot-2", camera=turned)
            assert other.camera == turned  # the turn is kept and read back
            listed = await client.list_sessions(m.id, page_size=1)  # two pages
            assert [x.id for x in listed] == [s.id, other.id] and listed[0].frame_count == 20
            assert listed[1].camera.mount_yaw_deg == 4.0 and listed[0].camera.mount_yaw_deg is None
            # 20 frames are fewer pairs than the service's default needs to tell an undeclared turn
            assert (listed[1].mount_source, listed[0].mount_source) == ("declared", None)
            turned_answer = await client.relocalize(m.id, paths[13], camera=turned)
            assert turned_answer.keyframe_id is not None
            ans = await client.relocalize(m.id, paths[13])
            assert ans.keyframe_id is not None
            with pytest.raises(NotFoundError):
                await client.get_map(10**9)

    asyncio.run(scenario())


def test_sync_client_over_a_real_uvicorn(migrated_url: str, data_dir, pipeline, drive: Drive, tmp_path) -> None:
    app = create_app(service_settings(data_dir, migrated_url), pipeline=pipeline)
    with loopback_server(app) as url:
        paths = list(KittiSequence.open(drive.root, drive.sequence).image_paths)
        with MapClient(base_url=url, timeout=60, backoff_s=0.01) as client:
            m = client.create_map("tcp map")
            s = client.create_session(m.id, vehicle_id="car", camera=_camera(drive))
            summary = client.upload_sequence(s, paths, batch_size=16, timestamps=list(drive.times), progress=False)
            assert summary.frames_sent == len(paths)
            traj = client.trajectory(s.id, "json")
            assert len(traj) == len(paths)
            np.testing.assert_allclose(pose_matrix(traj[0].pose), np.eye(4)[:3], atol=1e-9)
            assert [x.id for x in client.list_sessions(m.id)] == [s.id]
            keyframes = list(client.iter_keyframes(m.id, page_size=5))
            assert len(keyframes) == client.get_map(m.id).keyframe_count == summary.keyframes_added
            assert client.keyframe_image(keyframes[0].id)[:3] == b"\xff\xd8\xff"
            bundle = client.export_map(m.id, "bundle", dest=tmp_path / "m.zip")
            copy = client.import_map(bundle, name="tcp copy")
            assert copy.keyframe_count == len(keyframes)
            a = client.relocalize(m.id, paths[21])
            b = client.relocalize(copy.id, paths[21])
            np.testing.assert_allclose(b.pose, a.pose, atol=1e-5)
            with pytest.raises(ConflictError, match="expects frame index 32"):
                client.upload_frames(s.id, [drive.pngs[0]], [FrameMeta(index=0, timestamp=0.0)])
