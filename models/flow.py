"""Pluggable optical flow, the first block of the paper's Fig. 2.

The paper uses GMA and notes that "any other optical flow estimator" fits (§5). Every
estimator here has one interface: two batches of images in, a (B, 2, H, W) float32 flow out,
where flow[:, 0] is the horizontal and flow[:, 1] the vertical displacement in pixels that
takes a pixel of image 1 to image 2.

Estimators, by name (:func:`make_flow`):

* ``dis`` (default): OpenCV's Dense Inverse Search, preset ``ultrafast`` | ``fast`` | ``medium``
  | ``fine`` (``fast`` down to full resolution: what geometric VO uses).
* ``farneback``: OpenCV's Farnebäck polynomial expansion.
* ``raft_small`` / ``raft_large``: torchvision's RAFT. Weights come from a local file only;
  nothing is ever downloaded, and without a file the constructor says so.

For training, flows are computed once and cached on disk (§3.3.3), see :class:`FlowCache`.
"""

from __future__ import annotations

import contextlib
import hashlib
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from models.errors import ConfigError, ShapeError, WeightsError

FLOW_NAMES = ("dis", "farneback", "raft_small", "raft_large")


def _as_batch(images: np.ndarray, name: str) -> np.ndarray:
    """Check a batch: (B, H, W) grey or (B, H, W, 3) RGB, uint8."""
    images = np.asarray(images)
    if images.dtype != np.uint8:
        raise ShapeError(f"{name}: expected uint8 images, got {images.dtype}")
    if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[-1] != 3):
        raise ShapeError(f"{name}: expected (B, H, W) grey or (B, H, W, 3) RGB, got {images.shape}")
    return images


def to_grey(images: np.ndarray) -> np.ndarray:
    """(B, H, W, 3) RGB or (B, H, W) grey uint8 -> (B, H, W) grey uint8."""
    import cv2

    if images.ndim == 3:
        return images
    return np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images])


class FlowEstimator(Protocol):
    """Two image batches (B, H, W[, 3]) uint8 in, (B, 2, H, W) float32 flow out."""

    name: str

    @property
    def key(self) -> str:
        """Identifies the estimator and its settings, for cache keys and checkpoints."""
        ...

    def __call__(self, images1: np.ndarray, images2: np.ndarray) -> np.ndarray: ...


class _OpenCVFlow(ABC):
    """Shared batching for the OpenCV estimators: pairs of a batch run in parallel.

    OpenCV releases the GIL, so a small thread pool uses both cores on a batch.
    """

    name = "opencv"

    def __init__(self, threads: int = 2) -> None:
        self.threads = max(1, threads)
        self._pool: ThreadPoolExecutor | None = None

    @abstractmethod
    def _one(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The (H, W, 2) flow of one grey pair."""

    @abstractmethod
    def fork(self) -> _OpenCVFlow:
        """The same estimator with threads of its own: a caller that must not queue behind
        another's batch (the service's relocalization queries beside an upload) uses a fork."""

    @property
    def key(self) -> str:
        return self.name

    def __call__(self, images1: np.ndarray, images2: np.ndarray) -> np.ndarray:
        g1, g2 = self._greys(images1, images2)
        return self._run(g1, g2)

    def forward_backward(self, images1: np.ndarray, images2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The flows 1 -> 2 and 2 -> 1 of each pair, all 2B in one pass over the thread pool, so
        that a lone pair's two directions run at once (DIS already spreads one call over the
        cores, so that saves less than half: 54 -> 50 ms a pair here, BENCHMARKS §11a)."""
        g1, g2 = self._greys(images1, images2)
        both = self._run(np.concatenate([g1, g2]), np.concatenate([g2, g1]))
        return both[: len(g1)], both[len(g1) :]

    def _greys(self, images1: np.ndarray, images2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g1 = to_grey(_as_batch(images1, f"{self.name} images1"))
        g2 = to_grey(_as_batch(images2, f"{self.name} images2"))
        if g1.shape != g2.shape:
            raise ShapeError(f"{self.name}: image batches differ in shape, {g1.shape} vs {g2.shape}")
        return g1, g2

    def _run(self, g1: np.ndarray, g2: np.ndarray) -> np.ndarray:
        if len(g1) == 1 or self.threads == 1:
            flows = [self._one(a, b) for a, b in zip(g1, g2, strict=True)]
        else:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix=f"flow-{self.name}")
            flows = list(self._pool.map(self._one, g1, g2))
        return np.stack(flows).transpose(0, 3, 1, 2).astype(np.float32, copy=False)


