"""Engines and sessions for SQLite and Postgres.

SQLite is set up per connection for a multi-threaded service that must survive SIGKILL:
``journal_mode=WAL`` (readers never block the writer), ``synchronous=NORMAL`` (WAL stays
consistent after a crash; a power cut may lose the last commits, never corrupt), a
``busy_timeout`` so that writers queue instead of failing, and ``foreign_keys=ON`` so that
cascades happen.

pysqlite's own transaction handling is switched off and the engine emits ``BEGIN`` itself, as
SQLAlchemy's documentation recommends: that makes SAVEPOINTs work, makes DDL transactional,
and lets a writer ask for ``BEGIN IMMEDIATE`` (see ``begin_write``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker

from app.core.config import Settings

# Connection execution option read by the BEGIN hook: "DEFERRED" (the default) or "IMMEDIATE".
SQLITE_BEGIN_OPTION = "atdn_sqlite_begin"
_SQLITE_BEGIN_MODES = {"DEFERRED", "IMMEDIATE"}


def _sqlite_file(url: URL) -> Path | None:
    database = url.database
    if not database or database == ":memory:" or database.startswith("file:"):
        return None
    return Path(database)


def make_engine(url: str | URL, *, sqlite_busy_timeout_ms: int = 5_000, echo: bool = False) -> Engine:
    """An engine for ``url``: SQLite (pragmas above; its folder is created) or Postgres (pre-ping)."""
    url = make_url(url)
    if url.get_backend_name() == "sqlite":
        path = _sqlite_file(url)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, echo=echo)
        _install_sqlite_hooks(engine, busy_timeout_ms=sqlite_busy_timeout_ms)
        return engine
    return create_engine(url, echo=echo, pool_pre_ping=True)


def engine_from_settings(settings: Settings) -> Engine:
    """The engine of ``settings.effective_database_url``."""
    return make_engine(settings.effective_database_url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)


def _install_sqlite_hooks(engine: Engine, *, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.isolation_level = None  # pysqlite must not emit BEGIN/COMMIT on its own
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
            cursor.execute("PRAGMA journal_mode = WAL")
            cursor.execute("PRAGMA synchronous = NORMAL")
            cursor.execute("PRAGMA foreign_keys = ON")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        mode = connection.get_execution_options().get(SQLITE_BEGIN_OPTION, "DEFERRED")
        if mode not in _SQLITE_BEGIN_MODES:
            raise ValueError(f"{SQLITE_BEGIN_OPTION} must be one of {sorted(_SQLITE_BEGIN_MODES)}, got {mode!r}")
        connection.exec_driver_sql(f"BEGIN {mode}")


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions bound to ``engine``; objects stay readable after commit (no expiry)."""
    return sessionmaker(bind=engine, expire_on_commit=False)


def begin_write(session: Session) -> None:
    """Make the session's transaction a writer from its first statement.

    On SQLite a transaction that has read and then writes fails at once with "database is
    locked" if another writer committed in between (WAL snapshots cannot be upgraded), and the
    busy timeout does not help. ``BEGIN IMMEDIATE`` takes the write lock up front, so writers
    queue on the busy timeout instead. Call it before anything else in the transaction; it raises
    RuntimeError if the transaction already started on SQLite. On Postgres it does nothing:
    row locks (``lock_map_for_ingest``) serialise what must be serialised there.
    """
    if session.get_bind().dialect.name != "sqlite":
        return
    connection = session.connection(execution_options={SQLITE_BEGIN_OPTION: "IMMEDIATE"})
    if connection.get_execution_options().get(SQLITE_BEGIN_OPTION) != "IMMEDIATE":
        raise RuntimeError("begin_write must be the first call of a transaction (it already began deferred)")
