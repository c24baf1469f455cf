"""Per-map training of the tightly coupled relocalization head (the paper's §3.1).

"The tightly coupled alternative for relocalization is the construction of a dense neural
network that estimates position and orientation directly from mapping embeddings." The
head is trained on one map's keyframes (embedding -> T_world_keyframe), so like the mapper
itself it is part of the map. It classifies the map's anchor poses and regresses the offset
from each (``models.reloc.RelocHead``). Loss, per keyframe:

* cross-entropy of the anchor logits against soft targets, a Gaussian of the keyframe's pose
  distance to each anchor (sigma half the spacing), so that neighbouring anchors are near
  misses rather than as wrong as the far end of the map;
* the squared offset from its nearest anchor, in anchor spacings;
* ``rot_weight`` times the squared Frobenius (chordal) distance between that anchor's
  rotation and the keyframe's.

Embeddings are jittered with Gaussian noise during training (``embedding_noise``, in units
of the per-dimension standard deviation): a query is never exactly a keyframe, and the
noise makes the head smooth between keyframes instead of memorising them.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812  (the universal spelling)
import typer

from models.errors import ConfigError, DataFormatError, ShapeError, StoppedError
from models.keyframes import KeyframeConfig, select_keyframes
from models.reloc import RelocHead, RelocHeadConfig, pose_features, save_reloc_head, select_anchors

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "weights" / "reloc_head.pt"
STOP_CHECK_STEPS = 25  # about 0.1 s of training between two looks at should_stop


@dataclass(frozen=True)
class RelocHeadTrainConfig:
    # on the held-out route (BENCHMARKS §4, one-off sweep, loaded machine): this trains in
    # 18 s, the plain regressor's time, to a revisit median of 1.22 m; (512, 512) at batch 128
    # reached 0.90 m in 67 s, and 1000 steps 1.47 m
    hidden: tuple[int, ...] = (256, 256)
    # optimiser steps, not epochs: a map of 100 keyframes needs as many steps as one of 5000
    steps: int = 2000
    batch_size: int = 64
    # anchors about every 10 m (and 45 degrees of heading); a map too large for max_anchors
    # gets them farther apart (models.reloc.select_anchors). On the held-out route (BENCHMARKS
    # §4, one-off sweep): 5 m gave a revisit median of 0.72 m for twice the training time of
    # 10 m's 0.91 m, and 20 m gave 1.79 m
    anchor_spacing_m: float = 10.0
    max_anchors: int = 1024
    # a small MLP on a few hundred pairs: 3e-3 converges in far fewer steps than 1e-3
    lr_max: float = 3e-3
    lr_min: float = 1e-5
    weight_decay: float = 1e-4
    rot_weight: float = 1.0
    embedding_noise: float = 0.15
    seed: int = 0
    device: str = "cpu"
    progress: bool = False

    def validate(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ConfigError(f"steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        if not 0 < self.lr_min <= self.lr_max:
            raise ConfigError(f"need 0 < lr_min <= lr_max, got {self.lr_min}, {self.lr_max}")
        if not self.anchor_spacing_m > 0 or self.max_anchors < 1:
            raise ConfigError(
                f"need anchor_spacing_m > 0 and max_anchors >= 1, got {self.anchor_spacing_m}, {self.max_anchors}"
            )


@dataclass(frozen=True)
class AnchorTargets:
    """What each training keyframe should make the head answer: its nearest anchor (N,) and its
    offset from it in spacings (N, 3); :meth:`soft` gives a batch's anchor distributions. The
    keyframes' and anchors' :func:`~models.reloc.pose_features` are kept, not the (N, K)
    distances: at 100k keyframes and 1024 anchors those would be 800 MB."""

    features: torch.Tensor
    anchor_features: torch.Tensor
    spacing_m: float
    nearest: torch.Tensor
    offsets: torch.Tensor

    @classmethod
    def of(cls, poses: np.ndarray, anchors: np.ndarray, spacing_m: float) -> AnchorTargets:
        X = torch.from_numpy(pose_features(poses, spacing_m))
        XA = X[torch.from_numpy(anchors)]
        nearest = torch.cat([torch.cdist(X[s : s + 4096], XA).argmin(1) for s in range(0, len(X), 4096)])
        offsets = (poses[:, :3, 3] - poses[anchors[nearest.numpy()], :3, 3]) / spacing_m
        return cls(X, XA, spacing_m, nearest, torch.from_numpy(offsets).float())

    def soft(self, idx: torch.Tensor) -> torch.Tensor:
        """(B, K): a Gaussian of each keyframe's pose distance to every anchor, sigma half the spacing."""
        d2 = torch.cdist(self.features[idx], self.anchor_features).pow(2)
        return torch.softmax(-d2 / (2 * (self.spacing_m / 2) ** 2), dim=1).float()


