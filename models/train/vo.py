"""VO training with CLVO's curriculum and windowed composition loss (the paper's §3.3).

Loss = α·L_rel + (1-α)·L_comp over windows of w consecutive motions. Stages follow the
paper, α = 1, 0.7, 0.3, 0.3, with the window growing each stage; each stage restarts a
cosine-annealed AdamW schedule from 1e-3 down to 1e-6.

What goes into a window, beyond the paper:

* random frame gaps g in {1..G} as well as g = 1, so the net also handles the larger
  keyframe-to-query motions that relocalization asks of it;
* reversed windows (the paper's own suggestion, §5: backward motion);
* horizontally mirrored windows, which double the data and take away any left/right bias.

Flows are computed once per (sequence, gap, direction) and cached as float16 (§3.3.3).
Validation composes the held-out sequence frame by frame and scores it with the devkit
metric after every epoch; the best checkpoint is kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.data.kitti import KittiSequence, load_image
from models.errors import ConfigError
from models.flow import FlowCache, FlowCacheKey, dataset_key, flow_from_key
from models.geometry import pose_to_vec, relative_pose, trajectory_from_relative, vec_to_pose
from models.losses import curriculum_loss
from models.metrics import evaluate_odometry
from models.vo import (
    PoseRegressor,
    VOConfig,
    auxiliary_loss,
    mirror_flow,
    mirror_intrinsics,
    mirror_pose_vec,
    net_input,
    predict_pose_vectors,
    ray_channels,
    save_vo_checkpoint,
)


@dataclass(frozen=True)
class Stage:
    alpha: float
    window: int
    epochs: int


PAPER_STAGES = (Stage(1.0, 1, 5), Stage(0.7, 3, 5), Stage(0.3, 5, 10), Stage(0.3, 8, 10))


@dataclass
class VOTrainConfig:
    stages: tuple[Stage, ...] = PAPER_STAGES
    max_gap: int = 3
    gap1_share: float = 0.5  # the rest is spread uniformly over gaps 2..max_gap
    reverse_share: float = 0.25
    # windows of a car standing still: flow that is only sensor noise, and no motion. Without
    # them the net never sees zero flow, and drifts while the car waits at a light
    static_share: float = 0.03
    static_noise_px: float = 0.05
    mirror: bool = True
    pairs_per_step: int = 64
    samples_per_epoch: int | None = None  # pairs; default: one pass over the g=1 pairs
    lr_max: float = 1e-3
    lr_min: float = 1e-6
    weight_decay: float = 1e-4
    # a 0.2 degree rotation error then weighs as much as a 0.1 m translation error
    rot_weight: float = 1000.0
    aux_weight: float = 1.0  # the head's own training aid, if it has one (motion_field)
    seed: int = 0
    device: str = "cpu"
    threads: int = 2
    progress: bool = True

    def validate(self) -> None:
        if not self.stages:
            raise ConfigError("at least one training stage is needed")
        for s in self.stages:
            if not 0.0 <= s.alpha <= 1.0 or s.window < 1 or s.epochs < 0:
                raise ConfigError(f"invalid stage {s}")
        if self.max_gap < 1:
            raise ConfigError(f"max_gap must be >= 1, got {self.max_gap}")


@dataclass
class _SeqData:
    name: str
    poses: np.ndarray
    rays: np.ndarray
    rays_mirror: np.ndarray
    flows: dict[int, np.ndarray]  # gap (signed) -> (N - |gap|, 2, h, w) float16


@dataclass
class TrainResult:
    checkpoint: Path
    best: dict[str, float]
    history: list[dict[str, Any]] = field(default_factory=list)


def load_grey_images(seq: KittiSequence, size: tuple[int, int], progress: bool = False) -> np.ndarray:
    """All frames of a sequence as grey uint8 (N, H, W) at ``size`` = (width, height)."""
    paths: Sequence[Path] = seq.image_paths
    if progress:
        from tqdm import tqdm

        paths = tqdm(paths, desc=f"load {seq.name}", unit="img", leave=False)
    return np.stack([load_image(p, size, grey=True) for p in paths])


def prepare_sequence(
    root: Path, name: str, vo: VOConfig, gaps: Sequence[int], cache: FlowCache, progress: bool
) -> _SeqData:
    """Open a sequence and make sure the flows of all the given signed gaps are cached."""
    seq = KittiSequence.open(root, name)
    poses = seq.require_poses()
    flow = flow_from_key(vo.flow)
    key = FlowCacheKey(dataset_key(root), name, vo.flow, vo.net_width, vo.net_height)
    images: np.ndarray | None = None
    flows: dict[int, np.ndarray] = {}
    for g in gaps:
        arr = cache.load(key, g)
        if arr is None or len(arr) != len(seq) - abs(g):
            if images is None:
                images = load_grey_images(seq, (vo.image_width, vo.image_height), progress)
            arr = cache.build(key, g, images, flow, downsample=vo.downsample, progress=progress)
        flows[g] = arr
    intr = seq.intrinsics.scaled(vo.image_width, vo.image_height)
    return _SeqData(
        name=name,
        poses=poses,
        rays=ray_channels(intr, vo.net_width, vo.net_height),
        rays_mirror=ray_channels(mirror_intrinsics(intr), vo.net_width, vo.net_height),
        flows=flows,
    )


class WindowSampler:
    """Draws windows of w consecutive motions with a random gap, direction and mirroring."""

    def __init__(self, data: list[_SeqData], conf: VOTrainConfig, rng: np.random.Generator) -> None:
        self.data = data
        self.conf = conf
        self.rng = rng
        self.weights = np.array([len(d.poses) for d in data], dtype=np.float64)
        self.weights /= self.weights.sum()

    def gap(self) -> int:
        c = self.conf
        if c.max_gap == 1 or self.rng.random() < c.gap1_share:
            return 1
        return int(self.rng.integers(2, c.max_gap + 1))

    def window(self, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(w, 2, h, w) flow, (w, 6) target vectors, (2, h, w) rays of one window."""
        d = self.data[int(self.rng.choice(len(self.data), p=self.weights))]
        if self.rng.random() < self.conf.static_share:
            shape = (w, *d.flows[1].shape[1:])
            noise = self.rng.normal(0.0, self.conf.static_noise_px, shape).astype(np.float32)
            return noise, np.zeros((w, 6), np.float32), d.rays
        g = self.gap()
        n = len(d.poses)
        while w * g > n - 1:
            g -= 1
            if g < 1:
                raise ConfigError(f"sequence {d.name} has {n} frames, too few for a window of {w}")
        start = int(self.rng.integers(0, n - w * g))
        frames = start + g * np.arange(w + 1)
        if self.rng.random() < self.conf.reverse_share:
            frames = frames[::-1]
        a, b = frames[:-1], frames[1:]
        step = int(b[0] - a[0])
        flows = d.flows[step][np.minimum(a, b)].astype(np.float32)
        targets = pose_to_vec(relative_pose(d.poses[a], d.poses[b])).astype(np.float32)
        rays = d.rays
        if self.conf.mirror and self.rng.random() < 0.5:
            flows = mirror_flow(torch.from_numpy(flows)).numpy()
            targets = mirror_pose_vec(torch.from_numpy(targets)).numpy()
            rays = d.rays_mirror
        return flows, targets, rays

    def batch(self, windows: int, w: int, vo: VOConfig) -> tuple[torch.Tensor, torch.Tensor]:
        """Net inputs (B*w, 4, h, w) and targets (B, w, 6)."""
        xs, ts = [], []
        for _ in range(windows):
            f, t, r = self.window(w)
            xs.append(net_input(f, r, vo))
            ts.append(torch.from_numpy(t))
        return torch.cat(xs), torch.stack(ts)


