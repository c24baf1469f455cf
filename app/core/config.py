"""The service's one settings object, read from ``ATDN_*`` environment variables.

``get_settings()`` reads the environment once per process. Code that wants settings that do
not depend on the environment (tests, library callers) builds them with ``Settings.explicit``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

VOMode = Literal["net", "hybrid", "geometric"]  # models.vo.VO_MODES, spelt out so that no torch is imported


class Settings(BaseSettings):
    """Everything the service can be configured with. Each field is ``ATDN_<FIELD>`` in the env."""

    model_config = SettingsConfigDict(env_prefix="ATDN_", extra="ignore", frozen=True)

    data_dir: Path = Field(default=Path("./data"), description="Root of the SQLite file and FAISS indexes.")
    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL, e.g. postgresql+psycopg://user@host/db; None: SQLite under data_dir.",
    )
    sqlite_busy_timeout_ms: int = Field(default=5_000, ge=0, description="How long a SQLite writer waits.")
    require_postgres: bool = Field(
        default=False,
        description="A missing Postgres server is an error, not a skipped test or a SQLite fallback (CI).",
    )

    # FAISS (see app/index for why these defaults): exact search up to this many keyframes.
    index_flat_max: int = Field(default=20_000, ge=1, description="Above this many vectors a map uses HNSW.")
    hnsw_m: int = Field(default=32, ge=4, le=64, description="HNSW graph degree M (faiss: 4 to 64).")
    hnsw_ef_search: int = Field(default=128, ge=1, description="HNSW search breadth efSearch.")
    reloc_distribution_rows: int = Field(
        default=16_384,
        ge=256,
        description="Relocalization's outlier test reads the distances to at most this many keyframes of a map "
        "(an even stride past it), so a query's cost stays flat as the map grows.",
    )
    reloc_verify_places: int = Field(
        default=2,
        ge=0,
        le=8,
        description="Where a query's best match's pair tells nothing, or the match fails the outlier test and "
        "its pair is weak, the pairs of up to this many more candidate places are measured, and the place whose "
        "motion the most correspondences fit is answered (0: the best match alone).",
    )

    keyframe_image_cache: int = Field(
        default=256,
        ge=0,
        description="Keyframe images kept decoded in memory for relocalization's refinement and the loop "
        "verification (about 160 kB each at 416x128; 0: none).",
    )

    lens_views: int = Field(
        default=4,
        ge=0,
        description="Maps-and-lenses kept with every keyframe embedded through a narrower query lens's own view "
        "(one float32 embedding a keyframe each; 0: none, narrow lenses matched through the encoder's camera).",
    )

    max_upload_mb: int = Field(default=64, ge=1, description="Largest request body accepted, in MiB.")
    max_batch_frames: int = Field(default=64, ge=1, description="Most frames in one ingest batch.")
    max_image_pixels: int = Field(
        default=16_000_000, ge=1, description="Largest image (width x height) accepted, checked before decoding."
    )

    # The vision core (models/). Default weights ship in models/weights/.
    vo_weights: Path | None = Field(default=None, description="VO checkpoint; None: the bundled models/weights/vo.pt.")
    mapper_weights: Path | None = Field(
        default=None, description="Mapping-encoder checkpoint; None: the bundled models/weights/mapper.pt."
    )
    vo_mode: VOMode = Field(
        default="geometric", description="net: the regressor; hybrid/geometric: rotation (and direction) from E."
    )
    vo_flow: str | None = Field(
        default=None,
        description="Flow estimator of VO, e.g. dis-fine, dis-medium, farneback; None: dis-fine in hybrid and "
        "geometric mode (full-resolution DIS, the accurate one), the checkpoint's own flow in net mode.",
    )
    vo_warp_refine: bool = Field(
        default=True,
        description="geometric/hybrid: fit the rotation to the flow after one warp-and-residual pass, which "
        "takes out most of DIS's sub-pixel bias (r_err 13-43 % lower on two passes of the held-out route, the "
        "two-vehicle map 1.51 -> 0.97 m) for twice the flow's cost; the road's scale stays on the plain flow.",
    )
    vo_settle_road: bool = Field(
        default=True,
        description="geometric: pick the road plane's points again at the plane's own scale until it holds "
        "(models.epipolar.settled_scale), not once at the net's speed, which runs about 15 % long and then picks "
        "the lower bodies of parked cars; where settling moves the first pick by under 5 %, the first pick stands "
        "(its narrower band's fit is the better one on a clean road); false: once.",
    )
    vo_reject_moving: bool = Field(
        default=True,
        description="geometric/hybrid: leave out of the epipolar fit the points no static point could be "
        "(models.epipolar.moving_points: over 1 px off their epipolar line, or meeting behind the cameras), "
        "the moving cars and pedestrians that two views can tell; false: every consistent point, as before.",
    )
    camera_height_m: float = Field(
        default=1.65,
        gt=0,
        le=10,
        description="Camera height above the road for geometric-mode scale (KITTI: 1.65 m); a session's own "
        "camera.mount_height_m overrides it. (hybrid mode keeps the net's scale.)",
    )
    mount_estimate_pairs: int = Field(
        default=100,
        ge=0,
        description="A session that declares no camera turn has it estimated from its drive's VO once this many "
        "moving, nearly straight frame pairs tell it (models.mount); its keyframes from then on embed turned back "
        "by it. 0: not estimated, straight ahead.",
    )
    device: str = Field(default="cpu", description="torch device for the networks: cpu or cuda.")
    keyframe_min_translation_m: float = Field(default=1.5, gt=0, description="New keyframe after this distance.")
    keyframe_min_rotation_deg: float = Field(default=5.0, gt=0, description="New keyframe after this rotation.")
    index_save_every: int = Field(
        default=500, ge=1, description="Save a map's FAISS index after this many new keyframes (and at shutdown)."
    )
    # Replicas: several processes over one database, each with its own indexes (app/services/replicas.py).
    replica_listen: bool = Field(
        default=True,
        description="On Postgres, LISTEN for other processes' commits to the maps this one holds and catch up "
        "at once (SQLite has no NOTIFY: the poll alone).",
    )
    replica_poll_s: float = Field(
        default=5.0,
        ge=0,
        description="How often every map held is caught up from the database anyway, the safety net under "
        "LISTEN/NOTIFY (and all there is on SQLite); 0: never.",
    )
    migrate_on_start: bool = Field(default=True, description="Run the Alembic migrations when the service starts.")
    auth: bool = Field(
        default=True, description="Require an API key on /v1 (ATDN_AUTH=off or `atdn serve --insecure-dev`: no)."
    )
    idempotency_ttl_h: float = Field(
        default=24.0, gt=0, description="Hours an Idempotency-Key's stored answer is kept for replays."
    )
    # The map-building worker (loop closure, pose graph, multi-session alignment).
    worker: bool = Field(default=True, description="Run the map-building worker inside `atdn serve`.")
    worker_poll_s: float = Field(default=1.0, gt=0, description="How often an idle worker looks for new keyframes.")
    worker_lease_s: float = Field(
        default=60.0, gt=0, description="A worker's claim on a map; a dead worker's map is taken over after it."
    )
    worker_batch_keyframes: int = Field(default=200, ge=1, description="New keyframes one worker job takes on.")
    worker_busy_share: float = Field(
        default=0.1,
        gt=0,
        le=1,
        description="While uploads run, the in-process worker spends at most this share of the time verifying loops.",
    )
    worker_head_quiet_s: float = Field(
        default=5.0,
        ge=0,
        description="The in-process worker trains tight heads only once uploads have paused this long (seconds).",
    )
    loop_equalize: bool = Field(
        default=True,
        description="Where a loop candidate's pair finds too few correspondences, its flow runs again on both "
        "images' equalized greys (on a round trip of 0.5 px), so that drives under other light than the map's "
        "can join it.",
    )
    pose_graph: Literal["pose3", "sim3"] = Field(
        default="pose3", description="Pose-graph nodes: rigid Pose3, or Sim3 with a scale per keyframe."
    )

    @field_validator("vo_flow")
    @classmethod
    def _known_flow(cls, value: str | None) -> str | None:
        if value is not None:
            from models.flow import check_flow_key

            check_flow_key(value)
        return value

    @property
    def effective_database_url(self) -> str:
        """``database_url``, or the SQLite file ``<data_dir>/atdn.sqlite3`` when it is unset."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{self.data_dir / 'atdn.sqlite3'}"

    @property
    def index_dir(self) -> Path:
        """Where the per-map FAISS index files live."""
        return self.data_dir / "indexes"

    @property
    def max_upload_bytes(self) -> int:
        return self.max_upload_mb * 1024 * 1024

    @classmethod
    def explicit(cls, **values: Any) -> Settings:
        """Settings from ``values`` and the defaults only: ``ATDN_*`` variables are ignored."""
        return _ExplicitSettings(**values)


class _ExplicitSettings(Settings):
    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings,)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, read from the environment on first call (``cache_clear()`` to reread)."""
    return Settings()
