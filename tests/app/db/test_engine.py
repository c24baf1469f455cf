from __future__ import annotations

import uuid
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy import Engine
from sqlalchemy.exc import OperationalError

from app.core.config import Settings
from app.db import migrate
from app.db.engine import begin_write, engine_from_settings, make_engine, session_factory


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path / 'nested' / 'dir' / 'atdn.sqlite3'}"
    migrate.upgrade(url)
    return url


def test_sqlite_engine_creates_its_folder(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'a' / 'b' / 'x.sqlite3'}")
    try:
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
    finally:
        engine.dispose()
    assert (tmp_path / "a" / "b" / "x.sqlite3").is_file()


def test_sqlite_pragmas_are_set_on_every_connection(sqlite_url: str) -> None:
    engine = make_engine(sqlite_url, sqlite_busy_timeout_ms=1234)
    try:
        with engine.connect() as first, engine.connect() as second:  # two pooled DBAPI connections
            for conn in (first, second):
                values = {
                    p: conn.exec_driver_sql(f"PRAGMA {p}").scalar()
                    for p in ("journal_mode", "synchronous", "busy_timeout", "foreign_keys")
                }
                assert values == {"journal_mode": "wal", "synchronous": 1, "busy_timeout": 1234, "foreign_keys": 1}
    finally:
        engine.dispose()


def test_engine_from_settings_uses_the_data_dir_and_busy_timeout(tmp_path: Path) -> None:
    engine = engine_from_settings(Settings.explicit(data_dir=tmp_path / "data", sqlite_busy_timeout_ms=777))
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 777
        assert engine.url.database == str(tmp_path / "data" / "atdn.sqlite3")
    finally:
        engine.dispose()


def _try_write(engine: Engine) -> None:
    with engine.begin() as conn:
        conn.execute(
            sa.text(
                "INSERT INTO maps (name, description, created_at, encoder_version) "
                "VALUES (:n, '', CURRENT_TIMESTAMP, 'v1')"
            ),
            {"n": f"other-{uuid.uuid4().hex}"},  # id(conn) repeats once a connection is freed
        )


def test_begin_write_takes_the_sqlite_write_lock_up_front(sqlite_url: str) -> None:
    engine = make_engine(sqlite_url)
    impatient = make_engine(sqlite_url, sqlite_busy_timeout_ms=0)
    try:
        factory = session_factory(engine)
        with factory() as reader:  # control: a deferred transaction that only read holds no lock
            reader.execute(sa.text("SELECT count(*) FROM maps"))
            _try_write(impatient)
            reader.rollback()
        with factory() as writer:
            begin_write(writer)
            writer.execute(sa.text("SELECT count(*) FROM maps"))
            with pytest.raises(OperationalError, match="locked"):
                _try_write(impatient)
            writer.rollback()
        _try_write(impatient)  # released with the transaction
    finally:
        engine.dispose()
        impatient.dispose()


def test_begin_write_refuses_a_transaction_that_already_began(sqlite_url: str) -> None:
    engine = make_engine(sqlite_url)
    try:
        with session_factory(engine)() as db:
            db.execute(sa.text("SELECT 1"))
            with pytest.warns(sa.exc.SAWarning), pytest.raises(RuntimeError, match="first call"):
                begin_write(db)
    finally:
        engine.dispose()


def test_sqlite_savepoints_roll_back_only_their_part(sqlite_url: str) -> None:
    # pysqlite's own transaction handling would break SAVEPOINT; the engine's BEGIN hook fixes it.
    engine = make_engine(sqlite_url)
    try:
        with session_factory(engine)() as db:
            db.execute(
                sa.text(
                    "INSERT INTO maps (name, description, created_at, encoder_version) "
                    "VALUES ('outer', '', CURRENT_TIMESTAMP, 'v1')"
                )
            )
            nested = db.begin_nested()
            db.execute(
                sa.text(
                    "INSERT INTO maps (name, description, created_at, encoder_version) "
                    "VALUES ('inner', '', CURRENT_TIMESTAMP, 'v1')"
                )
            )
            nested.rollback()
            db.commit()
        with engine.connect() as conn:
            assert conn.execute(sa.text("SELECT name FROM maps")).scalars().all() == ["outer"]
    finally:
        engine.dispose()


def test_postgres_engine_pings_its_pool() -> None:
    engine = make_engine("postgresql+psycopg://nobody@127.0.0.1:1/none")
    assert engine.pool._pre_ping
    engine.dispose()
