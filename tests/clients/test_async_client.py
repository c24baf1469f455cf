"""The async client used natively (``async with``, ``async for``) over ASGITransport."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from clients import AsyncMapClient, Camera, NotFoundError
from tests.clients.conftest import FAST
from tests.clients.transports import DropAnswers, is_ingest

REPO_ROOT = Path(__file__).resolve().parents[2]
CAMERA = Camera(fx=500.0, fy=500.0, cx=16.0, cy=12.0, width=32, height=24)


@pytest.mark.anyio
async def test_async_context_manager_and_iteration(app, state, make_pngs):
    transport = DropAnswers(httpx.ASGITransport(app=app), select=is_ingest, nth={1})
    async with AsyncMapClient(base_url="http://fake", transport=transport, **FAST) as client:
        m = await client.create_map("m")
        session = await client.create_session(m.id, vehicle_id="v", camera=CAMERA)
        summary = await client.upload_sequence(session, make_pngs(7), batch_size=3, progress=False)
        keyframes = [k.frame_index async for k in client.iter_keyframes(m.id, page_size=2)]
        with pytest.raises(NotFoundError):
            await client.get_map(m.id + 100)
    assert [f["index"] for f in state.frames[session.id]] == list(range(7))
    assert summary.retries == 1 and len(summary.results) == 7
    assert keyframes == [0, 3, 6]
    assert client._http.is_closed


def test_clients_import_nothing_of_models_or_app():
    code = (
        "import sys, clients, clients.cli, clients.kitti\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('models', 'app', 'torch', 'cv2', 'numpy'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT)