def reloc_head_loss(
    head: RelocHead,
    embeddings: torch.Tensor,
    targets: AnchorTargets,
    idx: torch.Tensor,
    rotations: torch.Tensor,
    rot_weight: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, anchor cross-entropy, offset term, rotation term) of the keyframes ``idx``."""
    logits, offsets, R = head(embeddings)
    a = targets.nearest[idx].to(logits.device)
    rows = torch.arange(len(a), device=logits.device)
    l_cls = -(targets.soft(idx).to(logits.device) * F.log_softmax(logits, dim=1)).sum(1).mean()
    l_off = (offsets[rows, a] - targets.offsets[idx].to(logits.device)).pow(2).sum(-1).mean()
    l_rot = (R[rows, a] - rotations).pow(2).sum((-1, -2)).mean()
    return l_cls + l_off + rot_weight * l_rot, l_cls, l_off, l_rot


def train_reloc_head(
    embeddings: np.ndarray,
    poses: np.ndarray,
    conf: RelocHeadTrainConfig | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> RelocHead:
    """Fit a :class:`RelocHead` to one map's (embedding, pose) pairs; returns it in eval mode.

    ``should_stop`` is asked every :data:`STOP_CHECK_STEPS` steps; when it says so, training
    ends with :class:`~models.errors.StoppedError` (a worker that is shutting down).

    Shape:
        - embeddings: (N, D) float32 keyframe embeddings
        - poses: (N, 4, 4) T_world_keyframe
    """
    conf = conf or RelocHeadTrainConfig()
    conf.validate()
    emb = np.asarray(embeddings, dtype=np.float32)
    poses = np.asarray(poses, dtype=np.float64)
    if emb.ndim != 2 or poses.shape != (len(emb), 4, 4):
        raise ShapeError(
            f"train_reloc_head: expected embeddings (N, D) and poses (N, 4, 4), got {emb.shape}, {poses.shape}"
        )
    if len(emb) < 2:
        raise ConfigError(f"train_reloc_head needs at least 2 keyframes, got {len(emb)}")
    anchors, spacing = select_anchors(poses, conf.anchor_spacing_m, conf.max_anchors)
    targets = AnchorTargets.of(poses, anchors, spacing)
    gen = torch.Generator().manual_seed(conf.seed)
    dev = conf.device
    E = torch.from_numpy(emb).to(dev)
    R = torch.from_numpy(poses[:, :3, :3]).float().to(dev)
    # a deterministic initialisation without touching the process's global RNG (the service
    # trains heads while other requests run): seed a forked RNG, restored on the way out
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(conf.seed)
        head = RelocHead(RelocHeadConfig(embedding_dim=emb.shape[1], hidden=conf.hidden, anchors=len(anchors))).to(dev)
    head.set_map(E, torch.from_numpy(poses[anchors, :3, 3]).float().to(dev), spacing)
    opt = torch.optim.AdamW(head.parameters(), lr=conf.lr_max, weight_decay=conf.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=conf.steps, eta_min=conf.lr_min)
    bar: Any = None
    if conf.progress:
        from tqdm import tqdm

        bar = tqdm(total=conf.steps, desc="reloc head", unit="step")
    head.train()
    step, order, cursor = 0, torch.randperm(len(E), generator=gen), 0
    while step < conf.steps:
        if cursor >= len(E):  # next epoch: a fresh permutation
            order, cursor = torch.randperm(len(E), generator=gen), 0
        idx = order[cursor : cursor + conf.batch_size]
        cursor += conf.batch_size
        e = E[idx.to(dev)]
        if conf.embedding_noise > 0:
            e = e + torch.randn(e.shape, generator=gen).to(dev) * conf.embedding_noise * head.embedding_std
        loss, _, _, _ = reloc_head_loss(head, e, targets, idx, R[idx.to(dev)], conf.rot_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        if should_stop is not None and step % STOP_CHECK_STEPS == 0 and should_stop():
            if bar is not None:
                bar.close()
            raise StoppedError(f"reloc head training stopped at step {step} of {conf.steps}")
        if bar is not None:
            bar.update(1)
            if step % 50 == 0:
                bar.set_postfix(loss=f"{float(loss.detach()):.5f}")
    if bar is not None:
        bar.close()
    head.eval()
    with torch.no_grad():
        T, _ = head.predict_poses(E)
        fit = (T[:, :3, 3].double().cpu().numpy() - poses[:, :3, 3]) if len(E) else np.zeros((0, 3))
        chosen = head(E)[0].argmax(1).cpu()
    head.metadata = {
        "train_config": dataclasses.asdict(conf),
        "keyframes": len(E),
        "anchors": len(anchors),
        "anchor_spacing_m": spacing,
        "fit_position_rmse_m": float(np.sqrt((fit**2).sum(1).mean())),
        "fit_position_median_m": float(np.median(np.linalg.norm(fit, axis=1))),
        "fit_anchor_accuracy": float((chosen == targets.nearest).float().mean()),
    }
    return head


def train_reloc_head_on_sequence(
    conf: RelocHeadTrainConfig,
    mapper_checkpoint: str | Path,
    data_root: str | Path,
    sequence: str,
    out: str | Path,
    *,
    keyframes: KeyframeConfig | None = None,
    pose_file: str | Path | None = None,
) -> Path:
    """Select a sequence's keyframes, embed them with the mapper, fit the head, save it to ``out``."""
    from models.data.kitti import KittiSequence, load_image, read_kitti_poses
    from models.mapper import SERVICE_IMAGE_SIZE, embed_images, load_mapper

    seq = KittiSequence.open(data_root, sequence)
    if pose_file is not None:
        poses = read_kitti_poses(pose_file)
        if len(poses) != len(seq):
            raise DataFormatError(pose_file, f"{len(poses)} poses for {len(seq)} images of sequence {sequence}")
    else:
        poses = seq.require_poses()
    kf_conf = keyframes or KeyframeConfig()
    frames = select_keyframes(poses, None, kf_conf)
    mapper = load_mapper(mapper_checkpoint, conf.device)
    paths: Any = [seq.image_paths[int(f)] for f in frames]
    if conf.progress:
        from tqdm import tqdm

        paths = tqdm(paths, desc=f"keyframes {sequence}", unit="img", leave=False)
    images = np.stack([load_image(p, SERVICE_IMAGE_SIZE) for p in paths])
    emb = embed_images(mapper, images, conf.device)
    head = train_reloc_head(emb, poses[frames], conf)
    return save_reloc_head(
        head,
        out,
        {
            "mapper_version": mapper.metadata["version"],
            "mapper_path": str(mapper_checkpoint),
            "training_data": {
                "data_root": str(Path(data_root).resolve()),
                "sequence": sequence,
                "pose_source": "ground truth" if pose_file is None else f"file:{Path(pose_file).name}",
                "keyframe_config": kf_conf.to_dict(),
                "keyframe_frames": frames.tolist(),
            },
            "created": time.time(),
        },
    )


