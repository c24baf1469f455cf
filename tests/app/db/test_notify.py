"""LISTEN/NOTIFY on the real Postgres: a map change is heard at its commit, never before, never after a rollback."""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Iterator

import psycopg
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.notify import MapChangeListener, announce_map_change
from tests.app.conftest import POSTGRES
from tests.utils.db import make_frames, make_map

pytestmark = pytest.mark.parametrize("backend", [POSTGRES], indirect=True)  # SQLite has no NOTIFY


@pytest.fixture
def listener(migrated_url: str) -> Iterator[MapChangeListener]:
    wake_r, wake_w = os.pipe()
    conn = MapChangeListener.connect(migrated_url, application_name="atdn-test-listener", wake_fd=wake_r)
    try:
        yield conn
    finally:
        conn.close()
        os.close(wake_r)
        os.close(wake_w)


def _append(db: Session, session_id: int) -> None:
    begin_write(db)
    start = repo.get_session(db, session_id=session_id).next_index
    repo.append_frames(db, session_id=session_id, frames=make_frames(start=start, count=3), tail_image=b"t")


def test_an_ingest_is_heard_at_its_commit_and_not_before(
    listener: MapChangeListener, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, sid = empty_session
    with session_factory() as db:
        _append(db, sid)
        assert listener.wait(0.3) == set()  # queued in the writer's transaction, not sent
        db.commit()
    assert listener.wait(5.0) == {map_id}
    assert listener.wait(0.2) == set()  # once per transaction


def test_a_rolled_back_ingest_is_never_heard(
    listener: MapChangeListener, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    _, sid = empty_session
    with session_factory() as db:
        _append(db, sid)
        db.rollback()
    assert listener.wait(0.5) == set()


def test_every_write_that_moves_a_map_is_heard(
    listener: MapChangeListener, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, _ = empty_session
    with session_factory() as db:
        other = make_map(db)
        db.commit()
        writes: list[tuple[Callable[[], object], int]] = [
            (lambda: repo.bump_revision(db, map_id=map_id), map_id),  # the worker's optimisation
            (lambda: repo.move_map_contents(db, source_id=other.id, target_id=map_id), map_id),  # a merge
            (lambda: repo.delete_map(db, map_id=other.id), other.id),
        ]
        for write, expected in writes:
            write()
            db.commit()
            assert listener.wait(5.0) == {expected}


def test_a_batch_without_keyframes_is_not_announced(
    listener: MapChangeListener, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    _, sid = empty_session
    with session_factory() as db:
        begin_write(db)
        frames = [dataclasses.replace(f, keyframe=None) for f in make_frames(start=0, count=2)]
        repo.append_frames(db, session_id=sid, frames=frames, tail_image=b"t")
        db.commit()
    assert listener.wait(0.5) == set()


def test_a_notification_ends_a_wait_at_once_and_a_lost_connection_raises(
    listener: MapChangeListener, session_factory: sessionmaker[Session], empty_session: tuple[int, int]
) -> None:
    map_id, _ = empty_session
    with session_factory() as db:
        announce_map_change(db, map_id=map_id)
        db.commit()
    t0 = time.monotonic()
    assert listener.wait(30.0) == {map_id}
    assert time.monotonic() - t0 < 1.0
    with session_factory() as db:
        killed = db.scalars(
            sa.text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE application_name = :name"),
            {"name": "atdn-test-listener"},
        ).all()
    assert killed == [True]
    with pytest.raises(psycopg.OperationalError):
        listener.wait(5.0)
