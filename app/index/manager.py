"""Keeps one ``MapIndex`` per map in step with the keyframes table, for a multi-threaded service.

The database is the source of truth; an index file is a cache of it. Loading a map's index:

1. read ``<index_dir>/map_<id>.faiss``; if it is missing or unreadable (IndexFileError), rebuild;
2. check it against the database (one query): same map id and encoder version as the map
   row, same dim as the map's keyframes, high-water mark ``h`` not above the largest keyframe
   id, and exactly as many vectors as the database has keyframes with id <= ``h``. Any
   mismatch (a file from another encoder, a restored database, a SIGKILL at a bad moment)
   means rebuild;
3. catch up: add the keyframes with id > ``h``, in pages of ``page_size``.

A rebuild reads every keyframe of the map's encoder version, and is saved straight away.
That is sound because keyframe ids of one map are handed out in commit order (see
``repositories.lock_map_for_ingest``): nothing can later appear below a high-water mark.

Saving writes a temp file in the same folder, fsyncs it, ``os.replace``s it over the old one
and fsyncs the folder, so a crash leaves the old file or the new one, never a mix.

Locks: one per map serialises load, catch-up, add and rebuild; ``MapIndex`` has its own lock
for add versus search, so searches do not wait for a catch-up's database reads.
"""

from __future__ import annotations

import logging
import os
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
from sqlalchemy.orm import Session, sessionmaker

from app.core.config import Settings
from app.core.errors import InvalidInput, NotFound
from app.db import repositories
from app.db.models import Map
from app.index.map_index import Distances, Ids, IndexFileError, IndexKind, IndexParams, MapIndex, empty_search

log = logging.getLogger(__name__)

Outcome = Literal["created", "loaded", "rebuilt"]
_NO_FILE = "no index file"


@dataclass(frozen=True)
class LoadReport:
    """How a map's index came to be in memory, and how many keyframes catching up added."""

    map_id: int
    outcome: Outcome  # created: no file (nothing to rebuild); loaded: file accepted; rebuilt: file rejected
    reason: str | None  # why the file was rejected, or missing
    added: int


@dataclass
class _Entry:
    encoder_version: str
    index: MapIndex | None  # None while the map has no keyframes (the dim is not known yet)
    changes: int = 0  # bumped by every add; compared with what the last save wrote
    saved_changes: int = 0

    @property
    def dirty(self) -> bool:
        return self.changes != self.saved_changes

    def touch(self) -> None:
        self.changes += 1

    @property
    def high_water_mark(self) -> int:
        return 0 if self.index is None else self.index.high_water_mark