def train_reloc_head_command(
    data: Annotated[Path, typer.Option(help="KITTI-format root.")],
    sequence: Annotated[str, typer.Option(help="The map's sequence.")],
    mapper: Annotated[Path, typer.Option(help="Mapper checkpoint whose embeddings the head reads.")],
    out: Annotated[Path, typer.Option(help="Where the head checkpoint goes.")] = DEFAULT_OUT,
    poses: Annotated[Path | None, typer.Option(help="KITTI pose file (e.g. VO) instead of ground truth.")] = None,
    steps: Annotated[int, typer.Option(help="Optimiser steps.")] = 2000,
    kf_translation_m: Annotated[float, typer.Option(help="Keyframe translation threshold.")] = 1.5,
    kf_rotation_deg: Annotated[float, typer.Option(help="Keyframe rotation threshold.")] = 5.0,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Fit the tightly coupled relocalization head (embedding -> global pose) to one map's keyframes."""
    conf = RelocHeadTrainConfig(steps=steps, device=device, seed=seed, progress=True)
    kf = KeyframeConfig(min_translation_m=kf_translation_m, min_rotation_deg=kf_rotation_deg)
    path = train_reloc_head_on_sequence(conf, mapper, data, sequence, out, keyframes=kf, pose_file=poses)
    typer.echo(f"wrote {path}")
