"""A map seen through a narrower lens: every keyframe embedded in a query's own view.

A query from a lens narrower than the encoder's camera reaches the encoder resampled to that
camera, with a margin of repeated border pixels it never saw (``models.views.to_camera``), and
the encoder, which flattens its last feature map, matches it poorly: a 60° lens against
KITTI's 81° scored 0.549 recall@1 within 5 m (BENCHMARKS §12e). Matched the other way round,
each keyframe cropped to what the query's lens sees (``models.views.narrower_view``) and the
query as it was taken, it scores 0.953 (§12f). The same holds the other way round, for a car's
query in a map a van's narrow lens drove (:func:`lens_views_for` gives the views a query
needs). A :class:`LensView` is that second set of a map's embeddings, for one encoder version
and one view.

What happens, in order:

1. A query that needs a view asks :meth:`LensViews.index` for it. If the map has no such view
   yet, one is queued for the builder thread, and the query is answered without it, as before
   the views, and says so (``"view": "pending"``).
2. The builder reads the map's keyframes from the database a page at a time, resamples each
   from its session's camera into the view, embeds them in batches in the query lane
   (``Pipeline.embed``, so that queries interleave with it), and publishes the view when every
   keyframe of the snapshot it was given is in it. Views are built one at a time.
3. A later query catches the view up with the keyframes committed since, itself, where they
   are at most ``catch_up_max``; a longer gap goes back to the builder and the query is
   answered from the map's index. Keyframes are never changed after they are written and their
   ids are never reused (``app.db.models``), so an embedding once made stays right; a deleted
   keyframe drops out because only the query's pose snapshot's keyframes are answered.
4. Views live in this process's memory, the least recently used out beyond ``capacity``; a
   restart or a map's deletion drops them, and they are built again on demand. The database
   holds nothing of them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from app.db import repositories as repo
from app.services.images import decode_image
from models.data.kitti import Intrinsics
from models.reloc import BruteForceIndex, KeyframeSet, squared_norms
from models.views import CANONICAL_CAMERA, common_view, narrower_view

if TYPE_CHECKING:
    from app.services.container import Services

log = logging.getLogger(__name__)

# keyframes embedded at a time by the builder: each batch holds the query lane this long
# (about 30 ms for 64 on two cores), so queries wait at most one batch
BUILD_BATCH = 64

ViewKey = tuple[int, str, tuple[float, ...]]


def view_key(map_id: int, encoder_version: str, view: Intrinsics) -> ViewKey:
    """Views within a hundredth of a pixel of each other are one view."""
    shape = (view.fx, view.fy, view.cx, view.cy, float(view.width), float(view.height))
    return int(map_id), str(encoder_version), tuple(round(v, 2) for v in shape)


def lens_views_for(query_camera: Intrinsics, cameras: list[Intrinsics]) -> list[Intrinsics]:
    """The views a query is matched in besides the encoder's camera: the field of view it shares
    with the encoder's and with each of the map's sessions' ``cameras`` (each once, at its own
    size), where that leaves out enough of the encoder's frame
    (:func:`models.views.narrower_view`). Empty for a map and a query of the encoder's camera."""
    size = (CANONICAL_CAMERA.width, CANONICAL_CAMERA.height)
    own = common_view(CANONICAL_CAMERA, query_camera.scaled(*size))
    views: dict[tuple[float, ...], Intrinsics] = {}
    for camera in [query_camera, *cameras]:
        view = narrower_view(common_view(own, camera.scaled(*size)))
        if view is not None:
            views.setdefault(view_key(0, "", view)[2], view)
    return list(views.values())


@dataclass(frozen=True)
class ViewSnapshot:
    """The keyframes a view is to hold: ids ascending, each keyframe's session, and each
    session's camera at its own size (what ``KeyframePoseCache`` holds of a map)."""

    ids: np.ndarray
    sessions: np.ndarray
    cameras: Mapping[int, tuple[Intrinsics, float | None]]


