"""ReplicaSync against the real databases: what another process commits reaches this one's caches.

"This process" is ``services``, on an engine of its own; "another process" writes through the
test's ``session_factory`` (tests.utils.db.ingest and the repositories, as ingest and the
worker write), whose connections are not this process's. tests/app/api/test_replicas.py runs
two real servers.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from app.core.config import Settings
from app.db import repositories as repo
from app.db.engine import begin_write, make_engine
from app.db.engine import session_factory as make_session_factory
from app.index import IndexManager, IndexParams
from app.services.container import Services
from app.services.relocalize import KeyframePoseCache
from app.services.replicas import ReplicaSync
from tests.app.conftest import POSTGRES
from tests.utils.db import ingest, make_map, make_session

PROMPTLY_S = 5.0  # NOTIFY's deadline; the poll is set to 60 s wherever NOTIFY is what is tested
NewSync = Callable[..., ReplicaSync]
postgres_only = pytest.mark.parametrize("backend", [POSTGRES], indirect=True)


@pytest.fixture
def services(tmp_path: Path, migrated_url: str) -> Iterator[Services]:
    """This process's services, less the vision pipeline (ReplicaSync never touches it)."""
    settings = Settings.explicit(data_dir=tmp_path / "data", database_url=migrated_url)
    engine = make_engine(migrated_url)
    sessions = make_session_factory(engine)
    index = IndexManager(index_dir=settings.index_dir, session_factory=sessions, params=IndexParams())
    yield Services(settings=settings, engine=engine, sessions=sessions, index=index, pipeline=None)  # type: ignore[arg-type]
    engine.dispose()


@pytest.fixture
def new_sync(services: Services) -> Iterator[NewSync]:
    """Start a ReplicaSync with these settings on top (stopped at the end of the test)."""
    started: list[ReplicaSync] = []

    def make(pose_cache: KeyframePoseCache | None = None, **settings: object) -> ReplicaSync:
        values = {"replica_poll_s": 60.0, **settings}
        mine = Services(**{**services.__dict__, "settings": services.settings.model_copy(update=values)})
        sync = ReplicaSync(mine, pose_cache=pose_cache, backoff_s=(1.0, 1.0))
        sync.start()
        started.append(sync)
        return sync

    yield make
    for sync in started:
        sync.stop()


def _until(condition: Callable[[], bool], within_s: float = PROMPTLY_S) -> None:
    """Wait for ``condition()``; fail past ``within_s``."""
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < within_s, f"not within {within_s} s"
        time.sleep(0.01)


def _db_ids(factory: sessionmaker[Session], map_id: int) -> list[int]:
    with factory() as db:
        return repo.keyframes_after(db, map_id=map_id, after_id=0, limit=10**6).ids.tolist()


def _ntotal(services: Services, map_id: int) -> int:
    return services.index.sizes().get(map_id, -1)


def _terminate(services: Services, application_name: str) -> list[bool]:
    with services.sessions() as db:
        return list(
            db.scalars(
                sa.text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE application_name = :name"),
                {"name": application_name},
            )
        )


@postgres_only
def test_a_keyframe_committed_elsewhere_reaches_the_index_through_notify(
    services: Services, new_sync: NewSync, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=4)
    sync = new_sync()
    _until(lambda: sync.connections == 1)
    assert services.index.index(map_id).ntotal == 4  # type: ignore[union-attr]
    ingest(session_factory, session_id=sid, count=5, seed=1)
    _until(lambda: _ntotal(services, map_id) == 9)  # the poll is 60 s away
    assert services.index.index(map_id).ids().tolist() == _db_ids(session_factory, map_id)  # type: ignore[union-attr]


@postgres_only
def test_what_this_process_commits_itself_is_passed_over(
    services: Services, new_sync: NewSync, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    """Its own ingest adds to its index after the commit (app/services/ingest.py): a catch-up
    on hearing of it would only hold that ingest up on the map's lock."""
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=2)
    sync = new_sync()
    _until(lambda: sync.connections == 1)
    services.index.index(map_id)
    ingest(services.sessions, session_id=sid, count=3, seed=1)  # this process's own commit
    time.sleep(0.5)
    assert _ntotal(services, map_id) == 2
    ingest(session_factory, session_id=sid, count=1, seed=2)  # another's: everything past the mark
    _until(lambda: _ntotal(services, map_id) == 6)


def test_the_poll_alone_catches_up(
    services: Services, new_sync: NewSync, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    """SQLite (no NOTIFY), and Postgres with the listener off: the poll is what is left."""
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=3)
    sync = new_sync(replica_listen=False, replica_poll_s=0.2)
    assert services.index.index(map_id).ntotal == 3  # type: ignore[union-attr]
    ingest(session_factory, session_id=sid, count=2, seed=1)
    _until(lambda: _ntotal(services, map_id) == 5)
    assert sync.connections == 0