class IndexManager:
    """The FAISS indexes of all maps: loaded on first use, caught up from the database, saved atomically."""

    def __init__(
        self,
        *,
        index_dir: Path,
        session_factory: sessionmaker[Session],
        params: IndexParams,
        page_size: int = 2_000,
    ) -> None:
        if page_size <= 0:
            raise ValueError(f"page_size must be positive, got {page_size}")
        self.index_dir = Path(index_dir)
        self.params = params
        self.page_size = page_size
        self._session_factory = session_factory
        self._guard = threading.Lock()
        self._map_locks: dict[int, threading.RLock] = {}
        self._save_locks: dict[int, threading.Lock] = {}
        self._entries: dict[int, _Entry] = {}
        self._reports: dict[int, LoadReport] = {}

    @classmethod
    def from_settings(cls, settings: Settings, session_factory: sessionmaker[Session]) -> IndexManager:
        return cls(
            index_dir=settings.index_dir, session_factory=session_factory, params=IndexParams.from_settings(settings)
        )

    def path(self, map_id: int) -> Path:
        """The index file of a map."""
        return self.index_dir / f"map_{int(map_id)}.faiss"

    # ------------------------------------------------------------------ queries

    def index(self, map_id: int) -> MapIndex | None:
        """The map's index, loading it if needed; None while the map has no keyframes. Raises NotFound."""
        return self._entry(map_id).index

    def sizes(self) -> dict[int, int]:
        """Vectors held per loaded map (for /metrics)."""
        with self._guard:
            return {m: (0 if e.index is None else e.index.ntotal) for m, e in self._entries.items()}

    def report(self, map_id: int) -> LoadReport | None:
        """How the map's index was last loaded, synced or rebuilt (None if it never was)."""
        with self._guard:
            return self._reports.get(map_id)

    def search(self, map_id: int, query: npt.ArrayLike, k: int) -> tuple[Distances, Ids]:
        """``MapIndex.search`` on the map's index: (squared L2 distances, keyframe ids), both (Q, k)."""
        index = self.index(map_id)
        if index is None:
            if k <= 0:
                raise InvalidInput(f"k must be positive, got {k}")
            return empty_search(query, k)
        return index.search(query, k)

    def distances_to_all(self, map_id: int, query: npt.ArrayLike, max_rows: int | None = None) -> tuple[Distances, Ids]:
        """``MapIndex.distances_to_all``: exact distances (Q, M) to every keyframe, or to an even
        stride of ``max_rows`` of them, and their ids (M,)."""
        index = self.index(map_id)
        if index is None:
            q = np.asarray(query)
            return np.zeros((1 if q.ndim == 1 else q.shape[0], 0), dtype=np.float32), np.zeros(0, dtype=np.int64)
        return index.distances_to_all(query, max_rows)

    # ------------------------------------------------------------------ keeping up with the database

    def add(self, map_id: int, ids: npt.ArrayLike, embeddings: npt.ArrayLike) -> int:
        """Index keyframes that an ingest has just **committed**; returns how many were added.

        Ids at or below the high-water mark are skipped (a concurrent sync got them first). If
        the database holds other keyframes between the high-water mark and these ids (another
        thread's batch that committed earlier but has not been added yet), the index catches up
        from the database instead, so that nothing is skipped.
        """
        ids_arr = np.asarray(ids, dtype=np.int64).reshape(-1)
        emb = np.asarray(embeddings, dtype=np.float32)
        if emb.ndim != 2 or emb.shape[0] != ids_arr.shape[0]:
            raise InvalidInput(f"embeddings: expected shape ({ids_arr.shape[0]}, d), got {emb.shape}")
        order = np.argsort(ids_arr, kind="stable")
        ids_arr, emb = ids_arr[order], emb[order]
        with self._map_lock(map_id):
            entry = self._entry(map_id)
            fresh = ids_arr > entry.high_water_mark
            if not np.any(fresh):
                return 0
            ids_arr, emb = ids_arr[fresh], emb[fresh]
            with self._session_factory() as session:
                in_db = repositories.count_keyframes(
                    session,
                    map_id=map_id,
                    encoder_version=entry.encoder_version,
                    after_id=entry.high_water_mark,
                    up_to_id=int(ids_arr[-1]),
                )
                if in_db != ids_arr.shape[0]:
                    return self._catch_up(session, map_id, entry)
            if entry.index is None:
                entry.index = MapIndex(
                    map_id=map_id, dim=int(emb.shape[1]), encoder_version=entry.encoder_version, params=self.params
                )
            added = entry.index.add(ids_arr, emb)
            entry.touch()
            return added

    def build(self, map_id: int, ids: npt.ArrayLike, embeddings: npt.ArrayLike, *, encoder_version: str) -> MapIndex:
        """A stand-alone index of these vectors with this service's parameters (an export's
        snapshot); the map's own index is not touched."""
        emb = np.asarray(embeddings, dtype=np.float32)
        kind: IndexKind = "hnsw" if len(emb) > self.params.flat_max else "flat"
        index = MapIndex(
            map_id=map_id, dim=int(emb.shape[1]), encoder_version=encoder_version, params=self.params, kind=kind
        )
        index.add(ids, emb)
        return index

    def sync(self, map_id: int, *, verify: bool = False) -> LoadReport:
        """Bring the map's index up to date with the database (what a replica does before searching).

        Loads it if needed; rebuilds it if the map's encoder version changed; else catches up.
        With ``verify`` it first checks the index against the database as a load does (step 2
        above, one more query) and rebuilds on a mismatch: another process may have put
        keyframes below the high-water mark (a merge moves a map's keyframes with their ids).
        If the map no longer exists, its index and file are dropped and NotFound is raised.
        """
        with self._map_lock(map_id):
            with self._guard:
                entry = self._entries.get(map_id)
            if entry is None:
                self._entry(map_id)
                report = self.report(map_id)
                assert report is not None
                return report
            with self._session_factory() as session:
                map_row = self._map_or_drop(session, map_id)
                if map_row.encoder_version != entry.encoder_version:
                    reason = f"encoder version changed from {entry.encoder_version!r} to {map_row.encoder_version!r}"
                    return self._rebuild(session, map_id, map_row.encoder_version, reason)
                if verify and entry.index is not None:
                    mismatch = self._mismatch(session, map_id, entry.encoder_version, entry.index)
                    if mismatch is not None:
                        return self._rebuild(session, map_id, entry.encoder_version, mismatch)
                added = self._catch_up(session, map_id, entry)
            report = LoadReport(map_id, "loaded", None, added)
            self._set_report(report)
            return report

    def rebuild(self, map_id: int) -> LoadReport:
        """Rebuild the map's index from the database and save it. Raises NotFound."""
        with self._map_lock(map_id), self._session_factory() as session:
            map_row = self._map_or_drop(session, map_id)
            return self._rebuild(session, map_id, map_row.encoder_version, "rebuild requested")

    # ------------------------------------------------------------------ files

    def save(self, map_id: int) -> Path | None:
        """Write the map's index atomically; returns the path (None if the map has no index yet)."""
        with self._guard:
            entry = self._entries.get(map_id)
        if entry is None or entry.index is None:
            return None
        with self._save_lock(map_id):
            with self._guard:
                if self._entries.get(map_id) is not entry:  # dropped (the map was deleted) meanwhile
                    return None
            changes = entry.changes  # read before serialising: a later add leaves the entry dirty
            data = entry.index.to_bytes()
            path = self.path(map_id)
            _atomic_write(path, data)
            entry.saved_changes = max(entry.saved_changes, changes)
            return path

    def save_all(self) -> list[Path]:
        """Save every index changed since it was loaded or saved (at shutdown, or periodically)."""
        with self._guard:
            dirty = [map_id for map_id, entry in self._entries.items() if entry.dirty]
        return [path for map_id in dirty if (path := self.save(map_id)) is not None]

    def drop(self, map_id: int) -> None:
        """Forget a map's index and delete its file (after the map was deleted)."""
        with self._map_lock(map_id), self._save_lock(map_id):
            with self._guard:
                self._entries.pop(map_id, None)
                self._reports.pop(map_id, None)
            self.path(map_id).unlink(missing_ok=True)
            for stray in self.index_dir.glob(f".{self.path(map_id).name}.*.tmp"):
                stray.unlink(missing_ok=True)

    # ------------------------------------------------------------------ internals

    def _map_lock(self, map_id: int) -> threading.RLock:
        with self._guard:
            return self._map_locks.setdefault(map_id, threading.RLock())

    def _save_lock(self, map_id: int) -> threading.Lock:
        with self._guard:
            return self._save_locks.setdefault(map_id, threading.Lock())

    def _set_report(self, report: LoadReport) -> None:
        with self._guard:
            self._reports[report.map_id] = report

    def _entry(self, map_id: int) -> _Entry:
        with self._guard:
            entry = self._entries.get(map_id)
        if entry is not None:
            return entry
        with self._map_lock(map_id):
            with self._guard:
                entry = self._entries.get(map_id)
            if entry is None:
                self._load(map_id)
                with self._guard:
                    entry = self._entries[map_id]
            return entry

    def _map_or_drop(self, session: Session, map_id: int) -> Map:
        try:
            return repositories.get_map(session, map_id=map_id)
        except NotFound:
            self.drop(map_id)
            raise

    def _load(self, map_id: int) -> None:
        with self._session_factory() as session:
            map_row = self._map_or_drop(session, map_id)
            version = map_row.encoder_version
            index, reason = self._read_file(map_id)
            if index is not None:
                reason = self._mismatch(session, map_id, version, index)
            if index is None or reason is not None:
                assert reason is not None
                if reason == _NO_FILE and not self._has_keyframes(session, map_id, version):
                    with self._guard:
                        self._entries[map_id] = _Entry(encoder_version=version, index=None)
                    self._set_report(LoadReport(map_id, "created", reason, 0))
                    return
                self._rebuild(session, map_id, version, reason)
                return
            entry = _Entry(encoder_version=version, index=index)
            added = self._catch_up(session, map_id, entry)
            with self._guard:
                self._entries[map_id] = entry
            self._set_report(LoadReport(map_id, "loaded", None, added))

    def _read_file(self, map_id: int) -> tuple[MapIndex | None, str | None]:
        path = self.path(map_id)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None, _NO_FILE
        except OSError as exc:
            return None, f"cannot read {path}: {exc}"
        try:
            return MapIndex.from_bytes(data, params=self.params), None
        except IndexFileError as exc:
            return None, f"corrupt index file {path.name}: {exc}"

    def _has_keyframes(self, session: Session, map_id: int, version: str) -> bool:
        page = repositories.keyframes_after(session, map_id=map_id, after_id=0, limit=1, encoder_version=version)
        return len(page) > 0

    def _mismatch(self, session: Session, map_id: int, version: str, index: MapIndex) -> str | None:
        if index.map_id != map_id:
            return f"file is the index of map {index.map_id}"
        if index.encoder_version != version:
            return f"file holds encoder version {index.encoder_version!r}, the map uses {version!r}"
        stats = repositories.keyframe_stats(
            session, map_id=map_id, encoder_version=version, up_to_id=index.high_water_mark
        )
        if stats.dim is not None and stats.dim != index.dim:
            return f"file has dim {index.dim}, the map's keyframes have dim {stats.dim}"
        if index.high_water_mark > (stats.max_id or 0):
            return f"file's high-water mark {index.high_water_mark} is above the database's {stats.max_id}"
        if index.ntotal != stats.count_up_to:
            return (
                f"file holds {index.ntotal} vectors up to id {index.high_water_mark}, the database {stats.count_up_to}"
            )
        return None

    def _catch_up(self, session: Session, map_id: int, entry: _Entry, kind: IndexKind = "flat") -> int:
        added = 0
        while True:
            page = repositories.keyframes_after(
                session,
                map_id=map_id,
                after_id=entry.high_water_mark,
                limit=self.page_size,
                encoder_version=entry.encoder_version,
            )
            if not len(page):
                break
            if entry.index is None:
                entry.index = MapIndex(
                    map_id=map_id,
                    dim=int(page.embeddings.shape[1]),
                    encoder_version=entry.encoder_version,
                    params=self.params,
                    kind=kind,
                )
            added += entry.index.add(page.ids, page.embeddings)
            if len(page) < self.page_size:  # a short page is the last: spare the query that comes back empty
                break
        if added:
            entry.touch()
        return added

    def _rebuild(self, session: Session, map_id: int, version: str, reason: str) -> LoadReport:
        log.warning("rebuilding the index of map %d from the database: %s", map_id, reason)
        stats = repositories.keyframe_stats(session, map_id=map_id, encoder_version=version)
        # Build the final kind directly rather than a flat index converted half-way.
        kind: IndexKind = "hnsw" if stats.count > self.params.flat_max else "flat"
        entry = _Entry(encoder_version=version, index=None)
        added = self._catch_up(session, map_id, entry, kind=kind)
        with self._guard:
            self._entries[map_id] = entry
        if entry.index is None:
            self.path(map_id).unlink(missing_ok=True)
        else:
            self.save(map_id)
        report = LoadReport(map_id, "rebuilt", reason, added)
        self._set_report(report)
        return report


def _atomic_write(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` so that a crash leaves either the old or the new file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # make the rename itself durable
    finally:
        os.close(dir_fd)
