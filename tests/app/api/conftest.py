"""The real app (migrations, weights, FAISS) on SQLite and on Postgres, with a rendered drive.

``client`` is an in-process TestClient (the lifespan runs: migrations, models, indexes).
The pipeline, which holds the loaded networks, is shared by every test of a run.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.services.container import build_pipeline
from app.services.pipeline import Pipeline
from tests.utils.drives import tiny_drive
from tests.utils.service import Drive, service_settings


@pytest.fixture(scope="session")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Drive:
    """32 frames of a procedural street at the network resolution (416x128)."""
    root = tmp_path_factory.mktemp("drive")
    tiny_drive(root, "00", seed=7, frames=32, width=416, height=128)
    return Drive.open(root, "00")


@pytest.fixture(scope="session")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    pipe = build_pipeline(service_settings(tmp_path_factory.mktemp("pipeline"), "sqlite://"))
    pipe.load()
    return pipe


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    return tmp_path / "data"


@pytest.fixture
def make_client(migrated_url: str, data_dir: Path, pipeline: Pipeline) -> Iterator[object]:
    """Build (and start) a TestClient on this test's database; more than one may share it."""
    clients: list[TestClient] = []

    def make(**overrides: object) -> TestClient:
        app = create_app(service_settings(data_dir, migrated_url, **overrides), pipeline=pipeline)
        c = TestClient(app)
        c.__enter__()
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> TestClient:  # type: ignore[no-untyped-def]
    return make_client()


@pytest.fixture
def session_id(client: TestClient, drive: Drive) -> int:
    m = client.post("/v1/maps", json={"name": "street"}).json()
    s = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "car-1", "camera": drive.camera})
    assert s.status_code == 201, s.text
    return int(s.json()["id"])
