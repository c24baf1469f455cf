"""Replicas: several `atdn serve` processes over one database, each with its own FAISS indexes.

The database is the one source of truth. What a process holds of a map in memory, its FAISS
index (``IndexManager``) and the keyframe poses of relocalization (``KeyframePoseCache``), is
a cache of it, caught up by keyframe id and by the map's ``revision``. One background thread
per process, :class:`ReplicaSync`, keeps those caches current:

1. Every transaction that changes a map's keyframes or poses (an ingest, a bundle import, a
   merge, a deletion, the worker's optimisation) notifies the map's id in that transaction
   (``app.db.notify``); Postgres delivers it at commit, so nothing is heard before it is seen.
2. The thread listens on its own connection. For a map it hears of from another process
   (its own commits brought its caches along as they were made), if this process holds it,
   it catches up: the index syncs past its high-water mark (when the revision moved it is
   also checked against the database first, and rebuilt if keyframes came in below the mark,
   as a merge brings them), and the pose cache reloads at the new revision. A map that is gone
   is dropped (index, file, poses, heads), so this replica answers 404 for it too.
3. Every ``ATDN_REPLICA_POLL_S`` it catches up every map held, whatever it heard, each index
   checked against the database: the safety net for a notification that never came, or a
   merge whose optimisation (the revision move) is late. The connection is pinged then too.
4. A lost connection (a Postgres restart, a killed backend) is reopened with backoff; once it
   listens again, every map held is caught up, since notifications sent meanwhile are lost.

Maps this process never served are not loaded: a map created elsewhere is read from the
database at its first request here, like any map after a restart.

SQLite has no NOTIFY, so there the poll alone runs (it covers several processes over one
SQLite file on one host). ``ATDN_REPLICA_LISTEN=false`` leaves the poll alone on Postgres too
(the baseline of ``bench.replicas``); ``ATDN_REPLICA_POLL_S=0`` turns the poll off.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import threading
import time
from typing import TYPE_CHECKING

import psycopg

from app.core.errors import NotFound
from app.db import repositories as repo
from app.db.notify import MapChangeListener, OwnBackends
from app.services.container import Services

if TYPE_CHECKING:
    from app.services.relocalize import KeyframePoseCache, RelocHeads

log = logging.getLogger(__name__)

BACKOFF_S = (0.1, 5.0)  # the first wait before reconnecting, and the longest, doubling between
_LOST = (psycopg.Error, OSError)  # what a broken connection (or its socket) raises


class ReplicaSync:
    """Keeps one process's map caches in step with the database (see the module docstring).

    ``pose_cache`` and ``heads`` are the relocalization caches of ``atdn serve``; a process
    without them (``atdn worker``) keeps only its indexes current.
    """

    def __init__(
        self,
        services: Services,
        *,
        pose_cache: KeyframePoseCache | None = None,
        heads: RelocHeads | None = None,
        backoff_s: tuple[float, float] = BACKOFF_S,
    ) -> None:
        settings = services.settings
        self.services = services
        self.pose_cache = pose_cache
        self.heads = heads
        self.poll_s = settings.replica_poll_s
        self.listen = settings.replica_listen and services.database_kind == "postgresql"
        self.backoff_s = backoff_s
        # how an operator (or a test) finds this process's listener in pg_stat_activity
        self.application_name = f"atdn-listener-{os.getpid()}"
        self.connections = 0  # times the listener connected: more than one means it reconnected
        self._verified: dict[int, int] = {}  # map id -> the revision its index was last checked at
        self._stop = threading.Event()
        self._wake_r = self._wake_w = -1  # a pipe while the thread runs: a byte on it ends a wait
        self._own: OwnBackends | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ running

    def start(self) -> None:
        """Run in a background thread until :meth:`stop` (nothing runs when both listen and poll are off)."""
        if (not self.listen and self.poll_s <= 0) or self._thread is not None:
            return
        self._wake_r, self._wake_w = os.pipe()
        if self.listen:
            self._own = OwnBackends(self.services.engine)
        self._thread = threading.Thread(target=self._run, name="atdn-replica-sync", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop at once (a wait on the connection or for the poll ends on the wake pipe); idempotent."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        os.write(self._wake_w, b"\0")
        thread.join(timeout)
        if thread.is_alive():  # stuck in a catch-up: it is a daemon, and its pipe stays open
            log.warning("the replica sync thread did not stop within %.0f s", timeout)
            return
        os.close(self._wake_r)
        os.close(self._wake_w)
        if self._own is not None:
            self._own.close()

    def _run(self) -> None:
        listener: MapChangeListener | None = None
        backoff = self.backoff_s[0]
        connect_at = 0.0
        next_poll = time.monotonic() + self.poll_s if self.poll_s > 0 else math.inf
        while not self._stop.is_set():
            if self.listen and listener is None and time.monotonic() >= connect_at:
                try:
                    listener = MapChangeListener.connect(
                        self.services.settings.effective_database_url,
                        application_name=self.application_name,
                        wake_fd=self._wake_r,
                        own=self._own or (),
                    )
                except _LOST as exc:
                    log.warning("replica listener cannot connect (%s); retrying in %.1f s", _first_line(exc), backoff)
                    connect_at = time.monotonic() + backoff
                    backoff = min(2 * backoff, self.backoff_s[1])
                else:
                    self.connections += 1
                    backoff = self.backoff_s[0]
                    if self.connections > 1:
                        log.info("replica listener reconnected: catching up every map held")
                    self.catch_up_all()  # whatever was notified while nobody listened
            wake_at = min(next_poll, connect_at if self.listen and listener is None else math.inf)
            timeout = None if wake_at == math.inf else max(0.0, wake_at - time.monotonic())
            if listener is not None:
                try:
                    heard = listener.wait(timeout)
                except _LOST as exc:
                    _close_lost(listener, exc)
                    listener, connect_at = None, time.monotonic() + backoff
                    continue
                for map_id in sorted(heard & self.held()):
                    self._catch_up_logged(map_id)
            else:
                ready, _, _ = select.select([self._wake_r], [], [], timeout)
                if ready:
                    os.read(self._wake_r, 4096)
            if time.monotonic() >= next_poll and not self._stop.is_set():
                next_poll = time.monotonic() + self.poll_s
                if listener is not None:
                    try:
                        listener.ping()
                    except _LOST as exc:
                        _close_lost(listener, exc)
                        listener, connect_at = None, time.monotonic() + backoff
                self.catch_up_all()
        if listener is not None:
            listener.close()

    # ------------------------------------------------------------------ catching up

    def held(self) -> set[int]:
        """The maps this process holds something of: a loaded index, cached poses."""
        maps = set(self.services.index.sizes())
        if self.pose_cache is not None:
            maps |= set(self.pose_cache.revisions())
        return maps

    def catch_up(self, map_id: int, *, verify: bool = False) -> None:
        """Bring what this process holds of one map in step with the database; drop it if the map is gone.

        The index is checked against the database (``IndexManager.sync(verify=True)``) when
        ``verify`` says so or the map's revision moved since the last check.
        """
        services = self.services
        try:
            with services.sessions() as db:
                revision = int(repo.get_map(db, map_id=map_id).revision)
            if map_id in services.index.sizes():
                services.index.sync(map_id, verify=verify or self._verified.get(map_id) != revision)
                self._verified[map_id] = revision
            if self.pose_cache is not None and map_id in self.pose_cache.revisions():
                self.pose_cache.get(services, map_id, revision)
        except NotFound:
            self.forget(map_id)

    def catch_up_all(self) -> None:
        """:meth:`catch_up` every map held, each index checked against the database (what a
        missed notification may hide); a failure (the database is away) leaves the rest to the
        next round."""
        for map_id in sorted(self.held()):
            if self._stop.is_set() or not self._catch_up_logged(map_id, verify=True):
                return

    def forget(self, map_id: int) -> None:
        """Drop everything this process holds of a map that no longer exists."""
        self.services.index.drop(map_id)
        self.services.lens_views.drop(map_id)
        self._verified.pop(map_id, None)
        if self.pose_cache is not None:
            self.pose_cache.drop(map_id)
        if self.heads is not None:
            self.heads.drop(map_id)
        log.info("map %d was deleted elsewhere: dropped here too", map_id)

    def _catch_up_logged(self, map_id: int, *, verify: bool = False) -> bool:
        try:
            self.catch_up(map_id, verify=verify)
        except Exception as exc:  # the thread carries on; the next notification or poll retries
            log.warning("catching up map %d failed: %s", map_id, _first_line(exc))
            return False
        return True


def _close_lost(listener: MapChangeListener, exc: Exception) -> None:
    log.warning("replica listener lost its connection (%s): reconnecting", _first_line(exc))
    with contextlib.suppress(*_LOST):
        listener.close()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
