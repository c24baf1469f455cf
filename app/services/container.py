"""What the service holds for its lifetime: settings, database, indexes, the vision pipeline.

``build_services`` runs the migrations (the service owns its schema at start, as the FastAPI
template's prestart does), opens the database, and wires the FAISS index manager and the
pipeline. One ``Services`` per process; the HTTP layer keeps it on ``app.state``.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.core.config import Settings
from app.db import migrate
from app.db.engine import engine_from_settings, session_factory
from app.index.manager import IndexManager
from app.services.activity import UploadActivity
from app.services.images import DecodedImages
from app.services.lens_views import LensViews
from app.services.pipeline import DEFAULT_WEIGHTS_DIR, Pipeline
from models.keyframes import KeyframeConfig


@dataclass
class Counters:
    """What the service has done since start, for /metrics (plain numbers: no metrics library here)."""

    frames_ingested: int = 0
    keyframes_added: int = 0
    relocalizations: dict[str, int] = field(default_factory=dict)  # outcome -> count
    places_verified: int = 0  # candidate places whose pair a query measured
    answers_moved: int = 0  # answers the geometry moved off the embedding's best match
    pairs_equalized: int = 0  # query pairs whose correspondences came from equalized images
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def ingested(self, frames: int, keyframes: int) -> None:
        with self._lock:
            self.frames_ingested += frames
            self.keyframes_added += keyframes

    def relocalized(
        self, outcome: str, places_verified: int = 0, moved: bool = False, pairs_equalized: int = 0
    ) -> None:
        with self._lock:
            self.relocalizations[outcome] = self.relocalizations.get(outcome, 0) + 1
            self.places_verified += places_verified
            self.answers_moved += int(moved)
            self.pairs_equalized += pairs_equalized


@dataclass
class Services:
    settings: Settings
    engine: Engine
    sessions: sessionmaker[Session]
    index: IndexManager
    pipeline: Pipeline
    # keyframes added per map since its index was last saved
    unsaved: dict[int, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    # set after an ingest commits keyframes: wakes the in-process map-building worker
    worker_wake: threading.Event = field(default_factory=threading.Event)
    counters: Counters = field(default_factory=Counters)
    # this process's uploads in flight: the in-process worker gives way to them
    activity: UploadActivity = field(default_factory=UploadActivity)
    # keyframe images decoded, for relocalization's refinement and the loop verification
    keyframe_images: DecodedImages = field(default_factory=lambda: DecodedImages(0))
    # the maps' keyframes embedded through narrow query lenses' views, built in the background
    lens_views: LensViews = field(default_factory=lambda: LensViews(capacity=0))
    # maps whose index is due a save, for the saver thread (started on the first one)
    _save_due: set[int] = field(default_factory=set, repr=False)
    _save_wake: threading.Event = field(default_factory=threading.Event, repr=False)
    _saver: threading.Thread | None = field(default=None, repr=False)
    _closing: bool = field(default=False, repr=False)

    @property
    def database_kind(self) -> str:
        return "postgresql" if self.engine.dialect.name == "postgresql" else "sqlite"

    def note_added(self, map_id: int, count: int) -> None:
        """Count new keyframes of a map; every ``index_save_every`` of them its index is saved,
        by a background thread: serialising grows with the map (1.4 s at 100k keyframes,
        bench.cost_curves), and the upload that crossed the line should not wait for it."""
        with self.lock:
            self.unsaved[map_id] = self.unsaved.get(map_id, 0) + count
            if self.unsaved[map_id] < self.settings.index_save_every or self._closing:
                return
            self.unsaved[map_id] = 0
            self._save_due.add(map_id)
            if self._saver is None:
                self._saver = threading.Thread(target=self._save_loop, name="index-saver", daemon=True)
                self._saver.start()
        self._save_wake.set()

    def _save_loop(self) -> None:
        while True:
            self._save_wake.wait()
            with self.lock:
                self._save_wake.clear()
                due, self._save_due = self._save_due, set()
                closing = self._closing
            for map_id in sorted(due):
                self.index.save(map_id)
            if closing:
                return

    def close(self) -> None:
        """Persist every index (the database stays the truth; this only saves catch-up work)."""
        with self.lock:
            self._closing = True
            saver = self._saver
        if saver is not None:
            self._save_wake.set()
            saver.join()
        self.lens_views.close()
        self.index.save_all()
        self.engine.dispose()


def build_pipeline(settings: Settings) -> Pipeline:
    return Pipeline(
        data_dir=settings.data_dir,
        vo_weights=settings.vo_weights or DEFAULT_WEIGHTS_DIR / "vo.pt",
        mapper_weights=settings.mapper_weights or DEFAULT_WEIGHTS_DIR / "mapper.pt",
        vo_mode=settings.vo_mode,
        vo_flow=settings.vo_flow,
        vo_warp_refine=settings.vo_warp_refine,
        vo_settle_road=settings.vo_settle_road,
        vo_reject_moving=settings.vo_reject_moving,
        camera_height_m=settings.camera_height_m,
        keyframes=KeyframeConfig(
            min_translation_m=settings.keyframe_min_translation_m,
            min_rotation_deg=settings.keyframe_min_rotation_deg,
        ),
        device=settings.device,
    )


def build_services(settings: Settings, pipeline: Pipeline | None = None) -> Services:
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    if settings.migrate_on_start:
        migrate.upgrade(settings.effective_database_url)
    engine = engine_from_settings(settings)
    factory = session_factory(engine)
    pipe = pipeline or build_pipeline(settings)
    pipe.load()
    return Services(
        settings=settings,
        engine=engine,
        sessions=factory,
        index=IndexManager.from_settings(settings, factory),
        pipeline=pipe,
        keyframe_images=DecodedImages(settings.keyframe_image_cache),
        lens_views=LensViews(capacity=settings.lens_views),
    )