@dataclass
class LensView:
    """One map's keyframes embedded through one view (ids ascending, rows alike).

    ``ids``, ``embeddings`` and ``sq_norms`` (each row's squared norm, for the search) are the
    first rows of buffers with room to grow. A catch-up appends (keyframe ids only grow) into
    the room, so it copies only the new rows, and an index taken of the arrays before it still
    sees the rows it was taken with; only a full buffer, or ids that arrive out of order, copy
    everything.
    """

    key: ViewKey
    camera: Intrinsics
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    embeddings: np.ndarray | None = None
    sq_norms: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    ready: bool = False
    built_s: float = 0.0
    # the searchable form last taken of it: (its ids array, the snapshot, the distribution's rows,
    # the search index, the distribution's index); a new ids array or snapshot makes it again
    taken: tuple[np.ndarray, KeyframeSet, int, BruteForceIndex, BruteForceIndex] | None = None
    _room: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def missing(self, ids: np.ndarray) -> np.ndarray:
        """Those of ``ids`` that the view does not hold yet."""
        return ids[~np.isin(ids, self.ids, assume_unique=True)]

    def add(self, ids: np.ndarray, embeddings: np.ndarray) -> None:
        ids = np.asarray(ids, np.int64)
        keep = ~np.isin(ids, self.ids)
        if not keep.any():
            return
        order = np.argsort(ids[keep], kind="stable")
        new_ids = ids[keep][order]
        new = np.ascontiguousarray(np.asarray(embeddings, dtype=np.float32)[keep][order])
        norms = squared_norms(new)
        n, k = len(self.ids), len(new_ids)
        room = self._room
        if room is not None and self.embeddings is not None and new_ids[0] > self.ids[-1] and n + k <= len(room[0]):
            room[0][n : n + k], room[1][n : n + k], room[2][n : n + k] = new_ids, new, norms
            self._show(n + k)
            return
        if self.embeddings is None:
            all_ids, rows, all_norms = new_ids, new, norms
        else:
            all_ids = np.concatenate([self.ids, new_ids])
            rows, all_norms = np.concatenate([self.embeddings, new]), np.concatenate([self.sq_norms, norms])
            if new_ids[0] < self.ids[-1]:  # out of order: merged by id
                by_id = np.argsort(all_ids, kind="stable")
                all_ids, rows, all_norms = all_ids[by_id], rows[by_id], all_norms[by_id]
        size = max(2 * len(all_ids), 64)
        self._room = (
            np.empty(size, np.int64),
            np.empty((size, rows.shape[1]), np.float32),
            np.empty(size, np.float64),
        )
        self._room[0][: len(all_ids)], self._room[1][: len(all_ids)], self._room[2][: len(all_ids)] = (
            all_ids,
            rows,
            all_norms,
        )
        self._show(len(all_ids))

    def _show(self, n: int) -> None:
        """The first ``n`` rows of the buffers as the view's arrays (new array objects, so that
        :meth:`LensViews._taken` sees that the view changed)."""
        assert self._room is not None
        self.ids, self.embeddings, self.sq_norms = self._room[0][:n], self._room[1][:n], self._room[2][:n]


class ViewIndex:
    """A :class:`LensView`'s ids (N,) and embeddings (N, D), as they were when it was taken,
    as ``models.reloc.EmbeddingIndex``, answering only the keyframes of the query's pose snapshot
    (``known``), as the map's FAISS adapter does. One per query, for its timing; the
    indexes it searches are shared (:meth:`parts`)."""

    def __init__(self, search: BruteForceIndex, distribution: BruteForceIndex) -> None:
        self._search = search
        self._distribution = distribution
        self.seconds = 0.0

    @classmethod
    def of(
        cls,
        ids: np.ndarray,
        embeddings: np.ndarray,
        known: KeyframeSet,
        distribution_rows: int,
        sq_norms: np.ndarray | None = None,
    ) -> ViewIndex:
        return cls(*cls.parts(ids, embeddings, known, distribution_rows, sq_norms))

    @staticmethod
    def parts(
        ids: np.ndarray,
        embeddings: np.ndarray,
        known: KeyframeSet,
        distribution_rows: int,
        sq_norms: np.ndarray | None = None,
    ) -> tuple[BruteForceIndex, BruteForceIndex]:
        """The search over the keyframes ``known`` holds, and the outlier test's distribution
        over an even stride of at most ``distribution_rows`` of them, as the map's index gives it.
        ``sq_norms`` are the rows' squared norms where the caller keeps them. Where the snapshot
        holds every keyframe of the view (as it does but for deletions and keyframes newer than
        it), the search is over the arrays as they are, with no copy."""
        if sq_norms is None:
            sq_norms = squared_norms(embeddings)
        keep = known.has(ids)
        if not keep.all():
            ids, embeddings, sq_norms = ids[keep], embeddings[keep], sq_norms[keep]
        search = BruteForceIndex(embeddings, ids, sq_norms)
        if not len(ids):
            return search, search
        rows = np.linspace(0, len(ids) - 1, min(len(ids), distribution_rows)).round().astype(np.int64)
        return search, BruteForceIndex(embeddings[rows], ids[rows], sq_norms[rows])

    def __len__(self) -> int:
        return len(self._search)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        try:
            return self._search.search(queries, k)
        finally:
            self.seconds += time.perf_counter() - t0

    def distances_to_all(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        try:
            return self._distribution.distances_to_all(query)
        finally:
            self.seconds += time.perf_counter() - t0


@dataclass
class ViewStats:
    """What the views have done since start, for /metrics."""

    builds: int = 0
    keyframes_embedded: int = 0
    build_seconds: float = 0.0
    queries: dict[str, int] = field(default_factory=dict)  # "view" / "pending" -> count, per view asked


class LensViews:
    """The views of this process's maps (the module's docstring says what happens when)."""

    def __init__(self, *, capacity: int, catch_up_max: int = 64) -> None:
        self.capacity = max(0, int(capacity))
        self.catch_up_max = int(catch_up_max)
        self.stats = ViewStats()
        self._views: OrderedDict[ViewKey, LensView] = OrderedDict()
        self._lock = threading.Lock()
        self._queue: OrderedDict[ViewKey, tuple[Services, ViewSnapshot]] = OrderedDict()
        self._wake = threading.Condition(self._lock)
        self._builder: threading.Thread | None = None
        self._building = False
        self._closing = False

    @property
    def enabled(self) -> bool:
        return self.capacity > 0

    def index(
        self,
        services: Services,
        *,
        map_id: int,
        encoder_version: str,
        view: Intrinsics,
        snapshot: ViewSnapshot,
        known: KeyframeSet,
    ) -> ViewIndex | None:
        """The map's keyframes in ``view`` as an index over ``known``, or None while the view is
        being built (or caught up past ``catch_up_max``); a None queues the work."""
        if not self.enabled:
            return None
        key = view_key(map_id, encoder_version, view)
        with self._lock:
            held = self._views.get(key)
            if held is not None:
                self._views.move_to_end(key)
            ready = held is not None and held.ready
        if held is None or not ready:
            self._enqueue(key, services, snapshot, view)
            self._count("pending")
            return None
        with self._lock:
            missing = held.missing(snapshot.ids)
        if len(missing) > self.catch_up_max:
            self._enqueue(key, services, snapshot, view)
            self._count("pending")
            return None
        if len(missing):
            ids, emb = self._embed(services, map_id, encoder_version, view, snapshot, missing)
            with self._lock:
                held.add(ids, emb)
        taken = self._taken(held, known, services.settings.reloc_distribution_rows)
        self._count("view" if taken is not None else "pending")
        return taken

    def drop(self, map_id: int) -> None:
        """Forget a map's views (its deletion)."""
        with self._lock:
            for key in [k for k in self._views if k[0] == map_id]:
                del self._views[key]
            for key in [k for k in self._queue if k[0] == map_id]:
                del self._queue[key]

    def held(self) -> list[LensView]:
        with self._lock:
            return list(self._views.values())

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until no view is queued or being built (tests and benchmarks); False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._queue or self._building:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._wake.wait(min(left, 0.05))
        return True

    def close(self) -> None:
        with self._lock:
            self._closing = True
            self._queue.clear()
            self._wake.notify_all()
            builder = self._builder
        if builder is not None:
            builder.join(timeout=30)

    def _taken(self, view: LensView, known: KeyframeSet, distribution_rows: int) -> ViewIndex | None:
        """The view as an index: its ids and embeddings read together, under the lock that
        :meth:`LensView.add` swaps them under; None while it holds no keyframe (all of the
        snapshot's deleted before they were read)."""
        with self._lock:
            ids, embeddings, norms, taken = view.ids, view.embeddings, view.sq_norms, view.taken
        if embeddings is None or not len(ids):
            return None
        # taking it costs about as much as the retrieval in a large view (3 ms at 100k keyframes,
        # with the kept norms and no copy; 33 ms before, BENCHMARKS §12f), so it is made again only
        # when the view or the snapshot changed
        if taken is not None and taken[0] is ids and taken[1] is known and taken[2] == distribution_rows:
            return ViewIndex(taken[3], taken[4])
        search, distribution = ViewIndex.parts(ids, embeddings, known, distribution_rows, norms)
        with self._lock:
            if view.ids is ids:
                view.taken = (ids, known, distribution_rows, search, distribution)
        return ViewIndex(search, distribution)

    # ------------------------------------------------------------------ building

    def _count(self, outcome: str) -> None:
        with self._lock:
            self.stats.queries[outcome] = self.stats.queries.get(outcome, 0) + 1

    def _enqueue(self, key: ViewKey, services: Services, snapshot: ViewSnapshot, view: Intrinsics) -> None:
        with self._lock:
            if self._closing:
                return
            if key not in self._views:
                self._views[key] = LensView(key=key, camera=view)
                while len(self._views) > self.capacity:
                    gone, _ = self._views.popitem(last=False)
                    self._queue.pop(gone, None)
            self._queue[key] = (services, snapshot)  # the newest snapshot wins
            if self._builder is None or not self._builder.is_alive():
                self._builder = threading.Thread(target=self._run, name="atdn-lens-views", daemon=True)
                self._builder.start()
            self._wake.notify_all()

    def _run(self) -> None:
        while True:
            with self._lock:
                while not self._queue and not self._closing:
                    self._wake.wait()
                if self._closing:
                    return
                key, (services, snapshot) = self._queue.popitem(last=False)
                view = self._views.get(key)
                self._building = view is not None
            if view is None:  # pushed out by newer views before its turn
                continue
            try:
                self._build(services, view, snapshot)
            except Exception:  # the view stays unready; the next query queues it again
                log.exception("building lens view %s failed", key)
            finally:
                with self._lock:
                    self._building = False
                    self._wake.notify_all()

    def _build(self, services: Services, view: LensView, snapshot: ViewSnapshot) -> None:
        t0 = time.perf_counter()
        map_id, version, _ = view.key
        with self._lock:
            missing = view.missing(snapshot.ids)
        for start in range(0, len(missing), BUILD_BATCH * 4):
            with self._lock:
                if self._closing or self._views.get(view.key) is not view:
                    return
            part = missing[start : start + BUILD_BATCH * 4]
            ids, emb = self._embed(services, map_id, version, view.camera, snapshot, part)
            with self._lock:
                view.add(ids, emb)
        with self._lock:
            view.ready = True
            view.built_s += time.perf_counter() - t0
            self.stats.builds += 1
            self.stats.build_seconds += time.perf_counter() - t0
        log.info("lens view of map %d built: %d keyframes in %.1f s", map_id, len(view.ids), time.perf_counter() - t0)

    def _embed(
        self, services: Services, map_id: int, version: str, view: Intrinsics, snapshot: ViewSnapshot, ids: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Read, resample and embed the given keyframes: (ids found, embeddings)."""
        width, height = services.pipeline.image_size
        with services.sessions() as db:
            rows = list(repo.keyframe_images_of(db, map_id=map_id, ids=ids.tolist()))
        if not rows:
            return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
        found = np.array([kid for kid, _ in rows], np.int64)
        images = np.stack([decode_image(jpeg, name=f"keyframe {kid}", max_pixels=width * height) for kid, jpeg in rows])
        session_of = snapshot.sessions[np.searchsorted(snapshot.ids, found)]
        out: list[np.ndarray] = []
        order: list[np.ndarray] = []
        # each session's keyframes through their own camera into the view
        for session_id in np.unique(session_of):
            rows_of = np.flatnonzero(session_of == session_id)
            camera = _session_camera(snapshot.cameras, int(session_id), width, height)
            # as taken, not turned back by their mount, as the query in the view is
            for s in range(0, len(rows_of), BUILD_BATCH):
                part = rows_of[s : s + BUILD_BATCH]
                out.append(services.pipeline.embed(images[part], version, camera=camera, view=view))
                order.append(part)
        emb = np.concatenate(out)[np.argsort(np.concatenate(order))]
        with self._lock:
            self.stats.keyframes_embedded += len(found)
        return found, emb


def _session_camera(
    cameras: Mapping[int, tuple[Intrinsics, float | None]], session_id: int, width: int, height: int
) -> Intrinsics | None:
    known = cameras.get(session_id)
    return None if known is None else known[0].scaled(width, height)
