"""The mapping network: the paper's "Variational UNet core" autoencoder (§3.1, §3.3.2).

The encoder turns one image into a fixed-size code; the decoder reconstructs the image
from that code alone. The paper's "general map" is this network: the code of a keyframe
is its place descriptor, and the weights trained on a map's keyframes are the map (§2.2.2).

    image (B, 3, 64, 208) in [0, 1]
      -> [with input_norm "both", the bundled mapper's: the image and its local contrast, 6 channels]
      -> 5 stride-2 conv stages (+ 2 stride-1 convs), GroupNorm, ReLU   -> (B, 128, 2, 7)
      -> flatten, linear                                                 -> mu, logvar (B, 128)
      -> [reparameterised sample z = mu + sigma * eps when variational and training]
      -> linear, 5 (bilinear upsample, conv, ReLU) stages, conv, sigmoid -> recon (B, 3, 64, 208)

The embedding stored per keyframe is ``mu``, L2-normalised (:meth:`MappingEncoder.embed`):

* EDL (eq. 1) only constrains ratios of distances, so it leaves the scale of the code free,
  and the KL term pulls it toward zero; the raw norm of ``mu`` carries no place information
  but does drift with image contrast and between encoder versions.
* On the unit sphere the squared L2 distance is ``2 - 2 cos``, so a FAISS L2 index ranks by
  cosine similarity, and distance thresholds (outlier tests, keyframe selection) live in a
  fixed range [0, 2] that means the same thing for every map and every encoder version.
* Training applies EDL to the same normalised vector, so the geometry EDL shapes is exactly
  the geometry the service searches.

The service runs the encoder on every uploaded frame, so it is sized for speed: about
0.5 ms a frame at batch 16 on 2 CPU cores (208x64 input; the service's 416x128 frames are
area-downsampled by :func:`prepare_images`).

Checkpoints carry their own config (nanoGPT style), so :func:`load_mapper` needs nothing
but the file; :func:`weights_version` names the weights for the keyframe rows.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812  (the universal spelling)
from torch import nn

from models.checkpoint import read_checkpoint
from models.data.kitti import Intrinsics
from models.errors import ConfigError, ShapeError, WeightsError
from models.views import CANONICAL_CAMERA, to_camera

# The image size every network of the service sees (W, H); the mapper downsamples from it.
SERVICE_IMAGE_SIZE = (416, 128)
CHECKPOINT_KIND = "atdn.mapper"
CHECKPOINT_FORMAT = 1


INPUT_NORMS = ("none", "local_contrast", "both")
CONTRAST_DOMAINS = ("linear", "log")
# the offset inside the log domain's log(x + offset): a dark pixel's sensor noise is not blown up
LOG_CONTRAST_OFFSET = 0.02


@dataclass(frozen=True)
class MapperConfig:
    """Build arguments of :class:`MappingEncoder`; stored inside every checkpoint."""

    image_width: int = 208
    image_height: int = 64
    latent_dim: int = 128
    # output channels of the stride-2 stages; one stride-2 3x3 conv each
    channels: tuple[int, ...] = (16, 32, 64, 96, 128)
    # stages (0-based) that get an extra stride-1 3x3 conv: depth where it is cheap (8x26, 4x13)
    extra_convs: tuple[int, ...] = (2, 3)
    groups: int = 8
    # paper §3.3: "The variational part can be turned on and off. If turned off, only the
    # mean is given to the decoder."
    variational: bool = True
    normalize_embedding: bool = True
    # what the encoder sees of its input (:func:`local_contrast`): "none", the image itself
    # (scaled to [-1, 1]); "local_contrast", each channel less its local mean, over its local
    # spread, which a change of light, haze or colour cast barely moves (what makes HOG immune
    # to them in BENCHMARKS §12); "both", the two as six channels, for training to weigh. The
    # decoder still rebuilds the image itself. Trained by `make weights`' recipe, "local_contrast"
    # alone was far ahead under evening light and fog and far behind in another lane, on
    # another vehicle and at dusk (BENCHMARKS §12a).
    input_norm: str = "none"
    # the Gaussian's sigma in pixels at the network's size, and the spread below which a patch
    # counts as flat (its noise is not blown up to full contrast), on the [0, 1] scale
    contrast_sigma: float = 4.0
    contrast_floor: float = 0.04
    # where the local contrast is taken: "linear", of the image itself, or "log", of
    # log(image + LOG_CONTRAST_OFFSET), where a change of light that scales the brightness is an
    # offset that the local mean takes away, so a dark frame (dusk) keeps its detail above the
    # floor. The floor is then in log units (0.1: about a tenth of the brightness). A
    # training-free test on the held-out route (a 104x32 thumbnail of the local contrast, matched
    # by cosine): dusk 0.880 linear with the floor at 0.04, 0.962 in the log domain with 0.1,
    # and the same 0.99 either way on the revisit and under morning and evening light
    contrast_domain: str = "linear"

    def __post_init__(self) -> None:
        if self.input_norm not in INPUT_NORMS:
            raise ConfigError(f"unknown input_norm {self.input_norm!r}; choose one of {', '.join(INPUT_NORMS)}")
        if self.contrast_domain not in CONTRAST_DOMAINS:
            raise ConfigError(
                f"unknown contrast_domain {self.contrast_domain!r}; choose one of {', '.join(CONTRAST_DOMAINS)}"
            )
        if self.contrast_sigma <= 0 or self.contrast_floor <= 0:
            raise ConfigError(
                f"contrast_sigma and contrast_floor must be positive, got {self.contrast_sigma}, {self.contrast_floor}"
            )
        if self.image_width < 8 or self.image_height < 8:
            raise ConfigError(f"mapper image size must be at least 8x8, got {self.image_width}x{self.image_height}")
        reach = max(1, math.ceil(3 * self.contrast_sigma))  # the local contrast's reflected border
        if self.input_norm != "none" and reach >= min(self.image_width, self.image_height):
            raise ConfigError(
                f"input_norm {self.input_norm!r} reaches {reach} px (3 x contrast_sigma), more than the "
                f"{self.image_width}x{self.image_height} image allows; lower contrast_sigma"
            )
        if self.latent_dim < 1:
            raise ConfigError(f"latent_dim must be positive, got {self.latent_dim}")
        if not self.channels:
            raise ConfigError("channels must name at least one stage")
        bad = [c for c in self.channels if c % self.groups]
        if bad:
            raise ConfigError(f"every stage width must be a multiple of groups={self.groups}, got {bad}")
        if any(not 0 <= s < len(self.channels) for s in self.extra_convs):
            raise ConfigError(f"extra_convs {self.extra_convs} name stages outside 0..{len(self.channels) - 1}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MapperConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"unknown MapperConfig fields {sorted(unknown)}")
        kw: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


def _conv_out(n: int) -> int:
    # 3x3, stride 2, padding 1: ceil(n / 2)
    return (n + 2 - 3) // 2 + 1


def _gaussian_taps(sigma: float) -> torch.Tensor:
    """A normalised 1-D Gaussian over +-3 sigma."""
    radius = max(1, math.ceil(3 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    taps = torch.exp(-0.5 * (x / sigma) ** 2)
    return taps / taps.sum()


def local_contrast(x: torch.Tensor, taps: torch.Tensor, floor: float) -> torch.Tensor:
    """Each channel of (B, C, H, W) images less its local mean, over its local spread.

    The local mean and spread are Gaussian-weighted (separable ``taps``, reflected at the
    border). Where the spread is under ``floor`` it divides by ``floor`` instead, so a flat
    patch stays flat rather than its noise being raised to full contrast.
    """
    c, r = x.shape[1], (len(taps) - 1) // 2
    kx = taps.view(1, 1, 1, -1).expand(c, 1, 1, -1)
    ky = taps.view(1, 1, -1, 1).expand(c, 1, -1, 1)

    def blur(t: torch.Tensor) -> torch.Tensor:
        t = F.conv2d(F.pad(t, (r, r, 0, 0), mode="reflect"), kx, groups=c)
        return F.conv2d(F.pad(t, (0, 0, r, r), mode="reflect"), ky, groups=c)

    detail = x - blur(x)
    spread = blur(detail * detail).clamp_min(0.0).sqrt()
    return detail / spread.clamp_min(floor)


def _conv_block(c_in: int, c_out: int, stride: int, groups: int | None) -> list[nn.Module]:
    """3x3 conv, GroupNorm (when ``groups``), ReLU.

    GroupNorm, not BatchNorm, in the encoder: a frame's embedding must not depend on the
    other frames of its batch or on running statistics gathered from augmented training
    images, and per-map fine-tuning runs at batch 8 where batch statistics are noisy. The
    decoder has no normalisation: it is never run by the service, and with GroupNorm it sat
    on the mean-image plateau for ~100 more steps in our measurements.
    """
    if groups is None:
        return [nn.Conv2d(c_in, c_out, 3, stride, 1), nn.ReLU(inplace=True)]
    return [nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.GroupNorm(groups, c_out), nn.ReLU(inplace=True)]


class MappingEncoder(nn.Module):
    """The mapping autoencoder. ``encode`` is what the service runs; ``forward`` is for training.

    There are no skip connections across the bottleneck (the "UNet core" keeps its
    encoder/decoder symmetry but not its skips): a skip would hand the decoder the image's
    spatial detail directly, so it could reconstruct well while ignoring the code, and the
    code would stop having to describe the image, which is its whole job as a place
    descriptor (§2.2.2).
    """

    _contrast_taps: torch.Tensor  # a buffer (see __init__)

    def __init__(self, config: MapperConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or MapperConfig()
        self.metadata: dict[str, Any] = {}
        # spatial sizes (H, W) after each stage, so the decoder can upsample to exactly them
        sizes = [(config.image_height, config.image_width)]
        layers: list[nn.Module] = []
        c_in = 6 if config.input_norm == "both" else 3
        for stage, c_out in enumerate(config.channels):
            layers += _conv_block(c_in, c_out, 2, config.groups)
            if stage in config.extra_convs:
                layers += _conv_block(c_out, c_out, 1, config.groups)
            sizes.append((_conv_out(sizes[-1][0]), _conv_out(sizes[-1][1])))
            c_in = c_out
        self.features = nn.Sequential(*layers)
        # not persistent: a fixed function of the config, not a weight (nor part of the version)
        self.register_buffer("_contrast_taps", _gaussian_taps(config.contrast_sigma), persistent=False)
        self._sizes = sizes
        self._bottleneck_shape = (config.channels[-1], *sizes[-1])
        flat = math.prod(self._bottleneck_shape)
        self.to_stats = nn.Linear(flat, 2 * config.latent_dim)
        # start with sigma ~ 0.05 rather than ~ 1: a sampled code that is mostly noise teaches
        # the decoder to ignore the code (it settles on the mean image, which we saw on
        # synthetic drives); KL raises sigma as far as it pays, and see forward's noise_scale
        with torch.no_grad():
            self.to_stats.bias[config.latent_dim :].fill_(-6.0)

        self.from_code = nn.Linear(config.latent_dim, flat)
        up: list[nn.Module] = []
        widths = [*config.channels[::-1], config.channels[0]]
        for c_hi, c_lo in itertools.pairwise(widths):
            up.append(nn.Sequential(*_conv_block(c_hi, c_lo, 1, None)))
        self.up = nn.ModuleList(up)
        self.to_image = nn.Conv2d(config.channels[0], 3, 3, 1, 1)

    # ------------------------------------------------------------------ shapes

    def _check_input(self, x: torch.Tensor) -> None:
        c = self.config
        if x.dim() != 4 or tuple(x.shape[1:]) != (3, c.image_height, c.image_width):
            raise ShapeError(
                f"MappingEncoder: expected (B, 3, {c.image_height}, {c.image_width}) images in [0, 1], "
                f"got {tuple(x.shape)}; resize with models.mapper.prepare_images"
            )

    # ------------------------------------------------------------------ network

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Images -> (mu, logvar).

        Shape:
            - x: (B, 3, H, W) float in [0, 1], H x W = the config's image size
            - mu, logvar: (B, latent_dim)
        """
        self._check_input(x)
        if self.config.input_norm == "local_contrast":
            h = self.features(self._local_contrast(x))
        elif self.config.input_norm == "both":
            h = self.features(torch.cat([(x - 0.5) * 2.0, self._local_contrast(x)], dim=1))
        else:
            h = self.features((x - 0.5) * 2.0)
        stats = self.to_stats(h.flatten(1))
        mu, logvar = stats.chunk(2, dim=1)
        # a bounded log-variance keeps exp() finite early in training when KL is still large
        return mu, logvar.clamp(-12.0, 8.0)

    def _local_contrast(self, x: torch.Tensor) -> torch.Tensor:
        """The encoder's local-contrast channels, in the config's domain."""
        if self.config.contrast_domain == "log":
            x = torch.log(x + LOG_CONTRAST_OFFSET)
        return local_contrast(x, self._contrast_taps, self.config.contrast_floor)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Codes (B, latent_dim) -> reconstructions (B, 3, H, W) in [0, 1]."""
        if z.dim() != 2 or z.shape[1] != self.config.latent_dim:
            raise ShapeError(f"decode: expected (B, {self.config.latent_dim}) codes, got {tuple(z.shape)}")
        h = F.relu(self.from_code(z)).view(-1, *self._bottleneck_shape)
        # bilinear upsampling then a conv, rather than transposed convs: no checkerboard
        # artefacts, and odd sizes (13 -> 26 -> ... or 7 -> 13) come out exactly
        for block, size in zip(self.up, self._sizes[-2::-1], strict=True):
            h = block(F.interpolate(h, size=size, mode="bilinear", align_corners=False))
        return torch.sigmoid(self.to_image(h))

    def forward(self, x: torch.Tensor, noise_scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Images -> (recon, mu, logvar).

        With ``variational`` on and the module in training mode the decoder gets the
        reparameterised sample ``mu + noise_scale * exp(logvar / 2) * eps``; otherwise it
        gets ``mu`` (paper §3.3), so eval-mode reconstructions are deterministic either way.
        ``noise_scale`` < 1 is the trainer's warm-up (``MapperTrainConfig.warmup``):
        at initialisation the codes of different images differ by less than the sampling
        noise, and a decoder fed samples from the first step learns to ignore the code.

        Shape:
            - x: (B, 3, H, W) float in [0, 1]
            - recon: (B, 3, H, W) in [0, 1]; mu, logvar: (B, latent_dim)
        """
        mu, logvar = self.encode(x)
        sample = self.config.variational and self.training and noise_scale > 0
        z = mu + noise_scale * torch.exp(0.5 * logvar) * torch.randn_like(mu) if sample else mu
        return self.decode(z), mu, logvar

    def embedding_from_mu(self, mu: torch.Tensor) -> torch.Tensor:
        """The stored embedding of a code: ``mu``, L2-normalised when the config says so (see module doc)."""
        return F.normalize(mu, dim=-1, eps=1e-8) if self.config.normalize_embedding else mu

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """Images (B, 3, H, W) in [0, 1] -> embeddings (B, latent_dim)."""
        return self.embedding_from_mu(self.encode(x)[0])

    @property
    def embedding_dim(self) -> int:
        return self.config.latent_dim

    def encoder_parameters(self) -> int:
        """Parameters the service runs per frame (the encoder and the mu/logvar head)."""
        return sum(p.numel() for p in (*self.features.parameters(), *self.to_stats.parameters()))