def validate_sequence(model: PoseRegressor, data: _SeqData, batch: int = 64) -> dict[str, float]:
    """Compose the held-out sequence from its g=1 flows with the inference settings, and score it."""
    device = next(model.parameters()).device
    rays = torch.from_numpy(data.rays).to(device)
    rays_m = torch.from_numpy(data.rays_mirror).to(device)
    flows = data.flows[1]
    vecs = [
        predict_pose_vectors(
            model, torch.from_numpy(np.asarray(flows[s : s + batch], np.float32)).to(device), rays, rays_m
        )
        for s in range(0, len(flows), batch)
    ]
    traj = trajectory_from_relative(vec_to_pose(np.concatenate(vecs)))
    r = evaluate_odometry(data.poses, traj)
    return {"t_err_percent": r.t_err_percent, "r_err_deg_per_m": r.r_err_deg_per_m, "ate_rmse_m": r.ate_rmse_m}


def score(metrics: dict[str, float]) -> float:
    """One number to pick the best epoch: t_err % plus 100 x r_err deg/m (the paper's 4.4 and 1.76)."""
    t, r = metrics["t_err_percent"], metrics["r_err_deg_per_m"]
    return math.inf if not (math.isfinite(t) and math.isfinite(r)) else t + 100.0 * r


def train_vo(
    data_root: str | Path,
    train_sequences: Sequence[str],
    val_sequence: str,
    out: str | Path,
    conf: VOTrainConfig | None = None,
    vo_conf: VOConfig | None = None,
    cache_dir: str | Path | None = None,
    meta: dict[str, Any] | None = None,
) -> TrainResult:
    """Train the pose regressor on KITTI-format sequences; the best checkpoint goes to ``out``."""
    conf = conf or VOTrainConfig()
    vo_conf = vo_conf or VOConfig()
    conf.validate()
    vo_conf.validate()
    root = Path(data_root)
    torch.manual_seed(conf.seed)
    torch.set_num_threads(conf.threads)
    rng = np.random.default_rng(conf.seed)
    cache = FlowCache(cache_dir or root / "flow_cache")
    gaps = [g for k in range(1, conf.max_gap + 1) for g in (k, -k)]
    train = [prepare_sequence(root, s, vo_conf, gaps, cache, conf.progress) for s in train_sequences]
    val = prepare_sequence(root, val_sequence, vo_conf, [1], cache, conf.progress)

    model = PoseRegressor(vo_conf).to(conf.device)
    sampler = WindowSampler(train, conf, rng)
    per_epoch = conf.samples_per_epoch or sum(len(d.poses) - 1 for d in train)
    history: list[dict[str, Any]] = []
    best: dict[str, float] = {"score": math.inf}
    out = Path(out)
    log_path = out.with_suffix(".log.jsonl")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_path.write_text("")
    description = {
        "data_root": str(root.resolve()),
        "train_sequences": list(train_sequences),
        "train_frames": {d.name: len(d.poses) for d in train},
        "val_sequence": val_sequence,
        "flow": vo_conf.flow,
        "image_size": [vo_conf.image_width, vo_conf.image_height],
        "net_size": [vo_conf.net_width, vo_conf.net_height],
    }
    t_start = time.time()
    stage_iter: Any = enumerate(conf.stages)
    if conf.progress:
        from tqdm import tqdm

        stage_iter = tqdm(list(stage_iter), desc="stages", unit="stage", position=0)
    for si, stage in stage_iter:
        windows = max(1, conf.pairs_per_step // stage.window)
        steps = max(1, per_epoch // (windows * stage.window))
        opt = torch.optim.AdamW(model.parameters(), lr=conf.lr_max, weight_decay=conf.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps * stage.epochs), eta_min=conf.lr_min)
        for epoch in range(stage.epochs):
            model.train()
            losses = []
            step_iter: Any = range(steps)
            if conf.progress:
                from tqdm import tqdm

                step_iter = tqdm(
                    step_iter, desc=f"stage {si + 1} α={stage.alpha} w={stage.window} epoch {epoch + 1}", leave=False
                )
            for _ in step_iter:
                x, target = sampler.batch(windows, stage.window, vo_conf)
                x, target = x.to(conf.device), target.to(conf.device)
                pred = model(x).view(windows, stage.window, 6)
                loss = curriculum_loss(pred, target, stage.alpha, conf.rot_weight)
                aux = auxiliary_loss(model, x, target.view(-1, 6))
                if aux is not None:
                    loss = loss + conf.aux_weight * aux
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
                opt.step()
                sched.step()
                losses.append(loss.item())
                if conf.progress and len(losses) % 20 == 0:
                    step_iter.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
            model.eval()
            metrics = validate_sequence(model, val)
            entry = {
                "stage": si + 1,
                "alpha": stage.alpha,
                "window": stage.window,
                "epoch": epoch + 1,
                "train_loss": float(np.mean(losses)),
                "val": metrics,
                "elapsed_s": round(time.time() - t_start, 1),
            }
            history.append(entry)
            with log_path.open("a") as fh:
                fh.write(json.dumps(entry) + "\n")
            if conf.progress:
                from tqdm import tqdm

                tqdm.write(
                    f"stage {si + 1} epoch {epoch + 1}: loss {entry['train_loss']:.4f}  val t_err "
                    f"{metrics['t_err_percent']:.2f} %  r_err {metrics['r_err_deg_per_m']:.4f} deg/m"
                )
            if score(metrics) < best["score"]:
                best = {"score": score(metrics), **metrics, "stage": si + 1, "epoch": epoch + 1}
                save_vo_checkpoint(
                    out,
                    model,
                    {
                        **(meta or {}),
                        "training_data": description,
                        "train_config": _jsonable(dataclasses.asdict(conf)),
                        "val": best,
                    },
                )
    if not out.exists():  # no epoch at all (epochs = 0): still leave a loadable checkpoint
        save_vo_checkpoint(out, model, {**(meta or {}), "training_data": description})
    return TrainResult(checkpoint=out, best=best, history=history)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj
