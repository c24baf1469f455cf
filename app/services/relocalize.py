"""Relocalization: "where was this image taken?" against one map (the paper's §3.1).

* ``loose`` (default, the paper's experiments): the query's embedding is searched in the
  map's FAISS index, the best match is tested against the distribution of distances to the
  rest of the map (Fig. 6), and its pose is refined by VO between the keyframe image and the
  query: ``T_map_query = T_map_keyframe · T_rel``.
* ``tight``: a small MLP regresses the pose from the embedding. The map-building worker trains
  it per map on the map's keyframes when it is idle, again once the map has grown by
  ``HEAD_RETRAIN_GROWTH``; the head is kept on disk under ``<data_dir>/heads``, and a query
  before the first one is trained gets 409 ``head_not_ready``.

The map's keyframe poses are kept in memory per map (they are what the outlier test and
the candidates need), caught up from the database by keyframe id like the FAISS index.
"""

from __future__ import annotations

import dataclasses
import functools
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.core.errors import HeadNotReady, InvalidInput, NotFound
from app.db import repositories as repo
from app.services.container import Services
from app.services.images import decode_image
from app.services.lens_views import ViewIndex, ViewSnapshot, lens_views_for
from app.services.maps import decoded_keyframe_image, pose12
from app.services.pipeline import resize_for_network
from models.data.kitti import Intrinsics
from models.errors import StoppedError, WeightsError
from models.geometry import to_homogeneous
from models.reloc import (
    RELOC_HEAD_FORMAT,
    KeyframeSet,
    LooseRelocConfig,
    PairMotion,
    RelocHead,
    load_reloc_head,
    relocalize_loose,
    relocalize_tight,
    save_reloc_head,
)
from models.views import is_canonical, narrower_view, same_camera

HEAD_RETRAIN_GROWTH = 0.1
MAX_K = 100
# RelocResult.method -> the answer's ``refinement``: what refined the keyframe's pose
REFINEMENTS = {
    "loose+vo": "pair",
    "loose+two-view": "two-keyframes",
    "loose+rotation": "rotation",
    "loose": "none",
    "tight": "none",
}


class _FaissAdapter:
    """The map's FAISS index as ``models.reloc.EmbeddingIndex`` (which wants plain L2 distances).

    Only keyframes of the query's pose snapshot (``known``) are answered: an ingest that
    commits between the snapshot and the search adds ids the snapshot has no pose for, and
    they are left out (padded with -1, as FAISS pads missing neighbours) rather than failing.
    """

    def __init__(self, services: Services, map_id: int, known: KeyframeSet) -> None:
        self.services = services
        self.map_id = map_id
        self.known = known
        self.seconds = 0.0  # time spent inside FAISS, for the Server-Timing header

    def _is_known(self, ids: np.ndarray) -> np.ndarray:
        return self.known.has(ids)

    def __len__(self) -> int:
        idx = self.services.index.index(self.map_id)
        return 0 if idx is None else idx.ntotal

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        # ask for as many more as the index holds keyframes the snapshot lacks, then drop those
        extra = max(0, len(self) - len(self.known))
        d2, ids = self.services.index.search(self.map_id, queries, k + extra)
        self.seconds += time.perf_counter() - t0
        d = np.sqrt(np.maximum(d2, 0.0)).astype(np.float32)
        if extra or ((ids >= 0) & ~self._is_known(ids)).any():
            unknown = (ids < 0) | ~self._is_known(ids)
            order = np.argsort(unknown, axis=1, kind="stable")  # known ones first, in rank order
            ids = np.take_along_axis(np.where(unknown, -1, ids), order, 1)[:, :k]
            d = np.take_along_axis(np.where(unknown, np.inf, d), order, 1)[:, :k]
        return d, ids

    def distances_to_all(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        d2, ids = self.services.index.distances_to_all(
            self.map_id, np.asarray(query)[None], self.services.settings.reloc_distribution_rows
        )
        self.seconds += time.perf_counter() - t0
        keep = self._is_known(ids)
        return np.sqrt(np.maximum(d2[0][keep], 0.0)).astype(np.float32), ids[keep]


@dataclass
class _MapPoses:
    ids: np.ndarray  # (N,) int64 ascending
    poses: np.ndarray  # (N, 4, 4)
    sessions: np.ndarray  # (N,) int64
    revision: int = -1
    aligned: dict[int, bool] = field(default_factory=dict)  # session id -> aligned
    # session id -> its camera at its own size and its mount height (None: the default)
    cameras: dict[int, tuple[Intrinsics, float | None]] = field(default_factory=dict)
    # session id -> how its camera is turned on its car (R_car_camera), for the sessions not straight ahead
    mounts: dict[int, np.ndarray] = field(default_factory=dict)
    # the same keyframes as relocalize_loose reads them, built once per refresh: building it
    # sorts and checks every id, 16 ms a query at a million keyframes (bench.cost_curves)
    keyframes: KeyframeSet | None = None
    # the sessions' cameras, each once, for the lens views (a fleet's map has a session a
    # drive and a handful of cameras); built on first use
    lenses: list[Intrinsics] | None = None
    # session id -> its keyframes here, counted as they come (a full count at a million
    # keyframes would cost each refresh tens of ms)
    keyframe_counts: dict[int, int] = field(default_factory=dict)

    @property
    def usual_session(self) -> int | None:
        """The session with the most keyframes: a query that says nothing of its turn is
        embedded turned as this session's camera is first, most often the turn it ends with."""
        return max(self.keyframe_counts, key=self.keyframe_counts.__getitem__) if self.keyframe_counts else None

    def distinct_cameras(self) -> list[Intrinsics]:
        if self.lenses is None:
            seen: dict[tuple[float, ...], Intrinsics] = {}
            for camera, _ in self.cameras.values():
                seen.setdefault((camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height), camera)
            self.lenses = list(seen.values())
        return self.lenses


class KeyframePoseCache:
    """Keyframe poses per map, in memory, caught up from the database by id.

    A pose-graph optimisation rewrites poses below the high-water mark, so the cache also
    keeps the map's ``revision`` and reloads the map whole when the database's has moved on
    (the worker may be another process: the revision is the signal, not a call).
    """

    def __init__(self) -> None:
        self._maps: dict[int, _MapPoses] = {}
        self._lock = threading.Lock()

    def keyframes(self, services: Services, map_id: int, revision: int) -> tuple[_MapPoses, KeyframeSet]:
        """The map's poses (as :meth:`get`) and, once per refresh, their ``KeyframeSet``, whose
        images are read from the database on demand."""
        cur = self.get(services, map_id, revision)
        with self._lock:
            if cur.keyframes is None:
                cur.keyframes = KeyframeSet(
                    poses=cur.poses, ids=cur.ids, images=functools.partial(decoded_keyframe_image, services)
                )
            return cur, cur.keyframes

    def get(self, services: Services, map_id: int, revision: int) -> _MapPoses:
        empty = _MapPoses(np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros(0, np.int64))
        with self._lock:
            cur = self._maps.get(map_id)
            if cur is None or cur.revision != revision:
                cur = dataclasses.replace(empty, revision=revision)
            after = int(cur.ids[-1]) if len(cur.ids) else -1
            with services.sessions() as db:
                rows = repo.keyframe_poses_after(db, map_id=map_id, after_id=after)
                aligned, cameras, mounts = cur.aligned, cur.cameras, cur.mounts
                if len(rows.ids) or not cur.aligned:
                    sessions = repo.list_sessions(db, map_id=map_id)
                    aligned = {s.id: bool(s.aligned) for s in sessions}
                    cameras = {
                        s.id: (Intrinsics(s.fx, s.fy, s.cx, s.cy, s.width, s.height), s.mount_height_m)
                        for s in sessions
                    }
                    mounts = {s.id: r for s in sessions if (r := s.mount_rotation) is not None}
            if len(rows.ids) or aligned is not cur.aligned:
                counts = dict(cur.keyframe_counts)
                for sid, n in zip(*np.unique(rows.session_ids, return_counts=True), strict=True):
                    counts[int(sid)] = counts.get(int(sid), 0) + int(n)
                cur = _MapPoses(
                    np.concatenate([cur.ids, rows.ids]),
                    np.concatenate([cur.poses, to_homogeneous(rows.poses)]),
                    np.concatenate([cur.sessions, rows.session_ids]),
                    revision,
                    aligned,
                    cameras,
                    mounts,
                    keyframe_counts=counts,
                )
            self._maps[map_id] = cur
            return cur

    def revisions(self) -> dict[int, int]:
        """The maps held, each with the revision its poses are of (for ``ReplicaSync``)."""
        with self._lock:
            return {map_id: cur.revision for map_id, cur in self._maps.items()}

    def drop(self, map_id: int) -> None:
        with self._lock:
            self._maps.pop(map_id, None)


@dataclass(frozen=True)
class HeadFile:
    """One stored head: its file, the keyframes it was trained on and the map revision they
    had (``map_<id>_<encoder>_f<format>_r<revision>_k<keyframes>.pt``)."""

    path: Path
    keyframes: int
    revision: int

    @classmethod
    def parse(cls, path: Path) -> HeadFile | None:
        try:
            rev, count = path.stem.rsplit("_", 2)[1:]
            if rev[0] != "r" or count[0] != "k":
                return None
            return cls(path, int(count[1:]), int(rev[1:]))
        except (ValueError, IndexError):
            return None


class RelocHeads:
    """Per-map tight-coupling heads: trained by the map-building worker (``train``), off the
    request path, kept on disk as :class:`HeadFile` names; queries load the newest one
    (``get``) and never train. The format is in the name so that a head of an older format
    (``models.reloc.RELOC_HEAD_FORMAT``) counts as none, and the map's revision so that a head
    trained before an optimisation moved the poses is retrained: the worker trains a new one,
    which replaces it."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._heads: dict[int, tuple[Path, RelocHead]] = {}
        self._lock = threading.Lock()
        self._map_locks: dict[int, threading.Lock] = {}

    def _map_lock(self, map_id: int) -> threading.Lock:
        with self._lock:
            return self._map_locks.setdefault(map_id, threading.Lock())

    def _name(self, map_id: int, encoder_version: str, revision: int, keyframes: int) -> Path:
        return (
            self.folder
            / f"map_{int(map_id)}_{encoder_version}_f{RELOC_HEAD_FORMAT}_r{int(revision)}_k{int(keyframes)}.pt"
        )

    def newest(self, map_id: int, encoder_version: str) -> HeadFile | None:
        """The newest head of a map and encoder in this format: the latest revision, then the most keyframes."""
        found = [
            h
            for path in self.folder.glob(f"map_{int(map_id)}_{encoder_version}_f{RELOC_HEAD_FORMAT}_r*_k*.pt")
            if (h := HeadFile.parse(path)) is not None
        ]
        return max(found, key=lambda h: (h.revision, h.keyframes), default=None)

    def get(self, services: Services, map_id: int, encoder_version: str) -> RelocHead:
        """The map's newest head. Raises HeadNotReady until the worker has trained one."""
        found = self.newest(map_id, encoder_version)
        if found is None:
            raise HeadNotReady(
                f"map {map_id} has no tight-coupling head yet: the map-building worker trains it when "
                "it is idle; use method=loose meanwhile"
            )
        with self._map_lock(map_id):
            cached = self._heads.get(map_id)
            if cached is None or cached[0] != found.path:
                cached = (found.path, load_reloc_head(found.path))
                self._heads[map_id] = cached
            return cached[1]

    def train(
        self,
        services: Services,
        map_id: int,
        encoder_version: str,
        should_stop: Callable[[], bool] | None = None,
    ) -> Path | None:
        """Train the map's head if it has none, has grown by ``HEAD_RETRAIN_GROWTH`` since, or
        was trained at an earlier revision of the map; returns the new file, or None when the
        newest one still serves (the worker's call) or when ``should_stop`` said to stop first
        (then nothing is written)."""
        from models.train.reloc_head import train_reloc_head

        with self._map_lock(map_id):
            with services.sessions() as db:
                stats = repo.keyframe_stats(db, map_id=map_id, encoder_version=encoder_version)
                revision = int(repo.get_map(db, map_id=map_id).revision)
            found = self.newest(map_id, encoder_version)
            if stats.count < 2 or (
                found is not None
                and found.revision == revision
                and stats.count <= found.keyframes * (1 + HEAD_RETRAIN_GROWTH)
            ):
                return None
            # one snapshot: the poses must be of the revision the file name will say
            with services.sessions() as db:
                revision = int(repo.get_map(db, map_id=map_id).revision)
                vec = repo.keyframes_after(db, map_id=map_id, after_id=-1, limit=10**9, encoder_version=encoder_version)
                poses = repo.keyframe_poses_after(db, map_id=map_id, after_id=-1)
            order = np.searchsorted(poses.ids, vec.ids)
            try:
                head = train_reloc_head(vec.embeddings, to_homogeneous(poses.poses[order]), should_stop=should_stop)
            except StoppedError:
                return None
            # the encoder version goes with the head: relocalize_tight refuses other embeddings
            head.metadata = {**head.metadata, "mapper_version": encoder_version, "map_revision": revision}
            return self._store(map_id, encoder_version, revision, len(vec), lambda tmp: save_reloc_head(head, tmp))

    def _store(
        self, map_id: int, encoder_version: str, revision: int, keyframes: int, write: Callable[[Path], Any]
    ) -> Path:
        path = self._name(map_id, encoder_version, revision, keyframes)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        write(tmp)
        tmp.replace(path)  # a query never loads a half-written head
        for old in self.folder.glob(f"map_{int(map_id)}_*.pt"):  # older heads, or of an older format
            if old != path:
                old.unlink(missing_ok=True)
        return path

    def current(self, map_id: int, encoder_version: str, revision: int) -> HeadFile | None:
        """The head a bundle of the map at ``revision`` carries: the newest, if trained at that revision."""
        found = self.newest(map_id, encoder_version)
        return found if found is not None and found.revision == revision else None

    def install(self, map_id: int, encoder_version: str, revision: int, data: bytes) -> Path:
        """Store a head that came with a bundle as the map's; WeightsError if it is not a head of
        this format trained on ``encoder_version``."""
        with tempfile.TemporaryDirectory() as tmp:
            probe = Path(tmp) / "head.pt"
            probe.write_bytes(data)
            head = load_reloc_head(probe)
        if head.metadata.get("mapper_version") != encoder_version:
            raise WeightsError(
                f"the head was trained on mapper {head.metadata.get('mapper_version')!r}, not {encoder_version}"
            )
        keyframes = int(head.metadata.get("keyframes", 0))
        with self._map_lock(map_id):
            return self._store(map_id, encoder_version, revision, keyframes, lambda t: t.write_bytes(data))

    def drop(self, map_id: int) -> None:
        with self._lock:
            self._heads.pop(map_id, None)
        for p in self.folder.glob(f"map_{int(map_id)}_*.pt"):
            p.unlink(missing_ok=True)


def heads_of(services: Services) -> RelocHeads:
    """The heads folder of a service, for callers that store or remove heads (the worker,
    bundles, map deletion); queries use the app's one :class:`RelocHeads`, which caches them."""
    return RelocHeads(services.settings.data_dir / "heads")


# turns closer than this (degrees) embed a query alike: a second embedding is not worth it
_SAME_TURN_DEG = 0.5


def _same_turn(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Whether two turns (R_car_camera; None: straight ahead) differ by under ``_SAME_TURN_DEG``."""
    ra, rb = np.eye(3) if a is None else a, np.eye(3) if b is None else b
    cos = (np.trace(ra.T @ rb) - 1.0) / 2.0
    return bool(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < _SAME_TURN_DEG)


def relocalize(
    services: Services,
    *,
    map_id: int,
    image: bytes,
    filename: str = "image",
    k: int = 5,
    method: str = "loose",
    camera: Intrinsics | None = None,
    pose_cache: KeyframePoseCache,
    heads: RelocHeads,
    mount: np.ndarray | None = None,
) -> tuple[dict[str, Any], dict[str, float]]:
    """Answer one relocalization query: (the body of ``POST /v1/maps/{id}/relocalize``, stage ms).

    ``camera`` (the query's intrinsics) and ``mount`` (how its camera is turned on its car,
    R_car_camera; the identity declares it straight ahead) default to those of the nearest
    keyframe's session. A camera given without a turn takes the turn of the nearest keyframe's
    session that has the same camera (of the 8 nearest), as the same model of vehicle would be
    turned; where none has, it is taken as straight ahead.

    The stage timings (decode, embed, faiss, vo, total) become the response's Server-Timing.
    """
    t_start = time.perf_counter()
    if method not in ("loose", "tight"):
        raise InvalidInput(f"method must be 'loose' or 'tight', got {method!r}")
    if not 1 <= k <= MAX_K:
        raise InvalidInput(f"k must lie in 1..{MAX_K}, got {k}")
    pipeline = services.pipeline
    rgb = decode_image(image, name=filename, max_pixels=services.settings.max_image_pixels)
    t_decoded = time.perf_counter()
    with services.sessions() as db:
        map_row = repo.get_map(db, map_id=map_id)
        version = map_row.encoder_version
        revision = int(map_row.revision)
    kf, keyframes = pose_cache.keyframes(services, map_id, revision)
    if len(kf.ids) == 0:
        raise NotFound(f"map {map_id} has no keyframes to relocalize against")
    net_size = pipeline.image_size
    query = resize_for_network([rgb], net_size)[0]
    t_embed = time.perf_counter()
    given_camera = None if camera is None else camera.scaled(*net_size)
    first_mount = mount
    if mount is None and kf.usual_session is not None:
        # turned as the map's usual session's camera is, where it may be the query's, so that the
        # turn the nearest keyframe's session gives below most often needs no second embedding
        usual = kf.cameras.get(kf.usual_session)
        if given_camera is None or (usual is not None and same_camera(usual[0].scaled(*net_size), given_camera)):
            first_mount = kf.mounts.get(kf.usual_session)
    embedding = pipeline.embed(query[None], version, camera=given_camera, mount=first_mount)[0]
    t_embed = time.perf_counter() - t_embed
    index = _FaissAdapter(services, map_id, keyframes)
    vo_seconds = [0.0]
    equalized_pairs = [0]  # the pairs that found their correspondences only on equalized images

    def session_of(keyframe_id: int) -> int:
        return int(kf.sessions[int(np.searchsorted(kf.ids, keyframe_id))])

    def session_camera(keyframe_id: int) -> tuple[Intrinsics, float]:
        """The camera (at the network's size) and mount height of the session a keyframe is of."""
        session_id = session_of(keyframe_id)
        known = kf.cameras.get(session_id)
        if known is None:  # not in the snapshot's list (it cannot lag its keyframes): ask the database
            with services.sessions() as db:
                s = repo.get_session(db, session_id=session_id)
            known = (Intrinsics(s.fx, s.fy, s.cx, s.cy, s.width, s.height), s.mount_height_m)
        cam, height = known
        return cam.scaled(*net_size), float(height or services.settings.camera_height_m)

    # the refinement needs the query's intrinsics, and the encoder its turn: as given, else
    # those of the nearest keyframe's session
    if camera is None or mount is None:
        _, nearest = index.search(embedding[None], 8)
        known = nearest[0][nearest[0] >= 0]
        if not len(known):
            raise NotFound(f"map {map_id} has no keyframes to relocalize against")
        query_camera = session_camera(int(known[0]))[0] if camera is None else camera.scaled(*net_size)
        if mount is None:
            alike = [int(i) for i in known if camera is None or same_camera(session_camera(int(i))[0], query_camera)]
            mount = kf.mounts.get(session_of(alike[0])) if alike else None
        if (camera is None and not is_canonical(query_camera)) or not _same_turn(mount, first_mount):
            # taken, as far as we know, with that session's camera or turn: seen through the encoder's
            t0 = time.perf_counter()
            embedding = pipeline.embed(query[None], version, camera=query_camera, mount=mount)[0]
            t_embed += time.perf_counter() - t0
    else:
        query_camera = camera.scaled(*net_size)
    # where the query or some of the map's keyframes come from a lens narrower than the
    # encoder's, it is matched in the view both see too, once built, and the match that stands
    # out the most is taken (not for the tight head, which regresses from the encoder camera's
    # embeddings)
    view_state = "encoder"
    in_view: ViewIndex | None = None
    views = (
        lens_views_for(query_camera, kf.distinct_cameras()) if method == "loose" and services.lens_views.enabled else []
    )
    if views:
        # (name, index, embedding): the map's own index where the query holds the encoder's view
        options: list[tuple[str, Any, np.ndarray]] = []
        if narrower_view(query_camera) is None:
            options.append(("encoder", index, embedding))
        for view in views:
            held = services.lens_views.index(
                services,
                map_id=map_id,
                encoder_version=version,
                view=view,
                snapshot=ViewSnapshot(kf.ids, kf.sessions, kf.cameras),
                known=keyframes,
            )
            if held is not None:
                t0 = time.perf_counter()
                # as taken: turned back, a turned narrow lens's frame gains a margin it never saw,
                # which cost more than the turn (BENCHMARKS §12g)
                options.append(("lens", held, pipeline.embed(query[None], version, camera=query_camera, view=view)[0]))
                t_embed += time.perf_counter() - t0
        if sum(name == "lens" for name, _, _ in options) < len(views):
            view_state = "pending"  # a view the query needs is still being built
        if len(options) > 1:
            # the retrieval alone in each, and the match that stands out the most; on a tie (a map
            # too small for the outlier test tells 0.5 everywhere) the view, which compares like
            # with like
            def standing(option: tuple[str, Any, np.ndarray]) -> tuple[float, bool]:
                found = relocalize_loose(keyframes, query_embedding=option[2], index=option[1])
                return -found.confidence, option[0] != "lens"

            options.sort(key=standing)
        if options:
            name, chosen, embedding = options[0]
            if name == "lens":
                in_view, view_state = chosen, "lens"

    def pair(keyframe_id: int, kf_image: np.ndarray, query_image: np.ndarray, *, equalized: bool = False) -> PairMotion:
        t0 = time.perf_counter()
        try:
            # the road plane is fitted under the keyframe's camera: its intrinsics and height
            kf_camera, kf_height = session_camera(keyframe_id)
            m = pipeline.pair_motion(kf_image, query_image, kf_camera, kf_height, query_camera, equalized=equalized)
            equalized_pairs[0] += int(m.equalized)
            return m
        finally:
            vo_seconds[0] += time.perf_counter() - t0

    result = relocalize_loose(
        keyframes,
        query_embedding=embedding,
        query_image=query,
        index=index if in_view is None else in_view,
        pair_motion_fn=pair if method == "loose" else None,
        conf=LooseRelocConfig(k=k, verify_places=services.settings.reloc_verify_places),
    )
    pose = result.pose
    if method == "tight":
        pose = relocalize_tight(heads.get(services, map_id, version), embedding, encoder_version=version)
    timings = {
        "decode": (t_decoded - t_start) * 1000,
        "embed": t_embed * 1000,
        "faiss": (index.seconds + (0.0 if in_view is None else in_view.seconds)) * 1000,
        "vo": vo_seconds[0] * 1000,
        "total": (time.perf_counter() - t_start) * 1000,
    }
    moved = bool(result.candidates) and result.keyframe_id != result.candidates[0][0]
    services.counters.relocalized(
        "outlier" if result.is_outlier else "match", result.places_verified, moved, equalized_pairs[0]
    )
    matched_session = None
    if result.keyframe_id is not None:
        matched_session = session_of(result.keyframe_id)
    return {
        "pose": pose12(pose),
        "keyframe_id": result.keyframe_id,
        "session_id": matched_session,
        # the pose is in the map frame only if the matched keyframe's session is aligned
        "aligned": bool(kf.aligned.get(matched_session, False)) if matched_session is not None else False,
        "distance": result.distance,
        "confidence": result.confidence,
        "is_outlier": result.is_outlier,
        "method": method,
        "refined": result.method in ("loose+vo", "loose+two-view"),
        "refinement": REFINEMENTS[result.method],
        "places_verified": result.places_verified,
        "view": view_state,
        "candidates": [{"keyframe_id": i, "distance": d, "pose": pose12(p)} for i, d, p in result.candidates],
    }, timings