# --------------------------------------------------------------------------- images


def resize_images(images: np.ndarray, config: MapperConfig) -> np.ndarray:
    """RGB uint8 images of any size -> uint8 at the network's size (cv2 INTER_AREA).

    Resizing is done here and only here, for training and inference alike, so that a
    keyframe embedded by the trainer and the same frame uploaded to the service produce the
    same code. (Feed it the service's 416x128 frames, as the trainer does, not camera-native
    ones: area resampling in one step or two differs slightly.)

    Shape: (B, H, W, 3) or (H, W, 3) uint8 -> (B, config.image_height, config.image_width, 3) uint8.
    """
    import cv2

    arr = np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ShapeError(f"resize_images: expected (B, H, W, 3) RGB images, got {arr.shape}")
    if arr.dtype != np.uint8:
        raise ShapeError(f"resize_images: expected uint8 images, got {arr.dtype}")
    size = (config.image_width, config.image_height)
    if arr.shape[1:3] == (size[1], size[0]):
        return arr
    return np.stack([cv2.resize(img, size, interpolation=cv2.INTER_AREA) for img in arr])


def to_tensor(images: np.ndarray, device: str | torch.device = "cpu") -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float32 in [0, 1] on ``device``."""
    x = torch.from_numpy(np.ascontiguousarray(images)).to(device)
    return x.permute(0, 3, 1, 2).float().div_(255.0)


def prepare_images(images: np.ndarray, config: MapperConfig, device: str | torch.device = "cpu") -> torch.Tensor:
    """RGB uint8 images of any size -> the network's input tensor (:func:`resize_images`, then [0, 1]).

    Shape:
        - images: (B, H, W, 3) uint8 RGB, or one (H, W, 3) image
        - output: (B, 3, config.image_height, config.image_width) float32 in [0, 1]
    """
    return to_tensor(resize_images(images, config), device)


@torch.inference_mode()
def embed_images(
    model: MappingEncoder,
    images: np.ndarray,
    device: str | torch.device = "cpu",
    batch_size: int = 64,
    camera: Intrinsics | None = None,
    view: Intrinsics | None = None,
    mount: np.ndarray | None = None,
) -> np.ndarray:
    """Embeddings of RGB uint8 images (any size), in eval mode, batch by batch.

    ``camera``, the images' intrinsics where known, has them resampled first to the camera the
    encoder was trained with (:func:`models.views.to_camera`), so that another vehicle's field
    of view or principal point does not move the scene in the frame. Without it the images are
    taken as they come, as from that camera. ``view`` resamples them to another camera instead
    (a narrow query's own, :func:`models.views.narrower_view`); ``camera`` defaults to the
    encoder's then. ``mount`` (R_car_camera, :func:`models.views.mount_rotation`) turns the
    images back to look straight ahead along the car, as the encoder's camera does (the
    identity, a camera declared straight ahead, leaves them as they are).

    Shape:
        - images: (B, H, W, 3) uint8
        - output: (B, latent_dim) float32, L2-normalised when the config says so
    """
    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ShapeError(f"embed_images: expected (B, H, W, 3) RGB images, got {arr.shape}")
    if mount is not None and np.allclose(mount, np.eye(3)):  # declared straight ahead: no turn
        mount = None
    if view is not None and len(arr):
        arr = to_camera(arr, camera or CANONICAL_CAMERA, view, mount)
    elif (camera is not None or mount is not None) and len(arr):
        arr = to_camera(arr, camera or CANONICAL_CAMERA, mount=mount)
    was_training = model.training
    model.eval()
    try:
        out = [
            model.embed(prepare_images(arr[s : s + batch_size], model.config, device)).float().cpu().numpy()
            for s in range(0, len(arr), batch_size)
        ]
    finally:
        model.train(was_training)
    if not out:
        return np.zeros((0, model.embedding_dim), np.float32)
    return np.concatenate(out).astype(np.float32, copy=False)


# --------------------------------------------------------------------------- checkpoints


def weights_version(model: nn.Module) -> str:
    """First 12 hex digits of the sha256 over the state dict (names, dtypes, shapes, bytes).

    The service records it on every keyframe so that embeddings of different encoders are
    never compared (ROADMAP: per-map fine-tuning swaps the encoder version).
    """
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:12]


@dataclass(frozen=True)
class MapperCheckpoint:
    """What :func:`read_mapper_checkpoint` returns: everything but the built model."""

    config: MapperConfig
    state_dict: dict[str, torch.Tensor]
    version: str
    metadata: dict[str, Any] = field(default_factory=dict)


def save_mapper(model: MappingEncoder, path: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write a self-describing checkpoint (config, weights, version, metadata) atomically.

    ``metadata`` should describe the training data, epochs, seeds and anything else a reader
    needs to judge the weights; it must hold plain Python values (str, int, float, bool,
    None, lists, tuples and dicts of those).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    payload = {
        "kind": CHECKPOINT_KIND,
        "format": CHECKPOINT_FORMAT,
        "config": model.config.to_dict(),
        "state_dict": state,
        "version": weights_version(model),
        "metadata": dict(metadata or {}),
        "torch_version": str(torch.__version__),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_mapper_checkpoint(path: str | Path) -> MapperCheckpoint:
    """Read and validate a mapper checkpoint without building the model.

    Raises:
        WeightsError: the file is missing, unreadable, not a mapper checkpoint, or its
            weights do not hash to the version recorded in it.
    """
    payload = read_checkpoint(path, CHECKPOINT_KIND, "mapper")
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise WeightsError(f"{path}: mapper checkpoint format {payload.get('format')!r}, expected {CHECKPOINT_FORMAT}")
    try:
        config = MapperConfig.from_dict(payload["config"])
        state = dict(payload["state_dict"])
        version = str(payload["version"])
    except (KeyError, TypeError, ConfigError) as exc:
        raise WeightsError(f"{path}: malformed mapper checkpoint ({exc})") from None
    metadata = dict(payload.get("metadata", {}))
    return MapperCheckpoint(config=config, state_dict=state, version=version, metadata=metadata)


def load_mapper(path: str | Path, device: str | torch.device = "cpu") -> MappingEncoder:
    """Rebuild a :class:`MappingEncoder` from its checkpoint alone, in eval mode.

    The returned model carries ``metadata`` (as saved, plus ``version`` and ``path``).

    Raises:
        WeightsError: see :func:`read_mapper_checkpoint`; also when the weights do not fit
            the stored config or hash to another version than the one recorded.
    """
    ckpt = read_mapper_checkpoint(path)
    model = MappingEncoder(ckpt.config)
    try:
        model.load_state_dict(ckpt.state_dict)
    except RuntimeError as exc:
        raise WeightsError(f"{path}: weights do not match the stored MapperConfig ({exc})") from None
    actual = weights_version(model)
    if actual != ckpt.version:
        raise WeightsError(f"{path}: weights hash to {actual}, but the checkpoint records {ckpt.version} (corrupt?)")
    model.metadata = {**ckpt.metadata, "version": actual, "path": str(path)}
    return model.to(device).eval()
