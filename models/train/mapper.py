"""Training of the mapping autoencoder on a map's keyframes (the paper's §3.3).

Loss per batch of keyframe triplets (k, k+a, k+b), the paper's a = 2, b = 12:

    L = L_recon + β · KL (when variational) + λ · EDL       (EDL: eq. 1, models.losses)

with Adam and a cosine-annealed learning rate from 1e-3 down to 1e-5, batch size 8
(triplets, so 24 images a step), as §3.3 has it. Triplets are drawn over the *keyframe*
sequence (keyframes picked from the poses by :mod:`models.keyframes`); positions are the
ground truth, or a VO trajectory when a pose file is given (§3.1: "or the odometry based
estimation").

Beyond the paper: the autoencoder is trained as a *denoising* one. The encoder sees a
photometrically augmented image (exposure gain, gamma, per-channel white balance, sensor
noise, a small blur) while the decoder must reconstruct the clean image, and EDL acts on
the codes of the augmented images. The code then has to describe the place, not the
lighting, which is what relocalization under another day's light needs. Where a sequence
comes with *variants* (the same drive rendered under another condition, in another lane or
from another vehicle's camera: ``models.data.synth.conditions``), the encoder's input is, with
probability ``variant_prob``, the same keyframe seen in a random variant, and the decoder must
still reconstruct the base image; EDL then pulls the code of that view towards its neighbours'
as seen in other variants. EDL alone never says that two views of one place are the same
place, so with variants there is also a cross-view place loss (``lambda_place``): each
triplet's first keyframe is seen once more, through a random variant, and that view's embedding
must lie nearer its keyframe's embedding in the batch than any other place's (InfoNCE, with the
same drive's keyframes within ``place_ignore_m`` left out). Random occluders
(``PhotometricAugment.occlusion_prob``: boxes of flat colour, as a parked van or a passing
truck) stand for the objects that change, and a veil towards a grey (``veil_prob``) for haze
and glare.

Validation (the criterion for keeping the best checkpoint) is place recognition, the
mapper's actual job (Fig. 6): frames that are *not* keyframes, photometrically perturbed
with a fixed seed, are matched to the nearest keyframe embedding; recall@1 is the share
whose match lies within ``val_radius_m`` of the frame's true position. Ties go to the lower
clean reconstruction + EDL loss on the database keyframes. The database is the keyframes of
``val_sequences`` when given (generalisation), otherwise those of the training sequences
(per-map fine-tuning, where the map's own frames are what matters). Each epoch also logs
how the correctly matched queries fare in the loose relocalization outlier test
(``true_match_*``), to calibrate its thresholds for this encoder.

``--init CKPT`` fine-tunes an existing encoder on one map's keyframes: in the paper the
mapping network is trained on the map's own keyframes, so its weights are the map.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812  (the universal spelling)
import typer

from models.data.kitti import KittiSequence, load_image, read_kitti_poses
from models.errors import ConfigError, DataFormatError
from models.keyframes import KeyframeConfig, select_keyframes
from models.losses import embedding_distance_loss, kl_divergence, place_contrastive_loss, reconstruction_loss
from models.mapper import (
    SERVICE_IMAGE_SIZE,
    MapperConfig,
    MappingEncoder,
    load_mapper,
    resize_images,
    save_mapper,
    to_tensor,
    weights_version,
)
from models.views import CANONICAL_CAMERA, to_camera

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "weights" / "mapper.pt"


@dataclass(frozen=True)
class PhotometricAugment:
    """Ranges of the photometric perturbation the encoder sees (denoising objective)."""

    gain: tuple[float, float] = (0.6, 1.5)  # exposure, log-uniform
    gamma: tuple[float, float] = (0.7, 1.4)  # log-uniform
    channel_gain: float = 0.08  # white balance: each channel x U(1 - c, 1 + c)
    bias: float = 0.05  # additive offset U(-b, b)
    noise_std: tuple[float, float] = (0.0, 0.03)
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.4, 1.0)
    # a veil towards a grey level (haze, fog, a low sun in the lens): y = c y + (1 - c) g, in a
    # share ``veil_prob`` of the images, with the contrast c in ``veil_contrast``
    veil_prob: float = 0.0
    veil_contrast: tuple[float, float] = (0.4, 0.9)
    veil_grey: tuple[float, float] = (0.3, 0.8)
    # up to ``occluders`` boxes per image, each up to a quarter of the width and half the height
    occlusion_prob: float = 0.0
    occluders: int = 2

    def __call__(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Perturb (B, 3, H, W) images in [0, 1]; randomness only from ``generator`` (on CPU)."""
        b = x.shape[0]

        def u(lo: float, hi: float, *shape: int) -> torch.Tensor:
            return (torch.rand((b, *shape), generator=generator) * (hi - lo) + lo).to(x.device)

        def log_u(lo: float, hi: float) -> torch.Tensor:
            return u(math.log(lo), math.log(hi), 1, 1, 1).exp()

        y = x.clamp_min(1e-6).pow(log_u(*self.gamma))
        y = y * log_u(*self.gain) * u(1 - self.channel_gain, 1 + self.channel_gain, 3, 1, 1)
        y = y + u(-self.bias, self.bias, 1, 1, 1)
        blur = (torch.rand(b, generator=generator) < self.blur_prob).to(x.device)
        if bool(blur.any()):
            y = torch.where(blur[:, None, None, None], _gaussian_blur(y, u(*self.blur_sigma)), y)
        noise = torch.randn(y.shape, generator=generator).to(x.device) * u(*self.noise_std, 1, 1, 1)
        y = (y + noise).clamp(0.0, 1.0)
        if self.veil_prob > 0:
            veiled = (torch.rand(b, generator=generator) < self.veil_prob).to(x.device)[:, None, None, None]
            c, g = u(*self.veil_contrast, 1, 1, 1), u(*self.veil_grey, 1, 1, 1)
            y = torch.where(veiled, c * y + (1 - c) * g, y)
        if self.occlusion_prob > 0:
            y = _occlude(y, self.occlusion_prob, self.occluders, generator)
        return y


