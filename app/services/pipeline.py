"""The vision core as the service runs it: batched flow, VO and the mapping encoder.

One :class:`Pipeline` per process. Models load lazily on first use. Inference runs in two
lanes (:class:`app.services.lanes.Lane`), each one call at a time, first come first served:

* **uploads** (and the map-building worker and merges, through :meth:`Pipeline.inference`):
  an upload batch takes seconds, and torch and OpenCV already spread one batch over every
  core, so two batches at once would only thrash;
* **relocalization queries** (:meth:`Pipeline.embed`, :meth:`Pipeline.pair_motion`), beside
  the uploads, with a flow estimator of their own, so that a query shares the cores with an
  upload batch for its few tens of milliseconds instead of queueing for the whole batch. In
  the lane of uploads, a query waited 12-14 s (p50) under 8 uploading vehicles; in its own,
  0.3 s (BENCHMARKS §9a).

Encoders are looked up by version: a map's keyframes carry the version of the encoder that
embedded them, and the map's queries must be embedded by the same weights. The bundled
default encoder is registered at start; an imported map bundle registers its own. Weights
live in ``<data_dir>/encoders/<version>.pt``.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.errors import InvalidInput, NotFound
from app.services.lanes import Lane, TorchThread
from models.data.kitti import Intrinsics
from models.flow import FlowEstimator, flow_from_key
from models.keyframes import KeyframeConfig, KeyframeSelector
from models.loops import pair_motion
from models.mapper import MappingEncoder, embed_images, load_mapper, read_mapper_checkpoint
from models.reloc import PairMotion
from models.speed import SpeedTrack
from models.vo import VisualOdometry, VOMode, weights_version

DEFAULT_WEIGHTS_DIR = Path(__file__).resolve().parents[2] / "models" / "weights"
# Pipeline.embed runs batches of up to this many images on the queries' one-core torch thread
QUERY_TORCH_MAX_IMAGES = 4


@dataclass
class StageTimes:
    """Seconds spent per stage since start (read by /metrics and the benchmarks); both
    inference lanes add to it."""

    seconds: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def add(self, stage: str, seconds: float, count: int = 1) -> None:
        with self._lock:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds
            self.counts[stage] = self.counts.get(stage, 0) + count

    def snapshot(self) -> tuple[dict[str, float], dict[str, int]]:
        """Copies of (seconds, counts), taken together, while the lanes go on adding."""
        with self._lock:
            return dict(self.seconds), dict(self.counts)


@dataclass(frozen=True)
class BatchOutput:
    """What one upload batch becomes.

    Shape: ``poses`` (N, 4, 4) session-frame T_session_camera; ``keyframes`` (K,) indices into
    the batch, ascending; ``embeddings`` (K, D), the keyframes' in that order; ``speed_track``
    what the session keeps for its next batch's VO scale.
    """

    poses: np.ndarray
    embeddings: np.ndarray
    keyframes: np.ndarray
    speed_track: SpeedTrack


class EncoderStore:
    """Mapping encoders by weights version, on disk under one folder, loaded on demand."""

    def __init__(self, folder: Path, device: str = "cpu") -> None:
        self.folder = folder
        self.device = device
        self._loaded: dict[str, MappingEncoder] = {}
        self._lock = threading.Lock()

    def path(self, version: str) -> Path:
        if not version or any(c not in "0123456789abcdef" for c in version):
            raise InvalidInput(f"not an encoder version: {version!r}")
        return self.folder / f"{version}.pt"

    def register(self, weights: Path) -> str:
        """Copy a mapper checkpoint into the store (if new) and return its version."""
        ckpt = read_mapper_checkpoint(weights)
        version = ckpt.version
        dest = self.path(version)
        if not dest.exists():
            self.folder.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(f".{dest.name}.tmp")
            shutil.copyfile(weights, tmp)
            tmp.replace(dest)
        return version

    def get(self, version: str) -> MappingEncoder:
        with self._lock:
            if version not in self._loaded:
                path = self.path(version)
                if not path.exists():
                    raise NotFound(f"encoder {version} is not installed in {self.folder}")
                self._loaded[version] = load_mapper(path, self.device)
            return self._loaded[version]


class Pipeline:
    """Flow + VO + encoder + keyframe selection, batched, for the ingest and relocalize services."""

    def __init__(
        self,
        *,
        data_dir: Path,
        vo_weights: Path = DEFAULT_WEIGHTS_DIR / "vo.pt",
        mapper_weights: Path = DEFAULT_WEIGHTS_DIR / "mapper.pt",
        vo_mode: VOMode = "net",
        vo_flow: str | None = None,
        vo_warp_refine: bool = True,
        vo_settle_road: bool = True,
        vo_reject_moving: bool = True,
        camera_height_m: float | None = 1.65,
        keyframes: KeyframeConfig | None = None,
        device: str = "cpu",
    ) -> None:
        self.vo_weights = vo_weights
        self.mapper_weights = mapper_weights
        self.vo_mode: VOMode = vo_mode
        self.vo_flow = vo_flow
        self.vo_warp_refine = vo_warp_refine
        self.vo_settle_road = vo_settle_road
        self.vo_reject_moving = vo_reject_moving
        self.camera_height_m = camera_height_m
        self.keyframe_config = keyframes or KeyframeConfig()
        self.device = device
        self.encoders = EncoderStore(data_dir / "encoders", device)
        self.times = StageTimes()
        self._vo: VisualOdometry | None = None
        self._default_encoder: str | None = None
        self._versions: dict[str, str] | None = None
        self._query_flow: FlowEstimator | None = None
        self._loading = threading.RLock()  # the models' lazy loading, never held for inference
        self._lock = Lane("uploads", self.times.add)  # the lane of uploads, the worker and merges
        self._query_lane = Lane("queries", self.times.add)  # the lane of relocalization queries
        self._query_torch = TorchThread("query-torch")  # the queries' small embeddings, on one core

    # ------------------------------------------------------------------ models

    @property
    def vo(self) -> VisualOdometry:
        if self._vo is not None:  # loaded: no lock, so that a query never waits for an upload
            return self._vo
        with self._loading:
            if self._vo is None:
                flow = flow_from_key(self.vo_flow) if self.vo_flow else None
                self._vo = VisualOdometry.from_checkpoint(
                    self.vo_weights,
                    device=self.device,
                    mode=self.vo_mode,
                    flow=flow,
                    camera_height_m=self.camera_height_m,
                    warp_refine=self.vo_warp_refine,
                    settle_road=4 if self.vo_settle_road else 0,
                    reject_moving=self.vo_reject_moving,
                )
            return self._vo

    @property
    def query_flow(self) -> FlowEstimator:
        """VO's flow estimator as the query lane's own copy (its own threads, so that a query's
        two flows do not queue behind an upload batch's), or VO's own where it has no copy."""
        if self._query_flow is None:
            with self._loading:
                if self._query_flow is None:
                    fork = getattr(self.vo.flow, "fork", None)
                    self._query_flow = fork() if fork is not None else self.vo.flow
        return self._query_flow

    @property
    def default_encoder_version(self) -> str:
        with self._loading:
            if self._default_encoder is None:
                self._default_encoder = self.encoders.register(self.mapper_weights)
            return self._default_encoder

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) every image is resized to before flow, VO and the encoder."""
        return self.vo.image_size

    def versions(self) -> dict[str, str]:
        """The model versions (hashing the VO weights once: /health asks for them often)."""
        if self._versions is None:
            self._versions = {
                "vo": f"{weights_version(self.vo.model)}:{self.vo_mode}"
                + (":warp-refine" if self.vo_warp_refine else "")
                + (":settled-road-checked" if self.vo_settle_road and self.vo_mode == "geometric" else "")
                + (":moving-rejected" if self.vo_reject_moving and self.vo_mode != "net" else ""),
                "mapper": self.default_encoder_version,
                "flow": self.vo.flow.key,
            }
        return dict(self._versions)

    def vo_stats(self) -> dict[str, float]:
        """Seconds VO spent per step (flow, net, essential) since start; empty before it loads."""
        return {} if self._vo is None else dict(self._vo.stats.seconds)

    def load(self) -> None:
        """Load everything now (at service start) rather than on the first request."""
        self.versions()
        self.encoders.get(self.default_encoder_version)

    # ------------------------------------------------------------------ inference

    def inference(self) -> Lane:
        """The lane of uploads (``with pipeline.inference(): ...``), for callers such as the
        map-building worker that use :attr:`vo` directly; hold it briefly. Relocalization
        queries run in a lane of their own and do not wait for it."""
        return self._lock

    def lanes(self) -> tuple[Lane, Lane]:
        """The lanes of uploads and of queries, for ``/metrics`` to read their queues."""
        return self._lock, self._query_lane

    def embed(
        self,
        images: np.ndarray,
        encoder_version: str,
        camera: Intrinsics | None = None,
        view: Intrinsics | None = None,
        mount: np.ndarray | None = None,
    ) -> np.ndarray:
        """Embeddings (N, D) of RGB images (N, H, W, 3) uint8 by the given encoder, in the
        query lane; ``camera``, their intrinsics where known, ``view``, the camera to see
        them through if not the encoder's, and ``mount``, how their camera is turned on its
        car (``models.mapper.embed_images``)."""
        encoder = self.encoders.get(encoder_version)

        def run() -> np.ndarray:
            return embed_images(encoder, images, self.device, camera=camera, view=view, mount=mount)

        with self._query_lane:
            t0 = time.perf_counter()
            # a query's one image on a thread of its own with one torch thread; batches on both
            small = len(images) <= QUERY_TORCH_MAX_IMAGES and self.device == "cpu"
            out = self._query_torch.run(run) if small else run()
            self.times.add("encoder", time.perf_counter() - t0, len(images))
        return out

    def pair_motion(
        self,
        kf_image: np.ndarray,
        query_image: np.ndarray,
        kf_intrinsics: Intrinsics,
        kf_camera_height_m: float,
        query_intrinsics: Intrinsics,
        equalized: bool = False,
    ) -> PairMotion:
        """What a keyframe and a query (RGB at :attr:`image_size`, intrinsics at that size) show
        of T_kf_query: ``models.loops.pair_motion`` on VO's flow, in the query lane; ``equalized``
        goes straight to the equalized images."""
        flow = self.query_flow
        with self._query_lane:
            t0 = time.perf_counter()
            out = pair_motion(
                flow,
                kf_image,
                query_image,
                kf_intrinsics,
                kf_camera_height_m,
                query_intrinsics,
                equalized=equalized,
            )
            self.times.add("reloc_pair", time.perf_counter() - t0, 1)
            return out

    def process_batch(
        self,
        *,
        images: np.ndarray,
        intrinsics: Intrinsics,
        camera_height_m: float | None = None,
        tail_image: np.ndarray | None,
        tail_pose: np.ndarray | None,
        selector: KeyframeSelector,
        encoder_version: str,
        timestamps: np.ndarray | None = None,
        speed_track: SpeedTrack | None = None,
        mount: np.ndarray | None = None,
        mount_of_poses: Callable[[np.ndarray], np.ndarray | None] | None = None,
    ) -> BatchOutput:
        """Poses, embeddings and keyframe choice for one upload batch, all stages batched.

        ``images`` (N, H, W, 3) uint8 RGB at :attr:`image_size`; ``intrinsics`` at that size.
        ``tail_image``/``tail_pose`` are the session's previous frame and its pose; without
        them the batch starts the session and its first frame has the identity pose.
        ``timestamps`` (N,) of the frames and ``speed_track`` (the previous batch's, which
        knows the tail frame's time) let geometric VO smooth its scale along the drive.
        ``mount`` (R_car_camera) is how the camera is turned on its car: the encoder sees the
        frames turned back by it (``models.views.to_camera``); VO needs no such thing. Where it is
        not known, ``mount_of_poses`` is asked with the batch's poses, once VO has them.
        """
        n = len(images)
        track = SpeedTrack.empty() if speed_track is None else speed_track
        frame_times = np.full(n, np.nan) if timestamps is None else np.asarray(timestamps, dtype=np.float64)
        with self._lock:
            t0 = time.perf_counter()
            if tail_image is None:
                rel, track = self.vo.estimate_drive(
                    images[:-1], images[1:], intrinsics, frame_times, SpeedTrack.empty(), camera_height_m
                )
                start = np.eye(4)
                chain = [start]
            else:
                tail_time = np.nan if track.last_time is None else track.last_time
                rel, track = self.vo.estimate_drive(
                    np.concatenate([tail_image[None], images[:-1]]),
                    images,
                    intrinsics,
                    np.concatenate([[tail_time], frame_times]),
                    track,
                    camera_height_m,
                )
                start = np.asarray(tail_pose, dtype=np.float64)
                chain = []
            t1 = time.perf_counter()
            pose = start
            for T in rel:
                pose = pose @ T
                chain.append(pose)
            poses = np.stack(chain)
            if mount is None and mount_of_poses is not None:
                mount = mount_of_poses(poses)
            encoder = self.encoders.get(encoder_version)
            # seen through the encoder's own camera: another vehicle's keyframes embed as ours
            if selector.conf.max_embedding_distance is None:
                # the poses alone choose the keyframes: only they are embedded
                keyframes = selector.update(poses) - (selector.frames_seen - n)
                embeddings = embed_images(encoder, images[keyframes], self.device, camera=intrinsics, mount=mount)
            else:
                every = embed_images(encoder, images, self.device, camera=intrinsics, mount=mount)
                keyframes = selector.update(poses, every) - (selector.frames_seen - n)
                embeddings = every[keyframes]
            t2 = time.perf_counter()
            self.times.add("vo", t1 - t0, n)
            self.times.add("encoder", t2 - t1, n)
        return BatchOutput(poses=poses, embeddings=embeddings, keyframes=keyframes, speed_track=track)


def resize_for_network(images: Sequence[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    """RGB images of one size -> (N, H, W, 3) uint8 at ``size`` = (width, height)."""
    import cv2

    out = [
        im if (im.shape[1], im.shape[0]) == size else cv2.resize(im, size, interpolation=cv2.INTER_AREA)
        for im in images
    ]
    return np.stack(out)