# name -> (OpenCV preset, (finest pyramid scale, variational refinement iterations) or None for
# the preset's own). OpenCV's presets stop at pyramid level 1 (half resolution) or coarser and
# upsample. ``fine`` is ``fast`` carried down to full resolution with three variational
# refinement passes: on the held-out KITTI-00-route renders at 416x128 it halves the per-pair
# rotation error of the geometric fit (median 0.022 -> 0.012 deg against ``medium``) and the
# devkit's r_err of geometric VO (0.0095 -> 0.0054 deg/m), for about 2.5x ``medium``'s time
# (BENCHMARKS §3 and §5).
DIS_PRESETS: dict[str, tuple[int, tuple[int, int] | None]] = {
    "ultrafast": (0, None),
    "fast": (1, None),
    "medium": (2, None),
    "fine": (1, (0, 3)),
}


class DISFlow(_OpenCVFlow):
    """OpenCV DIS optical flow (Kroeger et al. 2016) with a selectable preset."""

    name = "dis"

    def __init__(self, preset: str = "medium", threads: int = 2) -> None:
        if preset not in DIS_PRESETS:
            raise ConfigError(f"unknown DIS preset {preset!r}; choose one of {', '.join(DIS_PRESETS)}")
        super().__init__(threads)
        self.preset = preset
        # a DIS object keeps per-call buffers, so each worker thread gets its own
        self._local = threading.local()

    @property
    def key(self) -> str:
        return f"dis-{self.preset}"

    def fork(self) -> DISFlow:
        return DISFlow(self.preset, self.threads)

    def _one(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        import cv2

        dis = getattr(self._local, "dis", None)
        if dis is None:
            preset, finer = DIS_PRESETS[self.preset]
            dis = self._local.dis = cv2.DISOpticalFlow_create(preset)
            if finer is not None:
                finest, refinement = finer
                dis.setFinestScale(finest)
                dis.setVariationalRefinementIterations(refinement)
        return dis.calc(a, b, None)


class FarnebackFlow(_OpenCVFlow):
    """OpenCV Farnebäck flow with OpenCV's documented example parameters."""

    name = "farneback"

    def fork(self) -> FarnebackFlow:
        return FarnebackFlow(self.threads)

    def _one(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 4, 15, 3, 5, 1.2, 0)


def _import_torchvision_raft() -> tuple[Any, Any]:
    """Import torchvision's RAFT builders.

    PyPI's torchvision wheel links its C++ ops against the CUDA build of torch, so with the
    CPU build they fail to load and ``import torchvision`` stops while registering fake
    kernels for ``nms``/``qnms``. RAFT uses none of those ops; declaring their schemas first
    lets the pure-Python modules import. Calling nms itself would still fail, loudly.
    """
    import torch

    try:
        import torchvision  # noqa: F401
    except RuntimeError as exc:
        if "torchvision::" not in str(exc):
            raise
        import sys

        for mod in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[mod]
        lib = torch.library.Library("torchvision", "FRAGMENT")
        for op in ("nms", "qnms"):
            with contextlib.suppress(RuntimeError):  # already declared by an earlier attempt
                lib.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        _RAFT_LIBS.append(lib)
    from torchvision.models.optical_flow import raft_large, raft_small

    return raft_small, raft_large


_RAFT_LIBS: list[object] = []


class RAFTFlow:
    """torchvision RAFT (small or large) with weights from a local ``state_dict`` file.

    Image sides must be multiples of 8.
    """

    def __init__(
        self,
        variant: str = "raft_small",
        weights: str | Path | None = None,
        num_updates: int = 12,
        device: str = "cpu",
    ) -> None:
        if variant not in ("raft_small", "raft_large"):
            raise ConfigError(f"unknown RAFT variant {variant!r}")
        if weights is None:
            raise WeightsError(
                f"{variant} needs its weights as a local file (pass flow_weights=PATH / --flow-weights PATH); "
                "nothing can be downloaded here, and there is no fallback"
            )
        path = Path(weights)
        if not path.is_file():
            raise WeightsError(f"{path}: RAFT weights file not found")
        import torch

        raft_small, raft_large = _import_torchvision_raft()
        model = (raft_small if variant == "raft_small" else raft_large)(weights=None, progress=False)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            model.load_state_dict(state)
        except Exception as exc:
            raise WeightsError(f"{path}: not a {variant} state_dict ({exc.__class__.__name__}: {exc})") from None
        self.name = variant
        self.model = model.eval().to(device)
        self.device = device
        self.num_updates = num_updates
        self.weights_sha = hashlib.sha256(path.read_bytes()).hexdigest()[:12]

    @property
    def key(self) -> str:
        return f"{self.name}-{self.weights_sha}-u{self.num_updates}"

    def __call__(self, images1: np.ndarray, images2: np.ndarray) -> np.ndarray:
        import torch

        a = _as_batch(images1, f"{self.name} images1")
        b = _as_batch(images2, f"{self.name} images2")
        if a.shape != b.shape:
            raise ShapeError(f"{self.name}: image batches differ in shape, {a.shape} vs {b.shape}")
        if a.shape[1] % 8 or a.shape[2] % 8:
            raise ShapeError(f"{self.name}: image height and width must be multiples of 8, got {a.shape[1:3]}")

        def prep(x: np.ndarray) -> torch.Tensor:
            t = torch.from_numpy(x).float().div(127.5).sub(1.0)
            t = t.unsqueeze(1).expand(-1, 3, -1, -1) if t.dim() == 3 else t.permute(0, 3, 1, 2)
            return t.contiguous().to(self.device)

        with torch.inference_mode():
            flows = self.model(prep(a), prep(b), num_flow_updates=self.num_updates)
        return flows[-1].float().cpu().numpy()


def forward_backward(
    flow: Callable[[np.ndarray, np.ndarray], np.ndarray], images1: np.ndarray, images2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(flow 1 -> 2, flow 2 -> 1) of each pair: concurrently where the estimator can
    (:meth:`_OpenCVFlow.forward_backward`), else one direction after the other."""
    both = getattr(flow, "forward_backward", None)
    if both is not None:
        fwd, bwd = both(images1, images2)
        return fwd, bwd
    return flow(images1, images2), flow(images2, images1)


def warp_refine(
    flow: FlowEstimator, images1: np.ndarray, images2: np.ndarray, fwd: np.ndarray, bwd: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The flows both ways (B, 2, H, W) after one warp-and-residual pass.

    DIS is biased by up to about 0.01 px, by an amount that depends on the fractional part of the
    displacement. Measured on renders of the held-out route shifted by a known amount, the bias
    was +0.011/+0.013 px at a shift of (0.25, 0.25) px. At a displacement of zero it is
    unbiased (0.0005 px). So each image 2 is warped onto image 1 by the flow, and the small
    flow left between them is added back. That cut the same bias to 0.0012 px, at the cost of
    a second flow both ways. At a focal length of 241 px, 0.004 px of uniform flow is a
    millidegree of rotation, which is what geometric VO's rotation drifts by per step
    (BENCHMARKS §3, "Where the drift comes from").

    Where the flow leaves image 2's frame (the edges, driving ahead), image 2 has no pixel to
    show. A mirrored border there made up content that DIS's patches and its smoothing carried
    a pixel or more inward, to the points the fit reads, so the warped image shows image 1's
    own pixels instead: the residual there is zero. On frames 0-1499 of two passes of the
    held-out route that took r_err from 0.00161 to 0.00153 and from 0.00151 to 0.00146 deg/m,
    and each axis's spread down (BENCHMARKS §3).
    """
    import cv2

    g1, g2 = to_grey(_as_batch(images1, "warp_refine images1")), to_grey(_as_batch(images2, "warp_refine images2"))
    _, H, W = g1.shape
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)

    def warp(img: np.ndarray, f: np.ndarray, own: np.ndarray) -> np.ndarray:
        """``img`` sampled at x + f(x), seen from the pixels of ``own`` (image 2 from image
        1's, and back); where x + f(x) falls outside ``img``, ``own``'s own pixel, so that the
        residual there is zero and the first pass's flow stands."""
        mx, my = xs + f[0], ys + f[1]
        out = cv2.remap(img, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        return np.where((mx < 0) | (mx > W - 1) | (my < 0) | (my > H - 1), own, out)

    w2 = np.stack([warp(b, f, a) for a, b, f in zip(g1, g2, fwd, strict=True)])
    w1 = np.stack([warp(a, f, b) for a, b, f in zip(g1, g2, bwd, strict=True)])
    residual = flow(np.concatenate([g1, g2]), np.concatenate([w2, w1]))
    b = len(g1)
    return fwd + residual[:b], bwd + residual[b:]


def make_flow(
    name: str = "dis",
    *,
    preset: str = "medium",
    weights: str | Path | None = None,
    threads: int = 2,
    device: str = "cpu",
) -> FlowEstimator:
    """Build a flow estimator by name: ``dis``, ``farneback``, ``raft_small``, ``raft_large``."""
    if name == "dis":
        return DISFlow(preset=preset, threads=threads)
    if name == "farneback":
        return FarnebackFlow(threads=threads)
    if name in ("raft_small", "raft_large"):
        return RAFTFlow(name, weights=weights, device=device)
    raise ConfigError(f"unknown flow estimator {name!r}; choose one of {', '.join(FLOW_NAMES)}")


def parse_flow_key(key: str) -> dict[str, str]:
    """``dis-medium`` -> {"name": "dis", "preset": "medium"}; the inverse of ``FlowEstimator.key``."""
    name, _, rest = key.partition("-")
    return {"name": name, "preset": rest} if name == "dis" else {"name": name}


def check_flow_key(key: str) -> None:
    """Raise ConfigError unless ``key`` names a flow estimator :func:`make_flow` can build."""
    parts = parse_flow_key(key)
    if parts["name"] not in FLOW_NAMES:
        raise ConfigError(f"unknown flow estimator {key!r}; choose one of {', '.join(FLOW_NAMES)}")
    if parts["name"] == "dis" and parts["preset"] not in DIS_PRESETS:
        raise ConfigError(f"unknown DIS preset in {key!r}; choose one of {', '.join(DIS_PRESETS)}")


def flow_from_key(key: str) -> FlowEstimator:
    """The estimator a key names (``dis-fine``, ``farneback``, ...): the inverse of ``.key``."""
    parts = parse_flow_key(key)
    if parts["name"] == "dis":
        return make_flow("dis", preset=parts["preset"])
    return make_flow(parts["name"])


def downsample_flow(flow: np.ndarray, factor: int) -> np.ndarray:
    """Average-pool a (B, 2, H, W) flow by ``factor`` and rescale it to the smaller pixels."""
    if flow.ndim != 4 or flow.shape[1] != 2:
        raise ShapeError(f"downsample_flow: expected (B, 2, H, W), got {flow.shape}")
    if factor == 1:
        return flow
    B, C, H, W = flow.shape
    if H % factor or W % factor:
        raise ShapeError(f"downsample_flow: {H}x{W} is not divisible by {factor}")
    # the factor**2 strided views summed: numpy's mean over two strided axes of a 6-d reshape
    # was about 4x slower (2.5 ms a pair of 416x128 at factor 2, BENCHMARKS §11g)
    total = np.zeros((B, C, H // factor, W // factor), dtype=np.float64)
    for i in range(factor):
        for j in range(factor):
            total += flow[:, :, i::factor, j::factor]
    return (total / factor**3).astype(np.float32)


# --------------------------------------------------------------------------- the training cache


@dataclass(frozen=True)
class FlowCacheKey:
    """What a cached flow depends on: the data, the pair, the estimator and the resolution."""

    dataset: str
    sequence: str
    estimator: str
    width: int
    height: int

    def folder(self, root: Path) -> Path:
        return root / self.dataset / self.sequence / f"{self.estimator}_{self.width}x{self.height}"


def dataset_key(root: str | Path) -> str:
    """A stable name for a dataset root: its folder name plus a hash of its absolute path."""
    path = Path(root).resolve()
    return f"{path.name}-{hashlib.sha256(str(path).encode()).hexdigest()[:10]}"


class FlowCache:
    """Float16 ``.npy`` flows on disk, one array per (sequence, estimator, resolution, gap).

    ``pairs_g+2.npy`` holds the flows of pairs (i, i+2) for every i, row i; ``pairs_g-2.npy``
    those of the reversed pairs (i+2, i) — the backward motion the paper suggests training on
    (§5). Arrays are written to a temporary name and renamed, so a crash leaves no half file.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path(self, key: FlowCacheKey, gap: int) -> Path:
        if gap == 0:
            raise ValueError("gap must be non-zero")
        return key.folder(self.root) / f"pairs_g{gap:+d}.npy"

    def load(self, key: FlowCacheKey, gap: int) -> np.ndarray | None:
        """The (N - |gap|, 2, H, W) float16 memory map, or None when not cached."""
        p = self.path(key, gap)
        return np.load(p, mmap_mode="r") if p.exists() else None

    def build(
        self,
        key: FlowCacheKey,
        gap: int,
        images: Sequence[np.ndarray] | np.ndarray,
        estimator: FlowEstimator,
        downsample: int = 1,
        batch: int = 32,
        progress: bool = False,
    ) -> np.ndarray:
        """Compute (or load) the flows of all pairs (i, i+gap) of ``images`` at the key's resolution."""
        cached = self.load(key, gap)
        n = len(images) - abs(gap)
        if cached is not None and len(cached) == n:
            return cached
        out_path = self.path(key, gap)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = out_path.with_name(f".{out_path.name}.tmp.npy")
        arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=(n, 2, key.height, key.width))
        starts = range(0, n, batch)
        if progress:
            from tqdm import tqdm

            starts = tqdm(starts, desc=f"flow {key.sequence} g{gap:+d}", unit="batch", leave=False)
        for s in starts:
            e = min(n, s + batch)
            idx = np.arange(s, e)
            src = idx if gap > 0 else idx - gap
            dst = idx + gap if gap > 0 else idx
            a = np.stack([images[int(i)] for i in src])
            b = np.stack([images[int(i)] for i in dst])
            flow = downsample_flow(estimator(a, b), downsample)
            if flow.shape[2:] != (key.height, key.width):
                raise ShapeError(f"flow cache: estimator gave {flow.shape[2:]}, key says {key.height}x{key.width}")
            arr[s:e] = flow.astype(np.float16)
        arr.flush()
        del arr
        tmp.replace(out_path)
        return np.load(out_path, mmap_mode="r")