PADDINGS = ("border", "reflection")  # ViewAugment.padding, as torch's grid_sample names them


@dataclass(frozen=True)
class ViewAugment:
    """Another vehicle's camera at the same place, as far as one image can show it: the camera
    turned by a yaw, pitch and roll drawn uniformly within the ranges, and its focal length
    scaled by a log-uniform factor, applied as the homography of :mod:`models.views` (what the
    original did not see is filled as ``padding`` says), in a share ``prob`` of the images.
    ``tan_half_fov`` is the training images' horizontal half field of view (KITTI's camera:
    the service's frames are resampled to it before they are embedded)."""

    prob: float = 0.0
    yaw_deg: float = 6.0
    pitch_deg: float = 3.0
    roll_deg: float = 1.5
    focal_scale: tuple[float, float] = (0.87, 1.15)
    tan_half_fov: float = CANONICAL_CAMERA.width / (2 * CANONICAL_CAMERA.fx)
    # what fills the rays the original did not see: its border repeated ("border", as
    # models.views.to_camera fills a narrow lens's frame) or mirrored ("reflection")
    padding: str = "reflection"

    def __call__(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Warp (B, 3, H, W) images; randomness only from ``generator`` (on CPU)."""
        b = x.shape[0]
        if self.prob <= 0:
            return x
        r = torch.rand((b, 5), generator=generator, dtype=torch.float64)
        on = r[:, 0] < self.prob
        if not bool(on.any()):
            return x
        yaw, pitch, roll = (
            (2 * r[:, i] - 1) * lim for i, lim in ((1, self.yaw_deg), (2, self.pitch_deg), (3, self.roll_deg))
        )
        lo, hi = math.log(self.focal_scale[0]), math.log(self.focal_scale[1])
        warped = self.warp(x, yaw, pitch, roll, torch.exp(lo + (hi - lo) * r[:, 4]))
        return torch.where(on.to(x.device)[:, None, None, None], warped, x)

    def warp(
        self,
        x: torch.Tensor,
        yaw_deg: torch.Tensor,
        pitch_deg: torch.Tensor,
        roll_deg: torch.Tensor,
        scale: torch.Tensor,
    ) -> torch.Tensor:
        """(B, 3, H, W) images as a camera turned by the (B,) angles (degrees) and with its focal
        length times ``scale`` (B,) would see them."""
        b, _, h, w = x.shape
        rot = _rotation_yxz(*(torch.deg2rad(a.double()) for a in (yaw_deg, pitch_deg, roll_deg)))
        scale = scale.double()
        # rays of the new camera's pixels, in normalised image coordinates (x / z, y / z) on the
        # grid_sample convention (align_corners=False): u = tan_h * (2 (i + 0.5) / w - 1)
        tan_h, tan_v = self.tan_half_fov, self.tan_half_fov * h / w
        us = (torch.arange(w, dtype=torch.float64) + 0.5) * 2 / w - 1
        vs = (torch.arange(h, dtype=torch.float64) + 0.5) * 2 / h - 1
        gv, gu = torch.meshgrid(vs, us, indexing="ij")
        rays = torch.stack([gu * tan_h, gv * tan_v, torch.ones_like(gu)], -1).reshape(1, -1, 3)
        rays = rays * torch.stack([1 / scale, 1 / scale, torch.ones_like(scale)], -1)[:, None, :]
        src = torch.einsum("bij,bnj->bni", rot, rays)
        z = src[..., 2].clamp_min(1e-6)
        grid = torch.stack([src[..., 0] / z / tan_h, src[..., 1] / z / tan_v], -1).reshape(b, h, w, 2)
        return F.grid_sample(
            x, grid.to(x.dtype).to(x.device), mode="bilinear", padding_mode=self.padding, align_corners=False
        )


def _rotation_yxz(yaw: torch.Tensor, pitch: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotations R_y(yaw) R_x(pitch) R_z(roll) in the camera frame (x right, y down, z ahead)."""
    c, s = torch.cos, torch.sin
    one, zero = torch.ones_like(yaw), torch.zeros_like(yaw)
    ry = torch.stack([c(yaw), zero, s(yaw), zero, one, zero, -s(yaw), zero, c(yaw)], -1).reshape(-1, 3, 3)
    rx = torch.stack([one, zero, zero, zero, c(pitch), -s(pitch), zero, s(pitch), c(pitch)], -1).reshape(-1, 3, 3)
    rz = torch.stack([c(roll), -s(roll), zero, s(roll), c(roll), zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return ry @ rx @ rz


def _occlude(x: torch.Tensor, prob: float, boxes: int, generator: torch.Generator) -> torch.Tensor:
    """Paint up to ``boxes`` flat-coloured rectangles into each image chosen with ``prob``."""
    b, _, h, w = x.shape
    ys = torch.arange(h, device=x.device)[None, :, None]
    xs = torch.arange(w, device=x.device)[None, None, :]
    y = x
    for _ in range(boxes):
        r = torch.rand((b, 7), generator=generator).to(x.device)
        on = r[:, 0] < prob
        bw, bh = (0.05 + 0.2 * r[:, 1]) * w, (0.15 + 0.35 * r[:, 2]) * h
        x0, y0 = r[:, 3] * (w - bw), h * 0.3 + r[:, 4] * (h * 0.7 - bh).clamp_min(0)
        inside = (xs >= x0[:, None, None]) & (xs < (x0 + bw)[:, None, None])
        inside = inside & (ys >= y0[:, None, None]) & (ys < (y0 + bh)[:, None, None]) & on[:, None, None]
        colour = torch.rand((b, 3, 1, 1), generator=generator).to(x.device) * 0.8 + 0.1
        y = torch.where(inside[:, None], colour, y)
    return y


def _gaussian_blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Separable 5-tap Gaussian blur with one sigma per image: (B, C, H, W), sigma (B,)."""
    b, c, h, w = x.shape
    taps = torch.arange(-2, 3, dtype=x.dtype, device=x.device)
    k = torch.exp(-(taps[None] ** 2) / (2 * sigma[:, None] ** 2))
    k = (k / k.sum(1, keepdim=True)).repeat_interleave(c, 0)  # (B*C, 5)
    y = x.reshape(1, b * c, h, w)
    y = F.conv2d(F.pad(y, (2, 2, 0, 0), mode="replicate"), k[:, None, None, :], groups=b * c)
    y = F.conv2d(F.pad(y, (0, 0, 2, 2), mode="replicate"), k[:, None, :, None], groups=b * c)
    return y.reshape(b, c, h, w)


@dataclass(frozen=True)
class MapperTrainConfig:
    model: MapperConfig = field(default_factory=MapperConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    epochs: int = 10
    batch_size: int = 8  # triplets per step
    lr_max: float = 1e-3
    lr_min: float = 1e-5
    # KL is summed over the 128 latent dims while L1 is a per-pixel mean: a small β keeps
    # the posterior from collapsing the code the search depends on
    beta: float = 1e-4
    # share of the training steps over which the regularisers (the VAE's sampling noise, β
    # and λ) ramp from 0 to full, so training starts as a plain autoencoder. Without it the
    # decoder stalls on the mean image: at initialisation the codes of different images
    # differ by less than the noise, and Adam turns even a tiny KL gradient into full-size
    # steps that shrink mu before reconstruction has a use for it (measured on synthetic
    # drives: no progress in 125 steps without the ramp, steady progress with it); EDL on
    # top slows it further. EDL is the paper's "secondary regularization component" (§3.1).
    warmup: float = 0.3
    lambda_edl: float = 0.1
    triplet_a: int = 2
    triplet_b: int = 12
    edl_min_baseline_m: float = 0.1
    denoise: bool = True
    augment: PhotometricAugment = field(default_factory=lambda: PhotometricAugment(veil_prob=0.3, occlusion_prob=0.3))
    # another vehicle's camera turned and zoomed (ViewAugment), on the encoder's inputs and on
    # the place loss's second views, with the photometric augmentation: in a quarter of them,
    # where half cost dusk and winter 11 points (BENCHMARKS §12d)
    view: ViewAugment = field(default_factory=lambda: ViewAugment(prob=0.25))
    # where a sequence has variants: the share of inputs taken from a random variant
    variant_prob: float = 0.6
    # where a sequence has variants, the cross-view place loss (models.losses.
    # place_contrastive_loss): each triplet's first keyframe seen once more, in a random variant,
    # must embed nearest its own view of the batch. Its weight (ramped in with the warm-up like
    # EDL's), its temperature, and the radius within which another keyframe of the same drive
    # counts as neither the same place nor another (the recall's 5 m, and the outlier test's 10)
    lambda_place: float = 1.0
    place_temperature: float = 0.1
    place_ignore_m: float = 10.0
    grad_clip: float = 5.0
    val_sequences: tuple[str, ...] = ()
    val_queries: int = 200
    val_radius_m: float = 5.0
    val_photometric: bool = True
    seed: int = 0
    device: str = "cpu"
    threads: int = 2
    progress: bool = True

    def validate(self) -> None:
        if not 0 < self.triplet_a < self.triplet_b:
            raise ConfigError(f"triplets need 0 < a < b, got a={self.triplet_a}, b={self.triplet_b}")
        if self.epochs < 0 or self.batch_size < 1:
            raise ConfigError(f"epochs must be >= 0 and batch_size >= 1, got {self.epochs}, {self.batch_size}")
        if not 0 < self.lr_min <= self.lr_max:
            raise ConfigError(f"need 0 < lr_min <= lr_max, got {self.lr_min}, {self.lr_max}")
        if not 0.0 <= self.warmup <= 1.0:
            raise ConfigError(f"warmup is a share of the steps in [0, 1], got {self.warmup}")
        if self.beta < 0 or self.lambda_edl < 0:
            raise ConfigError(f"loss weights must be >= 0, got beta={self.beta}, lambda_edl={self.lambda_edl}")
        if not 0.0 <= self.variant_prob <= 1.0:
            raise ConfigError(f"variant_prob is a probability, got {self.variant_prob}")
        v = self.view
        if not 0.0 <= v.prob <= 1.0 or min(v.yaw_deg, v.pitch_deg, v.roll_deg) < 0:
            raise ConfigError(f"the view augmentation needs a probability and ranges >= 0, got {v}")
        if not 0 < v.focal_scale[0] <= v.focal_scale[1] or v.tan_half_fov <= 0 or v.padding not in PADDINGS:
            raise ConfigError(
                f"the view augmentation needs 0 < focal_scale[0] <= [1], tan_half_fov > 0 and padding in "
                f"{PADDINGS}, got {v}"
            )
        if self.lambda_place < 0 or self.place_temperature <= 0 or self.place_ignore_m < 0:
            raise ConfigError(
                f"need lambda_place >= 0, place_temperature > 0 and place_ignore_m >= 0, got {self.lambda_place}, "
                f"{self.place_temperature}, {self.place_ignore_m}"
            )


@dataclass
class KeyframeData:
    """One sequence's keyframes, loaded once: the whole of a map fits in memory."""

    name: str
    frames: np.ndarray  # (K,) frame indices of the keyframes
    images: np.ndarray  # (K, h, w, 3) uint8 at the mapper's size
    positions: np.ndarray  # (K, 3) metres
    pose_source: str
    query_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    query_images: np.ndarray | None = None  # (Q, h, w, 3) uint8, non-keyframes for validation
    query_positions: np.ndarray | None = None
    # the same keyframes in other renders of the drive: (V, K, h, w, 3) uint8 and (V, K, 3)
    variant_images: np.ndarray | None = None
    variant_positions: np.ndarray | None = None


@dataclass
class TrainResult:
    checkpoint: Path
    best: dict[str, Any]
    history: list[dict[str, Any]]


def _load_images(
    seq: KittiSequence, frames: np.ndarray, model_conf: MapperConfig, desc: str, progress: bool
) -> np.ndarray:
    it: Any = frames
    if progress:
        from tqdm import tqdm

        it = tqdm(frames, desc=desc, unit="img", leave=False)
    # read at the service's size first, seen through the encoder's camera (another vehicle's
    # render is resampled to it), then the mapper's own resize: the same path as an upload
    camera = seq.intrinsics.scaled(*SERVICE_IMAGE_SIZE)

    def one(f: int) -> np.ndarray:
        return resize_images(to_camera(load_image(seq.image_paths[f], SERVICE_IMAGE_SIZE)[None], camera), model_conf)[0]

    return np.stack([one(int(f)) for f in it])


def load_keyframes(
    root: str | Path,
    sequence: str,
    conf: MapperTrainConfig,
    pose_file: str | Path | None = None,
    with_queries: bool = False,
    variants: Sequence[str] = (),
) -> KeyframeData:
    """Select a sequence's keyframes from its poses and load their images (and validation queries).

    ``variants`` are other renders of the same drive (as many frames; their own pose files
    give their positions). Their images of the keyframes are loaded too, and with
    ``with_queries`` so are their images of the query frames, which join the queries.
    """
    seq = KittiSequence.open(root, sequence)
    if pose_file is not None:
        poses = read_kitti_poses(pose_file)
        if len(poses) != len(seq):
            raise DataFormatError(pose_file, f"{len(poses)} poses for {len(seq)} images of sequence {sequence}")
        source = f"file:{Path(pose_file).name}"
    else:
        poses = seq.require_poses()
        source = "ground truth"
    frames = select_keyframes(poses, None, conf.keyframes)
    data = KeyframeData(
        name=sequence,
        frames=frames,
        images=_load_images(seq, frames, conf.model, f"keyframes {sequence}", conf.progress),
        positions=poses[frames, :3, 3].copy(),
        pose_source=source,
    )
    if with_queries and conf.val_queries > 0:
        rest = np.setdiff1d(np.arange(len(seq)), frames)
        if len(rest):
            pick = rest[np.unique(np.linspace(0, len(rest) - 1, min(conf.val_queries, len(rest))).round().astype(int))]
            data.query_frames = pick
            data.query_images = _load_images(seq, pick, conf.model, f"queries {sequence}", conf.progress)
            data.query_positions = poses[pick, :3, 3].copy()
    images, positions = [], []
    for name in variants:
        other = KittiSequence.open(root, name)
        other_poses = other.require_poses()
        if len(other) != len(seq):
            raise DataFormatError(other.root, f"variant {name} has {len(other)} frames, {sequence} has {len(seq)}")
        images.append(_load_images(other, frames, conf.model, f"keyframes {name}", conf.progress))
        positions.append(other_poses[frames, :3, 3])
        if data.query_images is not None and data.query_positions is not None and len(data.query_frames):
            q = _load_images(other, data.query_frames, conf.model, f"queries {name}", conf.progress)
            data.query_images = np.concatenate([data.query_images, q])
            data.query_positions = np.concatenate([data.query_positions, other_poses[data.query_frames, :3, 3]])
    if images:
        data.variant_images, data.variant_positions = np.stack(images), np.stack(positions)
    return data


def triplets(data: Sequence[KeyframeData], a: int, b: int) -> np.ndarray:
    """All (sequence, k, k+a, k+b) keyframe triplets, (T, 4) int64."""
    rows = [(s, k, k + a, k + b) for s, d in enumerate(data) for k in range(len(d.frames) - b)]
    return np.asarray(rows, dtype=np.int64).reshape(-1, 4)


def _batches(items: np.ndarray, size: int, rng: np.random.Generator | None) -> Iterator[np.ndarray]:
    order = rng.permutation(len(items)) if rng is not None else np.arange(len(items))
    for s in range(0, len(order), size):
        yield items[order[s : s + size]]


def _triplet_batch(data: Sequence[KeyframeData], rows: np.ndarray, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Images (3B, 3, h, w) ordered [i..., a..., b...] and positions (3B, 3)."""
    imgs, pos = [], []
    for col in (1, 2, 3):
        imgs.append(np.stack([data[s].images[r[col]] for s, r in zip(rows[:, 0], rows, strict=True)]))
        pos.append(np.stack([data[s].positions[r[col]] for s, r in zip(rows[:, 0], rows, strict=True)]))
    x = to_tensor(np.concatenate(imgs), device)
    return x, torch.from_numpy(np.concatenate(pos)).float().to(device)


def _second_views(
    data: Sequence[KeyframeData], rows: np.ndarray, rng: np.random.Generator, device: str
) -> torch.Tensor:
    """Another view (B, 3, h, w) of each triplet's first keyframe, for the place loss: the keyframe
    in a random variant of its sequence, or its base image where the sequence has none."""
    imgs = []
    for s, r in zip(rows[:, 0], rows, strict=True):
        d, k = data[s], r[1]
        if d.variant_images is not None:
            imgs.append(d.variant_images[int(rng.integers(len(d.variant_images))), k])
        else:
            imgs.append(d.images[k])
    return to_tensor(np.stack(imgs), device)


def _place_ignore(data: Sequence[KeyframeData], rows: np.ndarray, radius_m: float, device: str) -> torch.Tensor:
    """(B, 3B) bool: for each triplet's first keyframe, the batch's keyframes (laid out as
    :func:`_triplet_batch`'s) of the same drive within ``radius_m`` of it, itself excepted, which
    the place loss counts neither as the same place nor as another. Positions are the base drive's."""
    seq = np.tile(rows[:, 0], 3)
    pos = np.concatenate(
        [np.stack([data[s].positions[r[col]] for s, r in zip(rows[:, 0], rows, strict=True)]) for col in (1, 2, 3)]
    )
    b = len(rows)
    near = np.linalg.norm(pos[:b, None] - pos[None], axis=2) < radius_m
    ignore = near & (seq[:b, None] == seq[None])
    ignore[np.arange(b), np.arange(b)] = False
    return torch.from_numpy(ignore).to(device)


def _variant_inputs(
    data: Sequence[KeyframeData], rows: np.ndarray, prob: float, rng: np.random.Generator, device: str
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The encoder's inputs for a triplet batch where some come from variants: images (3B, 3, h, w)
    and positions (3B, 3) laid out as :func:`_triplet_batch`'s, each element replaced with
    probability ``prob`` by the same keyframe in a random variant of its sequence; None when
    no sequence of the batch has variants."""
    if not any(data[s].variant_images is not None for s in np.unique(rows[:, 0])):
        return None
    imgs, pos = [], []
    for col in (1, 2, 3):
        for s, r in zip(rows[:, 0], rows, strict=True):
            d, k = data[s], r[col]
            if d.variant_images is not None and d.variant_positions is not None and rng.random() < prob:
                v = int(rng.integers(len(d.variant_images)))
                imgs.append(d.variant_images[v, k])
                pos.append(d.variant_positions[v, k])
            else:
                imgs.append(d.images[k])
                pos.append(d.positions[k])
    return to_tensor(np.stack(imgs), device), torch.from_numpy(np.stack(pos)).float().to(device)


def mapper_loss(
    model: MappingEncoder,
    clean: torch.Tensor,
    noisy: torch.Tensor,
    positions: torch.Tensor,
    conf: MapperTrainConfig,
    warmup: float = 1.0,
    second: torch.Tensor | None = None,
    place_ignore: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The terms on one batch of triplets laid out as [i..., a..., b...] (see _triplet_batch).

    ``warmup`` in [0, 1] scales the VAE's sampling noise, β and the λs (``MapperTrainConfig.warmup``).
    ``second`` (B, 3, h, w) are other views of the B first keyframes, for the cross-view place
    loss, with ``place_ignore`` (B, 3B) its :func:`_place_ignore`; without them that term is 0.
    """
    recon, mu, logvar = model(noisy, noise_scale=warmup)
    terms = {"recon": reconstruction_loss(recon, clean)}
    terms["kl"] = kl_divergence(mu, logvar) if model.config.variational else torch.zeros((), device=clean.device)
    # EDL on the stored embedding (normalised mu), the geometry the search will use
    embeddings = model.embedding_from_mu(mu)
    E_i, E_a, E_b = embeddings.chunk(3)
    p_i, p_a, p_b = positions.chunk(3)
    terms["edl"] = embedding_distance_loss(E_i, E_a, E_b, p_i, p_a, p_b, min_baseline_m=conf.edl_min_baseline_m)
    if second is not None and place_ignore is not None:
        anchors = torch.arange(len(second), device=second.device)  # the i slot of each triplet
        terms["place"] = place_contrastive_loss(
            model.embed(second), embeddings, anchors, place_ignore, conf.place_temperature
        )
    else:
        terms["place"] = torch.zeros((), device=clean.device)
    beta = conf.beta * warmup if model.config.variational else 0.0
    terms["loss"] = (
        terms["recon"]
        + beta * terms["kl"]
        + warmup * (conf.lambda_edl * terms["edl"] + conf.lambda_place * terms["place"])
    )
    return terms


@torch.no_grad()
def _embed(
    model: MappingEncoder, images: np.ndarray, device: str, augment: PhotometricAugment | None, seed: int
) -> np.ndarray:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for s in range(0, len(images), 64):
        x = to_tensor(images[s : s + 64], device)
        if augment is not None:
            x = augment(x, gen)
        out.append(model.embed(x).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.embedding_dim), np.float32)


@torch.no_grad()
def evaluate(model: MappingEncoder, data: Sequence[KeyframeData], conf: MapperTrainConfig) -> dict[str, float]:
    """Validation metrics: place-recognition recall@1 of non-keyframes, and the clean loss on keyframes.

    Also the loose relocalization statistics (models.reloc.match_statistics with its default
    config) of the correctly matched queries: their median ratio and z-score and the share
    that the default outlier test accepts. These say how this encoder's true matches sit
    against the test's thresholds, the numbers to calibrate ``LooseRelocConfig`` by.
    """
    from models.reloc import LooseRelocConfig, match_statistics

    model.eval()
    augment = conf.augment if conf.val_photometric else None
    loose = LooseRelocConfig()
    hits, total = 0, 0
    ratios: list[float] = []
    zs: list[float] = []
    accepted: list[bool] = []
    for d in data:
        if d.query_images is None or d.query_positions is None or not len(d.query_images):
            continue
        db = _embed(model, d.images, conf.device, None, conf.seed)
        q = _embed(model, d.query_images, conf.device, augment, conf.seed + 1)
        dist = np.sqrt(np.maximum(((q[:, None, :] - db[None]) ** 2).sum(-1), 0.0))
        nearest = dist.argmin(1)
        err = np.linalg.norm(d.positions[nearest] - d.query_positions, axis=1)
        ok = err <= conf.val_radius_m
        hits += int(ok.sum())
        total += len(q)
        for j in np.flatnonzero(ok):
            c, ratio, z = match_statistics(
                float(dist[j, nearest[j]]), d.positions[nearest[j]], dist[j], d.positions, loose
            )
            accepted.append(c >= 0.5)
            if ratio is not None and z is not None:
                ratios.append(ratio)
                zs.append(z)
    losses: dict[str, list[float]] = {"recon": [], "edl": []}
    rows = triplets(data, conf.triplet_a, conf.triplet_b)
    for batch in _batches(rows, 32, None):
        x, pos = _triplet_batch(data, batch, conf.device)
        terms = mapper_loss(model, x, x, pos, conf)
        for k in losses:
            losses[k].append(float(terms[k].detach()) * len(batch))
    n = max(len(rows), 1)
    recon, edl = sum(losses["recon"]) / n, sum(losses["edl"]) / n
    return {
        "recall_at_1": hits / total if total else math.nan,
        "queries": float(total),
        "recon": recon,
        "edl": edl,
        "loss": recon + conf.lambda_edl * edl,
        "true_match_ratio_median": float(np.median(ratios)) if ratios else math.nan,
        "true_match_z_median": float(np.median(zs)) if zs else math.nan,
        "true_match_accepted": float(np.mean(accepted)) if accepted else math.nan,
    }


def _is_better(new: Mapping[str, float], old: Mapping[str, float] | None) -> bool:
    """Higher recall@1 wins; equal (or no) recall falls back to the lower clean loss."""
    if old is None:
        return True
    r_new, r_old = new["recall_at_1"], old["recall_at_1"]
    if math.isfinite(r_new) and math.isfinite(r_old) and r_new != r_old:
        return r_new > r_old
    return new["loss"] < old["loss"]


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def train_mapper(
    conf: MapperTrainConfig,
    data_root: str | Path,
    sequences: Sequence[str],
    out: str | Path,
    *,
    init: str | Path | None = None,
    pose_files: Mapping[str, str | Path] | None = None,
    variants: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """Train (or with ``init``, fine-tune) the mapper on the keyframes of KITTI-format sequences.

    ``variants`` maps a training or validation sequence to its other renders (see the module
    docstring); a validation sequence's variants' frames join its queries.

    Writes the best checkpoint (by the validation criterion of the module docstring) to
    ``out``, the last one beside it as ``<out stem>.last.pt`` and one JSON line of losses
    per epoch to ``<out stem>.log.jsonl``; returns ``out``. ``pose_files`` maps a sequence
    to a KITTI pose file (e.g. a VO trajectory) used instead of its ground truth.
    """
    conf.validate()
    if not sequences:
        raise ConfigError("train_mapper needs at least one sequence")
    root, out = Path(data_root), Path(out)
    torch.manual_seed(conf.seed)
    if conf.device == "cpu":
        torch.set_num_threads(conf.threads)
    rng = np.random.default_rng(conf.seed)
    gen = torch.Generator().manual_seed(conf.seed)

    init_version: str | None = None
    if init is not None:
        model = load_mapper(init, conf.device)
        init_version = weights_version(model)
        conf = dataclasses.replace(conf, model=model.config)  # the checkpoint's architecture wins
    else:
        model = MappingEncoder(conf.model).to(conf.device)

    pose_files = dict(pose_files or {})
    unknown = set(pose_files) - set(sequences)
    if unknown:
        raise ConfigError(f"pose files given for sequences that are not trained on: {sorted(unknown)}")
    variants = dict(variants or {})
    unknown = set(variants) - set(sequences) - set(conf.val_sequences)
    if unknown:
        raise ConfigError(f"variants given for sequences that are neither trained nor validated on: {sorted(unknown)}")
    train = [
        load_keyframes(
            root, s, conf, pose_files.get(s), with_queries=not conf.val_sequences, variants=variants.get(s, ())
        )
        for s in sequences
    ]
    val = [
        load_keyframes(root, s, conf, with_queries=True, variants=variants.get(s, ())) for s in conf.val_sequences
    ] or train
    rows = triplets(train, conf.triplet_a, conf.triplet_b)
    if not len(rows):
        sizes = {d.name: len(d.frames) for d in train}
        raise ConfigError(
            f"no keyframe triplets: sequences have {sizes} keyframes, each needs more than b={conf.triplet_b}"
        )

    steps_per_epoch = math.ceil(len(rows) / conf.batch_size)
    total_steps, step = steps_per_epoch * conf.epochs, 0
    opt = torch.optim.Adam(model.parameters(), lr=conf.lr_max)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=max(1, steps_per_epoch * conf.epochs), eta_min=conf.lr_min
    )
    description = {
        "data_root": str(root.resolve()),
        "sequences": list(sequences),
        "keyframes": {d.name: len(d.frames) for d in train},
        "pose_source": {d.name: d.pose_source for d in train},
        "triplets": len(rows),
        "variants": {name: list(v) for name, v in variants.items()},
        "val_sequences": list(conf.val_sequences),
        "val_queries": {d.name: len(d.query_frames) for d in val},
    }
    meta_base: dict[str, Any] = {
        "training_data": description,
        "train_config": _jsonable(conf),
        "seed": conf.seed,
        "init": None if init is None else {"path": str(init), "version": init_version},
        "torch": str(torch.__version__),
    }
    last_path = out.with_name(out.stem + ".last.pt")
    log_path = out.with_name(out.stem + ".log.jsonl")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_path.write_text("")
    history: list[dict[str, Any]] = []
    best: dict[str, Any] | None = None
    t0 = time.time()

    def checkpoint_meta(epoch: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
        return {**meta_base, "epochs": epoch, "val": _jsonable(dict(metrics)), "created": time.time()}

    if conf.epochs == 0 or init is not None:
        # the starting point is a candidate too: fine-tuning must not leave a worse map behind
        start = evaluate(model, val, conf)
        history.append({"epoch": 0, "val": _jsonable(start)})
        best = {**start, "epoch": 0}
        save_mapper(model, out, checkpoint_meta(0, start))

    for epoch in range(1, conf.epochs + 1):
        model.train()
        sums: dict[str, float] = {"loss": 0.0, "recon": 0.0, "kl": 0.0, "edl": 0.0, "place": 0.0}
        it: Any = _batches(rows, conf.batch_size, rng)
        if conf.progress:
            from tqdm import tqdm

            it = tqdm(it, total=steps_per_epoch, desc=f"mapper epoch {epoch}/{conf.epochs}", leave=False)
        seen = 0
        for batch in it:
            clean, pos = _triplet_batch(train, batch, conf.device)
            inputs = _variant_inputs(train, batch, conf.variant_prob, rng, conf.device)
            if inputs is not None:  # EDL on where each view was taken: a lane's offset is real
                seen_from, pos = inputs
            else:
                seen_from = clean
            noisy = conf.augment(conf.view(seen_from, gen), gen) if conf.denoise else seen_from
            second = ignore = None
            if inputs is not None and conf.lambda_place > 0:
                second = _second_views(train, batch, rng, conf.device)
                second = conf.augment(conf.view(second, gen), gen) if conf.denoise else second
                ignore = _place_ignore(train, batch, conf.place_ignore_m, conf.device)
            warm = conf.warmup * total_steps
            terms = mapper_loss(
                model,
                clean,
                noisy,
                pos,
                conf,
                warmup=min(1.0, step / warm) if warm else 1.0,
                second=second,
                place_ignore=ignore,
            )
            step += 1
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), conf.grad_clip)
            opt.step()
            sched.step()
            seen += len(batch)
            for k in sums:
                sums[k] += float(terms[k].detach()) * len(batch)
            if conf.progress:
                it.set_postfix(
                    loss=f"{sums['loss'] / seen:.4f}",
                    edl=f"{sums['edl'] / seen:.3f}",
                    place=f"{sums['place'] / seen:.3f}",
                )
        metrics = evaluate(model, val, conf)
        entry = {
            "epoch": epoch,
            "train": {k: v / max(seen, 1) for k, v in sums.items()},
            "val": _jsonable(metrics),
            "lr": opt.param_groups[0]["lr"],
            "elapsed_s": round(time.time() - t0, 1),
        }
        history.append(entry)
        with log_path.open("a") as fh:
            fh.write(json.dumps(entry) + "\n")
        if conf.progress:
            from tqdm import tqdm

            tqdm.write(
                f"epoch {epoch}: loss {entry['train']['loss']:.4f} (recon {entry['train']['recon']:.4f}, "
                f"edl {entry['train']['edl']:.3f}, place {entry['train']['place']:.3f})  "
                f"val recall@1 {metrics['recall_at_1']:.3f}  "
                f"val loss {metrics['loss']:.4f}"
            )
        save_mapper(model, last_path, checkpoint_meta(epoch, metrics))
        if _is_better(metrics, best):
            best = {**metrics, "epoch": epoch}
            save_mapper(model, out, checkpoint_meta(epoch, metrics))
    return out


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def train_mapper_command(
    data: Annotated[Path, typer.Option(help="KITTI-format root.")],
    sequences: Annotated[str, typer.Option(help="Comma-separated sequences whose keyframes are trained on.")],
    out: Annotated[Path, typer.Option(help="Where the best checkpoint goes.")] = DEFAULT_OUT,
    val: Annotated[
        str, typer.Option(help="Comma-separated held-out sequences for validation (default: the training ones).")
    ] = "",
    init: Annotated[
        Path | None, typer.Option(help="Fine-tune this mapper checkpoint on the given map instead of training anew.")
    ] = None,
    poses: Annotated[
        Path | None, typer.Option(help="KITTI pose file (e.g. VO) used instead of ground truth; one sequence only.")
    ] = None,
    epochs: Annotated[int, typer.Option(help="Epochs (the paper: 10).")] = 10,
    batch_size: Annotated[int, typer.Option(help="Keyframe triplets per step (the paper: 8).")] = 8,
    variational: Annotated[bool, typer.Option(help="Sample the code in training (VAE) or pass mu only.")] = True,
    input_norm: Annotated[
        str, typer.Option(help="What the encoder sees: none (the image), local_contrast or both (BENCHMARKS §12a).")
    ] = "both",
    contrast_domain: Annotated[
        str, typer.Option(help="Where the local contrast is taken: linear or log (of the image).")
    ] = "log",
    contrast_floor: Annotated[
        float, typer.Option(help="Local spread under which a patch counts as flat (log units in the log domain).")
    ] = 0.1,
    beta: Annotated[float, typer.Option(help="KL weight.")] = 1e-4,
    lambda_edl: Annotated[float, typer.Option(help="EDL weight.")] = 0.1,
    triplet_a: Annotated[int, typer.Option(help="EDL triplet offset a (paper: 2).")] = 2,
    triplet_b: Annotated[int, typer.Option(help="EDL triplet offset b (paper: 12).")] = 12,
    kf_translation_m: Annotated[float, typer.Option(help="Keyframe translation threshold.")] = 1.5,
    kf_rotation_deg: Annotated[float, typer.Option(help="Keyframe rotation threshold.")] = 5.0,
    denoise: Annotated[bool, typer.Option(help="Photometrically augment the encoder's input (recommended).")] = True,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Train the mapping autoencoder (recon + β·KL + λ·EDL) on the keyframes of KITTI-format sequences."""
    seqs = _csv(sequences)
    if poses is not None and len(seqs) != 1:
        raise ConfigError("--poses replaces the ground truth of one sequence; give exactly one in --sequences")
    conf = MapperTrainConfig(
        model=dataclasses.replace(
            MapperConfig(),
            variational=variational,
            input_norm=input_norm,
            contrast_domain=contrast_domain,
            contrast_floor=contrast_floor,
        ),
        keyframes=KeyframeConfig(min_translation_m=kf_translation_m, min_rotation_deg=kf_rotation_deg),
        epochs=epochs,
        batch_size=batch_size,
        beta=beta,
        lambda_edl=lambda_edl,
        triplet_a=triplet_a,
        triplet_b=triplet_b,
        denoise=denoise,
        val_sequences=tuple(_csv(val)),
        device=device,
        seed=seed,
    )
    path = train_mapper(conf, data, seqs, out, init=init, pose_files={seqs[0]: poses} if poses else None)
    model = load_mapper(path)
    typer.echo(f"wrote {path} (version {model.metadata['version']}, val {model.metadata.get('val')})")