@postgres_only
def test_the_listener_reconnects_and_catches_up_what_it_missed(
    services: Services, new_sync: NewSync, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=3)
    sync = new_sync()  # reconnects 1 s after a loss: the ingest below is never notified to it
    _until(lambda: sync.connections == 1)
    services.index.index(map_id)
    assert _terminate(services, sync.application_name) == [True]
    ingest(session_factory, session_id=sid, count=4, seed=1)
    _until(lambda: _ntotal(services, map_id) == 7)
    assert sync.connections == 2  # caught up on reconnecting, long before the 60 s poll
    ingest(session_factory, session_id=sid, count=2, seed=2)  # and it listens again
    _until(lambda: _ntotal(services, map_id) == 9)


@pytest.mark.parametrize("listen", [True, False], ids=["notify", "poll"])
def test_a_map_deleted_elsewhere_is_dropped_here(
    services: Services,
    new_sync: NewSync,
    session_factory: sessionmaker[Session],
    empty_session: tuple[int, int],
    backend: str,
    listen: bool,
) -> None:
    if listen and backend != POSTGRES:
        pytest.skip("SQLite has no NOTIFY: the poll alone runs there")
    map_id, sid = empty_session
    ingest(session_factory, session_id=sid, count=3)
    poses = KeyframePoseCache()
    new_sync(pose_cache=poses, replica_listen=listen, replica_poll_s=60.0 if listen else 0.2)
    services.index.index(map_id)
    poses.get(services, map_id, 0)
    path = services.index.save(map_id)
    assert path is not None and path.exists()
    with session_factory() as db:
        begin_write(db)
        repo.delete_map(db, map_id=map_id)
        db.commit()
    _until(lambda: map_id not in services.index.sizes() and map_id not in poses.revisions())
    assert not path.exists()


@postgres_only
def test_an_optimisation_elsewhere_reloads_the_cached_poses(
    services: Services, new_sync: NewSync, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    ids = [kf.id for kf in ingest(session_factory, session_id=sid, count=4).keyframes]
    poses = KeyframePoseCache()
    sync = new_sync(pose_cache=poses)
    _until(lambda: sync.connections == 1)
    before = poses.get(services, map_id, 0).poses.copy()
    shift = np.eye(4)
    shift[:3, 3] = [10.0, 0.0, -5.0]
    with session_factory() as db:  # the worker's write: optimised poses, then the revision
        begin_write(db)
        repo.set_keyframe_poses(db, poses={k: shift @ p for k, p in zip(ids, before, strict=True)})
        repo.bump_revision(db, map_id=map_id)
        db.commit()
    _until(lambda: poses.revisions() == {map_id: 1})
    cached = poses.get(services, map_id, 1)  # already at this revision: no reload here
    np.testing.assert_allclose(cached.poses[:, :3, 3], before[:, :3, 3] + [10.0, 0.0, -5.0], atol=1e-6)


@postgres_only
def test_keyframes_merged_in_below_the_mark_rebuild_the_index(
    services: Services, new_sync: NewSync, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    """A merge keeps the moved keyframes' ids, so they land below this replica's high-water mark."""
    map_id, sid = empty_session
    with session_factory() as db:
        other = make_map(db)
        other_sid = make_session(db, map_id=other.id).id
        db.commit()
    ingest(session_factory, session_id=sid, count=2)
    ingest(session_factory, session_id=other_sid, count=3, seed=1)  # ids between this map's
    ingest(session_factory, session_id=sid, count=2, seed=2)
    sync = new_sync()
    _until(lambda: sync.connections == 1)
    assert services.index.index(map_id).ntotal == 4  # type: ignore[union-attr]
    ingest(session_factory, session_id=sid, count=1, seed=3)  # heard, and caught up by id
    _until(lambda: _ntotal(services, map_id) == 5)
    with session_factory() as db:  # as merge_maps commits, then the worker's optimisation of the target
        begin_write(db)
        repo.move_map_contents(db, source_id=other.id, target_id=map_id)
        repo.delete_map(db, map_id=other.id)
        db.commit()
        begin_write(db)
        repo.bump_revision(db, map_id=map_id)
        db.commit()
    # a catch-up by id never adds ids below the mark: only a rebuild explains these
    _until(lambda: _ntotal(services, map_id) == 8)
    assert services.index.index(map_id).ids().tolist() == _db_ids(session_factory, map_id)  # type: ignore[union-attr]


def test_stop_is_prompt(new_sync: NewSync) -> None:
    sync = new_sync(replica_poll_s=0.2)
    time.sleep(0.3)
    t0 = time.monotonic()
    sync.stop()
    assert time.monotonic() - t0 < 1.0


@postgres_only
def test_stop_is_prompt_while_the_database_is_unreachable(new_sync: NewSync) -> None:
    away = new_sync(database_url="postgresql+psycopg://postgres@127.0.0.1:1/none")
    time.sleep(0.5)  # connecting fails, and is retried with backoff
    t0 = time.monotonic()
    away.stop()
    assert time.monotonic() - t0 < 1.0 and away.connections == 0
