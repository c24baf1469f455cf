"""Map changes over Postgres ``LISTEN/NOTIFY``: how one process tells the others that a map moved.

``announce_map_change`` runs in the writer's transaction: Postgres queues the notification
and delivers it at commit, and only then (a rollback drops it), so a listener never hears of
rows it cannot yet see. Identical notifications of one transaction are delivered once.
Postgres scopes channels to the database, so ``CHANNEL`` is one channel per database: the
replicas of one database hear each other and no one else.

``MapChangeListener`` is the other end: its own autocommit connection that has run
``LISTEN``. It passes over what the process's own connections sent (``OwnBackends``): the
code that made those changes has brought the process's caches along already. SQLite has no
such thing; there ``announce_map_change`` does nothing.
"""

from __future__ import annotations

import os
import select
import threading
from collections.abc import Container
from typing import Any

import psycopg
from sqlalchemy import Engine, event, func
from sqlalchemy import select as sql_select
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

CHANNEL = "atdn_map_changes"

# libpq keepalives: a listener whose server vanished without a word (a network cut) hears of
# it within about a minute instead of waiting on a dead socket for ever
_KEEPALIVES: dict[str, Any] = {"keepalives": 1, "keepalives_idle": 30, "keepalives_interval": 10, "keepalives_count": 3}


def announce_map_change(session: Session, *, map_id: int) -> None:
    """Notify the map's id on ``CHANNEL`` when the session's transaction commits (Postgres only)."""
    if session.get_bind().dialect.name != "postgresql":
        return
    session.execute(sql_select(func.pg_notify(CHANNEL, str(int(map_id)))))


def libpq_url(url: str) -> str:
    """A SQLAlchemy URL (``postgresql+psycopg://...``) as the libpq URL psycopg connects with."""
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


class OwnBackends:
    """The server pids of an engine's pooled connections, kept as the pool opens and drops them.

    A notification names the pid of the backend that sent it; one of these is this process's.
    """

    _KEY = "atdn_backend_pid"

    def __init__(self, engine: Engine) -> None:
        self._engine = engine
        self._pids: set[int] = set()
        self._lock = threading.Lock()
        event.listen(engine, "checkout", self._checkout)
        event.listen(engine, "close", self._closed)
        event.listen(engine, "invalidate", self._invalidated)

    def __contains__(self, pid: object) -> bool:
        with self._lock:
            return pid in self._pids

    def close(self) -> None:
        """Stop following the engine's pool."""
        event.remove(self._engine, "checkout", self._checkout)
        event.remove(self._engine, "close", self._closed)
        event.remove(self._engine, "invalidate", self._invalidated)

    def _checkout(self, dbapi_connection: Any, record: Any, _proxy: Any) -> None:
        if self._KEY not in record.info:
            record.info[self._KEY] = int(dbapi_connection.info.backend_pid)
        with self._lock:
            self._pids.add(record.info[self._KEY])

    def _closed(self, _dbapi_connection: Any, record: Any) -> None:
        pid = record.info.pop(self._KEY, None)
        with self._lock:
            self._pids.discard(pid)

    def _invalidated(self, dbapi_connection: Any, record: Any, _exc: BaseException | None) -> None:
        self._closed(dbapi_connection, record)


class MapChangeListener:
    """A connection listening on ``CHANNEL``. Not thread-safe: one thread waits, another may :meth:`wake` it.

    Its methods raise ``psycopg.Error`` once the connection is lost (a server restart, a killed
    backend); the caller closes it and connects a new one.
    """

    def __init__(self, conn: psycopg.Connection, wake_fd: int, own: Container[int]) -> None:
        self._conn = conn
        self._wake_fd = wake_fd
        self._own = own

    @classmethod
    def connect(
        cls,
        database_url: str,
        *,
        application_name: str,
        wake_fd: int,
        own: Container[int] = (),
        timeout_s: float = 5.0,
    ) -> MapChangeListener:
        """Connect to the database of ``database_url`` and ``LISTEN``. ``wake_fd``: the read end
        of a pipe; a byte written to it ends a :meth:`wait` early. Notifications sent by the
        backends in ``own`` (``OwnBackends``) are passed over."""
        conn = psycopg.connect(
            libpq_url(database_url),
            autocommit=True,
            application_name=application_name,
            connect_timeout=max(1, round(timeout_s)),
            **_KEEPALIVES,
        )
        try:
            conn.execute(f"LISTEN {CHANNEL}")
        except BaseException:
            conn.close()
            raise
        return cls(conn, wake_fd, own)

    def wait(self, timeout_s: float | None) -> set[int]:
        """The map ids notified within ``timeout_s`` (None: no limit), with whatever else arrived
        in the same read; empty at the timeout or on a wake."""
        heard = self._drain()
        if heard:
            return heard
        timeout = None if timeout_s is None else max(0.0, timeout_s)
        ready, _, _ = select.select([self._conn.fileno(), self._wake_fd], [], [], timeout)
        if self._wake_fd in ready:
            os.read(self._wake_fd, 4096)
        return self._drain()

    def ping(self) -> None:
        """One round trip: raises if the connection is gone though the socket never said so."""
        self._conn.execute("SELECT 1")

    def close(self) -> None:
        self._conn.close()

    def _drain(self) -> set[int]:
        heard = set()
        for note in self._conn.notifies(timeout=0):  # reads what is there; never blocks
            if note.pid in self._own:
                continue
            try:
                heard.add(int(note.payload))
            except ValueError:  # not ours to understand: ignore it
                continue
        return heard
