"""CLVO-style visual odometry: a pose regressor over optical flow (the paper's Fig. 2, §3.3.3).

Input, per frame pair, at the network resolution (``VOConfig.net_width`` x ``net_height``):

* 2 channels of flow, normalised by the focal length (``flow_u / fx``, ``flow_v / fy``) times
  ``flow_gain``, so that the values do not depend on the camera or the resolution;
* 2 channels of intrinsics per pixel, ``(u - cx) / fx`` and ``(v - cy) / fy``: the viewing ray,
  so that one net serves several cameras.

Output: the 6-DoF relative motion T_i_j (translation in metres, axis-angle in radians), in
metric scale: the supervised training gives the scale.

Inference modes of :class:`VisualOdometry`:

* ``net``: the regressor alone (optionally averaged with its mirror image, ``mirror_tta``);
* ``hybrid``: the rotation from an essential matrix fitted to the dense flow, the
  translation direction and scale from the net;
* ``geometric``: rotation and translation direction from the essential matrix, and the
  length of the translation from the road plane and the camera's mounting height
  (:func:`settled_scale`: the road's points are picked at the net's speed, then again at
  the plane's own scale until it holds, which overrides the first pick only where it moves
  it by more than 5 %); where no road is seen, from the net. Along a drive
  (:meth:`VisualOdometry.estimate_drive`) those lengths are smoothed over about a second
  (``models.speed``): one pair's road-plane length is noisy, a vehicle's speed is not.
  Before that, each step is measured again on the road under the car once the car has
  driven over the road it saw (``models.road``): the mounting height holds exactly there.

The essential matrix is fitted to the forward-backward consistent flow vectors by robust
Gauss-Newton started from the net's motion (``models.epipolar``, where the two-view geometry
lives).

A geometric estimate that fails its gate (too few inliers, an implausible rotation, or a
direction that disagrees with the net) falls back to the net for that pair.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from models.checkpoint import read_checkpoint
from models.data.kitti import KITTI_FRAME_S, Intrinsics
from models.epipolar import consistent_points, prior_free_scale, refine_essential, settled_scale, triangulate
from models.errors import ConfigError, ShapeError, WeightsError
from models.flow import FlowEstimator, downsample_flow, flow_from_key, forward_backward, warp_refine
from models.geometry import make_pose, so3_exp, so3_log, vec_to_pose
from models.road import RoadMemory, UnderCar
from models.speed import SpeedSmoother, SpeedTrack
from models.views import is_canonical

VOMode = Literal["net", "hybrid", "geometric"]
VO_MODES: tuple[str, ...] = ("net", "hybrid", "geometric")
CHECKPOINT_KIND = "atdn-vo"
# The flow of hybrid and geometric modes, whatever flow the net was trained on: the epipolar fit
# is only as good as the flow's sub-pixel accuracy, and DIS at full resolution halves its
# rotation error (models.flow, BENCHMARKS §3). The net still gets it, average-pooled.
GEOMETRIC_FLOW = "dis-fine"


@dataclass
class VOConfig:
    """Everything needed to rebuild the network; stored inside every checkpoint."""

    image_width: int = 416  # images are resized to this before flow
    image_height: int = 128
    downsample: int = 2  # flow is average-pooled by this before the net
    # "regress": conv stages flattened into a 6-DoF regressor (CLVO).
    # "motion_field": the net predicts per-pixel inverse depth and confidence, and the pose is the
    # weighted least-squares fit of the motion-field equations to the flow (see MotionFieldHead).
    head: str = "regress"
    channels: tuple[int, ...] = (16, 32, 64, 128, 192)
    convs_per_stage: int = 1  # 3x3 convs at each resolution, the first with stride 2
    hidden: int = 256
    mf_stages: int = 2  # motion_field: stride-2 stages before the per-pixel head (cells of 2^k px)
    mf_iterations: int = 3  # motion_field: re-linearisations around the current rotation
    flow_gain: float = 20.0
    # the net's raw outputs are multiplied by these: per-frame rotations are ~100x smaller
    # than translations, and equal-sized raw outputs train better
    output_scale: tuple[float, ...] = (1.0, 1.0, 1.0, 0.02, 0.02, 0.02)
    flow: str = "dis-medium"

    @property
    def net_width(self) -> int:
        return self.image_width // self.downsample

    @property
    def net_height(self) -> int:
        return self.image_height // self.downsample

    @property
    def feature_size(self) -> tuple[int, int]:
        """(h, w) of the last feature map: each stride-2 stage rounds up."""
        h, w = self.net_height, self.net_width
        for _ in self.channels:
            h, w = -(-h // 2), -(-w // 2)
        return h, w

    def validate(self) -> None:
        if self.image_width % (self.downsample * 8) or self.image_height % (self.downsample * 8):
            raise ConfigError(
                f"image size {self.image_width}x{self.image_height} must be a multiple of {self.downsample * 8} "
                "(flow is pooled by the downsampling factor, and RAFT needs multiples of 8)"
            )
        if self.head not in ("regress", "motion_field"):
            raise ConfigError(f"unknown VO head {self.head!r}; choose regress or motion_field")
        if len(self.output_scale) != 6:
            raise ConfigError(f"output_scale needs 6 entries, got {len(self.output_scale)}")


def ray_channels(intrinsics: Intrinsics, width: int, height: int) -> np.ndarray:
    """(2, height, width) float32: (u - cx) / fx and (v - cy) / fy at the given resolution."""
    k = intrinsics.scaled(width, height)
    u = (np.arange(width, dtype=np.float32) - k.cx) / k.fx
    v = (np.arange(height, dtype=np.float32) - k.cy) / k.fy
    return np.stack([np.broadcast_to(u[None, :], (height, width)), np.broadcast_to(v[:, None], (height, width))])


def _block(cin: int, cout: int, convs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(convs):
        layers += [
            nn.Conv2d(cin if k == 0 else cout, cout, 3, stride=2 if k == 0 else 1, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.LeakyReLU(0.1, inplace=True),
        ]
    return nn.Sequential(*layers)


class PoseRegressor(nn.Module):
    """Flow + ray channels (B, 4, h, w) -> 6-DoF relative pose (B, 6).

    ``head="regress"``: five stride-2 stages, then the spatial map is flattened (not pooled:
    where in the image a flow pattern sits tells rotation from translation) into two small
    heads. ``head="motion_field"``: see :class:`MotionFieldHead`.
    """

    def __init__(self, config: VOConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.register_buffer("scale", torch.tensor(config.output_scale, dtype=torch.float32))
        if config.head == "motion_field":
            self.motion_field = MotionFieldHead(config)
            return
        chans = (4, *config.channels)
        self.features = nn.Sequential(*[_block(a, b, config.convs_per_stage) for a, b in itertools.pairwise(chans)])
        h, w = config.feature_size
        flat = config.channels[-1] * h * w
        self.trunk = nn.Sequential(nn.Flatten(), nn.Linear(flat, config.hidden), nn.LeakyReLU(0.1, inplace=True))
        self.head_t = nn.Linear(config.hidden, 3)
        self.head_r = nn.Linear(config.hidden, 3)
        for head in (self.head_t, self.head_r):
            nn.init.zeros_(head.bias)
            nn.init.normal_(head.weight, std=1e-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Shape: x (B, 4, net_height, net_width) -> (B, 6)."""
        c = self.config
        if x.dim() != 4 or x.shape[1:] != (4, c.net_height, c.net_width):
            raise ShapeError(f"PoseRegressor: expected (B, 4, {c.net_height}, {c.net_width}), got {tuple(x.shape)}")
        if c.head == "motion_field":
            return self.motion_field(x)
        z = self.trunk(self.features(x))
        scale: torch.Tensor = self.scale  # type: ignore[assignment]
        return torch.cat([self.head_t(z), self.head_r(z)], -1) * scale


def auxiliary_loss(model: PoseRegressor, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor | None:
    """The head's own training aid (motion_field: the flow residual under the true motion), or None."""
    if model.config.head == "motion_field":
        return model.motion_field.flow_residual(x, target)
    return None


class MotionFieldHead(nn.Module):
    """Pose as the weighted least-squares fit of the motion field to the flow.

    For a pixel at normalised coordinates (x, y) with inverse depth ρ, a small motion
    T_1_2 = (R = exp(ω), t) moves it by (to first order in ω, exactly in t for ρ taken at the
    point's distance after the motion)::

        δx = ρ (x t_z - t_x) + x y ω_x - (1 + x²) ω_y + y ω_z
        δy = ρ (y t_z - t_y) + (1 + y²) ω_x - x y ω_y - x ω_z

    The net predicts ρ and a confidence w per cell; (t, ω) then solve a 6x6 linear system,
    differentiably, and the system is re-linearised around the current rotation (the flow is
    derotated exactly) ``mf_iterations`` times. Rotation thus comes from the geometry of every
    pixel at once, which a plain regressor finds hard (FINDINGS.md); the metric scale comes from
    ρ, which the net learns from the scene (the road is 1.65 m below the camera).
    """

    def __init__(self, config: VOConfig) -> None:
        super().__init__()
        self.config = config
        chans = (4, *config.channels[: config.mf_stages])
        self.encoder = nn.Sequential(*[_block(a, b, config.convs_per_stage) for a, b in itertools.pairwise(chans)])
        c = chans[-1]
        self.context = nn.Sequential(
            nn.Conv2d(c, c, 3, padding=2, dilation=2, bias=False),
            nn.BatchNorm2d(c),
            nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(c, c, 3, padding=4, dilation=4, bias=False),
            nn.BatchNorm2d(c),
            nn.LeakyReLU(0.1, inplace=True),
        )
        self.global_ctx = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(c, c), nn.LeakyReLU(0.1))
        self.out = nn.Conv2d(2 * c, 2, 1, bias=True)
        nn.init.zeros_(self.out.weight)
        assert self.out.bias is not None
        nn.init.zeros_(self.out.bias)
        self.cell = 2**config.mf_stages

    def cell_geometry(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flow in normalised units and cell-centre rays, both (B, 2, h', w'), from the net input."""
        pooled = nn.functional.avg_pool2d(x, self.cell)
        return pooled[:, :2] / self.config.flow_gain, pooled[:, 2:]

    def inverse_depth_and_weight(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, h', w') inverse depth in 1/m (positive) and confidence (positive)."""
        f = self.encoder(x)
        f = self.context(f)
        g = self.global_ctx(f)[:, :, None, None].expand_as(f)
        raw = self.out(torch.cat([f, g], 1))
        # ρ starts near 1/8 m: a plausible street depth, so that the first solves are sane
        rho = nn.functional.softplus(raw[:, 0] - 2.0) * 0.98 + 0.02 * torch.sigmoid(raw[:, 0])
        weight = nn.functional.softplus(raw[:, 1]) + 1e-3
        return rho, weight

    def flow_residual(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Training aid: how well the predicted ρ explains the flow under the true motion.

        With the ground-truth motion (which supervised VO has anyway) the flow of each cell is
        ρ·A·t + B·ω; the mean Huber norm of its residual teaches ρ the depth structure of the
        scene long before the pose loss alone could. Shape: target (B, 6) -> scalar.
        """
        from models.geometry import so3_exp_torch

        flow, rays = self.cell_geometry(x)
        rho, _ = self.inverse_depth_and_weight(x)
        xs, ys = rays[:, 0], rays[:, 1]
        R = so3_exp_torch(target[:, 3:])
        t = target[:, :3]
        ray = torch.einsum("bhwi,bij->bhwj", torch.stack([xs, ys, torch.ones_like(xs)], -1), R)
        xr, yr = ray[..., 0] / ray[..., 2], ray[..., 1] / ray[..., 2]
        # translation in the derotated camera, t' = R^T t
        tv = (R.transpose(1, 2) @ t[..., None])[..., 0]
        tx, ty, tz = (tv[:, i, None, None] for i in range(3))
        px = xr + rho * (xr * tz - tx)
        py = yr + rho * (yr * tz - ty)
        err = torch.stack([px - (xs + flow[:, 0]), py - (ys + flow[:, 1])], 1) * self.config.flow_gain
        return nn.functional.huber_loss(err, torch.zeros_like(err), delta=0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from models.geometry import so3_exp_torch, so3_log_torch

        flow, rays = self.cell_geometry(x)
        rho, weight = self.inverse_depth_and_weight(x)
        B = x.shape[0]
        xs, ys = rays[:, 0], rays[:, 1]
        target = torch.stack([xs + flow[:, 0], ys + flow[:, 1]], 1)  # where each cell centre went
        R = torch.eye(3, dtype=x.dtype, device=x.device).expand(B, 3, 3)
        t = torch.zeros(B, 3, dtype=x.dtype, device=x.device)
        ones = torch.ones_like(xs)
        for _ in range(self.config.mf_iterations):
            # cell rays of the virtual camera 1' = camera 1 rotated by the current R
            ray = torch.einsum("bhwi,bij->bhwj", torch.stack([xs, ys, ones], -1), R)  # (R^T r)^T = r^T R
            xr, yr = ray[..., 0] / ray[..., 2], ray[..., 1] / ray[..., 2]
            fx, fy = target[:, 0] - xr, target[:, 1] - yr
            zero = torch.zeros_like(xr)
            # Jacobian rows (B, h, w, 6) of δx and δy with respect to (t', δω)
            jx = torch.stack([-rho, zero, rho * xr, xr * yr, -(1 + xr * xr), yr], -1)
            jy = torch.stack([zero, -rho, rho * yr, 1 + yr * yr, -xr * yr, -xr], -1)
            w = weight[..., None]
            J = torch.cat([jx.flatten(1, 2), jy.flatten(1, 2)], 1)  # (B, 2N, 6)
            W = torch.cat([w.flatten(1, 2), w.flatten(1, 2)], 1)  # (B, 2N, 1)
            r = torch.cat([fx.flatten(1), fy.flatten(1)], 1)[..., None]  # (B, 2N, 1)
            JtW = (J * W).transpose(1, 2)
            M = JtW @ J
            M = M + 1e-6 * M.diagonal(dim1=1, dim2=2).mean(-1)[:, None, None] * torch.eye(6, dtype=x.dtype)
            sol = torch.linalg.solve(M, JtW @ r)[..., 0]
            t_virtual, d_omega = sol[:, :3], sol[:, 3:]
            # X2 = R_δ^T (X1' - t'), X1' = R^T X1: the full motion is R R_δ and t = R t'
            t = (R @ t_virtual[..., None])[..., 0]
            R = R @ so3_exp_torch(d_omega)
        return torch.cat([t, so3_log_torch(R)], -1)


def net_input(flow: np.ndarray | torch.Tensor, rays: np.ndarray | torch.Tensor, config: VOConfig) -> torch.Tensor:
    """Flow at the net resolution (B, 2, h, w) in pixels + rays (2, h, w) -> (B, 4, h, w) net input.

    ``rays`` are the ray channels at the net resolution; the flow is divided by the focal
    lengths those imply (the difference of rays of neighbouring pixels).
    """
    f = torch.as_tensor(flow, dtype=torch.float32)
    r = torch.as_tensor(rays, dtype=torch.float32)
    if f.dim() != 4 or f.shape[1] != 2 or r.shape != (2, *f.shape[2:]):
        raise ShapeError(f"net_input: flow (B, 2, h, w) and rays (2, h, w), got {tuple(f.shape)}, {tuple(r.shape)}")
    inv_fx = r[0, 0, 1] - r[0, 0, 0]
    inv_fy = r[1, 1, 0] - r[1, 0, 0]
    scale = torch.stack([inv_fx, inv_fy]).view(1, 2, 1, 1) * config.flow_gain
    return torch.cat([f * scale, r.unsqueeze(0).expand(f.shape[0], -1, -1, -1)], 1)


# --------------------------------------------------------------------------- mirror symmetry


def mirror_flow(flow: torch.Tensor) -> torch.Tensor:
    """The flow of the horizontally mirrored image pair: (B, 2, h, w), u negated."""
    out = flow.flip(-1).clone()
    out[:, 0] = -out[:, 0]
    return out


def mirror_intrinsics(intrinsics: Intrinsics) -> Intrinsics:
    return dataclasses.replace(intrinsics, cx=intrinsics.width - 1 - intrinsics.cx)


def mirror_pose_vec(v: torch.Tensor) -> torch.Tensor:
    """Motion seen in the mirror (x -> -x): t = (-tx, ty, tz), w = (wx, -wy, -wz)."""
    sign = torch.tensor([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0], dtype=v.dtype, device=v.device)
    return v * sign


def predict_pose_vectors(
    model: PoseRegressor, flow_net: torch.Tensor, rays: torch.Tensor, rays_mirror: torch.Tensor | None
) -> np.ndarray:
    """Net pose vectors (B, 6) float64 from flow at the net resolution (B, 2, h, w).

    With ``rays_mirror`` (the ray channels of the mirrored camera), the estimate is averaged
    with the mirrored estimate of the mirrored flow: that cancels any left/right bias.
    """
    with torch.inference_mode():
        x = net_input(flow_net, rays, model.config)
        if rays_mirror is None:
            return model(x).double().cpu().numpy()
        xm = net_input(mirror_flow(flow_net), rays_mirror, model.config)
        out = model(torch.cat([x, xm]))
        n = len(flow_net)
        return ((out[:n] + mirror_pose_vec(out[n:])) / 2).double().cpu().numpy()


# --------------------------------------------------------------------------- checkpoints


def save_vo_checkpoint(path: str | Path, model: PoseRegressor, meta: dict[str, Any]) -> Path:
    """Weights + config + metadata (training data, flow estimator, resolution) in one file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "kind": CHECKPOINT_KIND,
        "config": dataclasses.asdict(model.config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": meta,
    }
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_vo_checkpoint(path: str | Path, device: str = "cpu") -> tuple[PoseRegressor, dict[str, Any]]:
    """Rebuild the regressor from the checkpoint alone; returns (model in eval mode, meta)."""
    payload = read_checkpoint(path, CHECKPOINT_KIND, "VO", device)
    try:
        cfg = dict(payload["config"])
        for key in ("channels", "output_scale"):
            cfg[key] = tuple(cfg[key])
        model = PoseRegressor(VOConfig(**cfg))
        model.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, RuntimeError, ConfigError) as exc:
        raise WeightsError(f"{path}: malformed VO checkpoint ({exc})") from None
    return model.to(device).eval(), dict(payload.get("meta", {}))


def weights_version(model: nn.Module) -> str:
    """A short content hash of the weights: what the service records as the model version."""
    buf = io.BytesIO()
    for k, v in sorted(model.state_dict().items()):
        buf.write(k.encode())
        buf.write(v.detach().cpu().numpy().tobytes())
    return hashlib.sha256(buf.getvalue()).hexdigest()[:12]


# --------------------------------------------------------------------------- fusing the net with the geometry


@dataclass(frozen=True)
class EssentialGate:
    """When to trust a rotation/direction from the essential matrix over the net's."""

    min_inlier_share: float = 0.3
    max_rotation_deg: float = 15.0
    max_disagreement_deg: float = 2.0  # with the net's rotation
    min_direction_cos: float = 0.8  # with the net's translation axis (either sign)
    min_net_translation_m: float = 0.05  # below this, no baseline: E is meaningless
    max_scale_ratio: float = 1.6  # the road plane's scale is believed within this factor of the net's

    def scale_plausible(self, scale_m: float, net_speed_m: float) -> bool:
        return 1.0 / self.max_scale_ratio < scale_m / net_speed_m < self.max_scale_ratio


def fuse_with_essential(
    net_vec: np.ndarray,
    geo: tuple[np.ndarray, np.ndarray, float] | None,
    mode: VOMode,
    gate: EssentialGate,
    scale_m: float | None = None,
) -> tuple[np.ndarray, bool]:
    """Combine one net estimate (6,) with the essential-matrix estimate; returns (T (4,4), used_geometry).

    ``geometric`` takes the translation length from ``scale_m`` (the road plane) when given and
    within ``gate.max_scale_ratio`` of the net's, else from the net.
    """
    T_net = vec_to_pose(net_vec)
    if mode == "net" or geo is None:
        return T_net, False
    R_geo, dir_geo, share = geo
    t_net = net_vec[:3]
    speed = float(np.linalg.norm(t_net))
    if speed < gate.min_net_translation_m or share < gate.min_inlier_share:
        return T_net, False
    angle = float(np.degrees(np.linalg.norm(so3_log(R_geo))))
    disagreement = float(np.degrees(np.linalg.norm(so3_log(R_geo.T @ so3_exp(net_vec[3:])))))
    # the axis, not the sign: the fit takes its sign from the points in front of the cameras
    # (models.epipolar.front_share), which is right where the net's is wrong
    cos_dir = abs(float(dir_geo @ t_net / speed))
    if angle > gate.max_rotation_deg or disagreement > gate.max_disagreement_deg or cos_dir < gate.min_direction_cos:
        return T_net, False
    if mode == "hybrid":
        return make_pose(R_geo, t_net), True
    if scale_m is not None and gate.scale_plausible(scale_m, speed):
        speed = scale_m
    return make_pose(R_geo, dir_geo * speed), True


# --------------------------------------------------------------------------- inference


# VisualOdometry._net_gain: a batch's net speeds are scaled to its road's where the road told
# nothing or was refused on this share of its pairs (and on this many at least), and the gain
# is beyond this factor either way (within it, the road's settled scale and the speed
# smoother's admission of refused lengths cope: on KITTI's camera the net runs 10-19 % long)
NET_GAIN_FAILED_SHARE = 0.5
NET_GAIN_MIN_PAIRS = 4
NET_GAIN_BEYOND = 1.3
# the camera the net learned its speeds on: KITTI's (models.views.CANONICAL_CAMERA), this high
NET_CAMERA_HEIGHT_M = 1.65


@dataclass
class VOStats:
    pairs: int = 0
    geometric: int = 0
    calibrated: int = 0  # batches whose net speeds were scaled to the road's (VisualOdometry._net_gain)
    seconds: dict[str, float] = field(default_factory=lambda: {"flow": 0.0, "net": 0.0, "essential": 0.0, "road": 0.0})


MAX_CACHED_CAMERAS = 64  # ray channels of this many intrinsics are kept (about 200 KB each)


class VisualOdometry:
    """Flow estimator + pose regressor (+ optional essential-matrix fusion), batched.

    ``estimate`` works on batches of image pairs already at the configured image size. Without
    a ``flow``, ``net`` mode uses the flow the net was trained on (the checkpoint's) and the
    other modes :data:`GEOMETRIC_FLOW`. ``mirror_tta`` averages the net with its mirror image,
    in every mode: ``geometric`` uses the net only to start the fit and where no road is seen,
    but without the mirror its ATE on the held-out route was 6.2 m against 5.2 m, for about 3 %
    of a frame's time (BENCHMARKS §11), so it stays.

    ``warp_refine`` fits the rotation and direction to the flow after one warp-and-residual
    pass, which takes most of DIS's sub-pixel bias out (:func:`models.flow.warp_refine`). The
    road's scale stays on the plain flow: on the refined flow the steps came out 1.6 % long. On
    frames 0-1499 of two passes of the held-out route it took the rotation's per-step biases
    down on every axis, and r_err from 0.00210 to 0.00183 and from 0.00274 to 0.00157 deg/m;
    the two-vehicle map's ATE went from 1.51 to 0.97 m (BENCHMARKS §3 and §8.0). It doubles the
    cost of the flow, and is on by default.
    """

    def __init__(
        self,
        model: PoseRegressor,
        flow: FlowEstimator | None = None,
        mode: VOMode = "net",
        mirror_tta: bool = True,
        gate: EssentialGate | None = None,
        device: str = "cpu",
        camera_height_m: float | None = 1.65,
        smoother: SpeedSmoother | None = SpeedSmoother(),
        under_car: UnderCar | None = UnderCar(),
        warp_refine: bool = True,
        settle_road: int = 4,
        reject_moving: bool = True,
        calibrate_speed: bool = True,
    ) -> None:
        if mode not in VO_MODES:
            raise ConfigError(f"unknown VO mode {mode!r}; choose one of {', '.join(VO_MODES)}")
        self.model = model.to(device).eval()
        self.config = model.config
        if flow is None:
            key = self.config.flow if mode == "net" else GEOMETRIC_FLOW
            flow = flow_from_key(key)
        self.flow = flow
        self.mode: VOMode = mode
        self.mirror_tta = mirror_tta
        self.gate = gate or EssentialGate()
        self.device = device
        # geometric mode takes the scale from the road and this mounting height (KITTI: 1.65 m)
        self.camera_height_m = camera_height_m
        # geometric mode smooths a drive's step lengths over time (models.speed); None: per pair
        self.smoother = smoother
        # ... after measuring each step's length again on the road under the car (models.road)
        self.under_car = under_car
        # the epipolar fit on the flow after one warp-and-residual pass (models.flow.warp_refine),
        # the road's scale on the plain flow (see the class docstring)
        self.warp_refine = warp_refine
        # the road plane's points picked again at its own scale, up to this many rounds
        # (models.epipolar.settled_scale); 0: picked once, at the net's speed
        self.settle_road = settle_road
        # the points no static point could be (models.epipolar.moving_points) left out of the fit
        self.reject_moving = reject_moving
        # a batch's net speeds scaled to the road's where the net is far off this camera (_net_gain)
        self.calibrate_speed = calibrate_speed
        self.stats = VOStats()
        self._rays: dict[tuple[float, ...], tuple[torch.Tensor, torch.Tensor]] = {}

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", **kwargs: Any) -> VisualOdometry:
        model, _ = load_vo_checkpoint(path, device)
        return cls(model, device=device, **kwargs)

    @property
    def image_size(self) -> tuple[int, int]:
        return self.config.image_width, self.config.image_height

    def _ray_pair(self, intrinsics: Intrinsics) -> tuple[torch.Tensor, torch.Tensor]:
        key = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, intrinsics.width, intrinsics.height)
        if key not in self._rays:
            if len(self._rays) >= MAX_CACHED_CAMERAS:  # clients choose intrinsics: keep the cache bounded
                self._rays.pop(next(iter(self._rays)))
            c = self.config
            plain = torch.from_numpy(ray_channels(intrinsics, c.net_width, c.net_height)).to(self.device)
            mirrored = torch.from_numpy(ray_channels(mirror_intrinsics(intrinsics), c.net_width, c.net_height))
            self._rays[key] = (plain, mirrored.to(self.device))
        return self._rays[key]

    def predict_vec(self, flow_net: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
        """Flow at the net resolution (B, 2, h, w) -> net pose vectors (B, 6), mirror-averaged if set."""
        rays, rays_m = self._ray_pair(intrinsics)
        f = torch.from_numpy(np.ascontiguousarray(flow_net, dtype=np.float32)).to(self.device)
        return predict_pose_vectors(self.model, f, rays, rays_m if self.mirror_tta else None)

    def estimate(
        self,
        images1: np.ndarray,
        images2: np.ndarray,
        intrinsics: Intrinsics,
        camera_height_m: float | None = None,
    ) -> np.ndarray:
        """Relative poses T_1_2 (B, 4, 4) of independent image pairs (B, H, W[, 3]) uint8 at ``image_size``.

        ``intrinsics`` describe the images at their own size; ``camera_height_m`` (the camera's
        height above the road, for ``geometric`` scale) overrides :attr:`camera_height_m`. Each
        pair stands alone (a relocalization, a loop); consecutive frames of a drive go through
        :meth:`estimate_drive`, which smooths the scale over time.
        """
        return self._estimate(images1, images2, intrinsics, camera_height_m)[0]

    def estimate_drive(
        self,
        images1: np.ndarray,
        images2: np.ndarray,
        intrinsics: Intrinsics,
        times: np.ndarray,
        track: SpeedTrack | None = None,
        camera_height_m: float | None = None,
    ) -> tuple[np.ndarray, SpeedTrack]:
        """Relative poses (B, 4, 4) of the consecutive steps of one drive, and its new speed track.

        ``images2[k]`` is the frame after ``images1[k]``, and ``images1[k + 1]`` is ``images2[k]``;
        ``times`` (B + 1,) are their timestamps, ``images1[0]``'s first (NaN when unknown);
        ``track`` is what the drive's previous batch returned. In ``geometric`` mode, with a
        :attr:`smoother`, each step's length is smoothed over time (``models.speed``); the
        other modes return the pairs' own estimates.
        """
        times = np.asarray(times, dtype=np.float64)
        last = float(times[-1]) if len(times) and np.isfinite(times[-1]) else None
        if len(images1) == 0:  # one frame: no step, but the track learns its time
            return np.zeros((0, 4, 4)), dataclasses.replace(track or SpeedTrack.empty(), last_time=last)
        start = SpeedTrack.empty() if track is None else track
        rel, from_road, roads, refused, gain = self._estimate(
            images1, images2, intrinsics, camera_height_m, start.net_gain
        )
        if self.mode != "geometric" or self.smoother is None:
            return rel, SpeedTrack.empty(last)
        norm = np.linalg.norm(rel[:, :3, 3], axis=1)  # each pair's own length (the plane's or the net's)
        lengths, from_road = self.smoother.admit(start, times, norm, from_road, refused, self.gate.max_scale_ratio)
        height = camera_height_m if camera_height_m is not None else self.camera_height_m
        memory = start.road
        if self.under_car is not None and height:
            t0 = time.perf_counter()
            lengths, from_road, start, memory = self._under_car(
                rel, norm, lengths, from_road, roads, times, start, height
            )
            self.stats.seconds["road"] += time.perf_counter() - t0
        smoothed, track = self.smoother.smooth(start, times, lengths, from_road)
        if self.under_car is not None:
            track = dataclasses.replace(track, road=self.under_car.prune(memory, track.last_time))
        track = dataclasses.replace(track, net_gain=gain)
        scale = np.divide(smoothed, norm, out=np.ones_like(norm), where=norm > 1e-9)
        rel[:, :3, 3] *= scale[:, None]
        return rel, track

    def _under_car(
        self,
        rel: np.ndarray,
        norm: np.ndarray,
        lengths: np.ndarray,
        from_road: np.ndarray,
        roads: list[np.ndarray | None],
        times: np.ndarray,
        track: SpeedTrack,
        height: float,
    ) -> tuple[np.ndarray, np.ndarray, SpeedTrack, RoadMemory]:
        """The batch's steps measured again on the road under the car, with the drive's recent ones.

        ``norm`` (B,) are the lengths of ``rel``'s translations, ``lengths`` the best known so far.
        Returns the batch's lengths and whether each was measured on the road, the track with
        its recent speeds replaced where they were measured again, and the memory.
        """
        assert self.under_car is not None and self.smoother is not None
        uc = self.under_car
        dt = np.diff(times)
        with np.errstate(invalid="ignore"):
            gaps = np.isfinite(dt) & ~((dt > 0) & (dt <= self.smoother.max_step_s))
        b = len(rel)
        directions = rel[:, :3, 3] / np.maximum(norm, 1e-12)[:, None]
        kept = [uc.keep_points(r, float(L)) for r, L in zip(roads, lengths, strict=True)]
        memory = track.road.extend(rel[:, :3, :3], directions, lengths, times[:-1] + 0.5 * dt, dt, kept, gaps)
        memory = uc.refine(memory, height)
        m = min(b, len(memory))  # the batch's steps still in it (a gap drops those before)
        out, measured = lengths.copy(), from_road.copy()
        if m:
            again = memory.refined[-m:]
            out[b - m :] = np.where(again, memory.lengths[-m:], lengths[b - m :])
            measured[b - m :] |= again
        # the steps before the batch: the smoother looks back on their speeds
        speeds, weights = track.speeds.copy(), track.weights.copy()
        for j in np.flatnonzero(memory.refined[: len(memory) - m]):
            hit = np.flatnonzero(np.isclose(track.times, memory.times[j], rtol=0, atol=1e-6))
            if len(hit) and memory.dts[j] > 0:
                speeds[hit] = memory.lengths[j] / memory.dts[j]
                weights[hit] = 1.0
        return out, measured, dataclasses.replace(track, speeds=speeds, weights=weights), memory

    def _estimate(
        self,
        images1: np.ndarray,
        images2: np.ndarray,
        intrinsics: Intrinsics,
        camera_height_m: float | None,
        net_gain: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray | None], np.ndarray, float | None]:
        """Relative poses (B, 4, 4); per pair, whether its length came from the road plane, its
        road points (3, M) in baseline units where its motion is the essential matrix's (else
        None), and the road plane's length where the gate refused it for the net's (else NaN);
        and the drive's net gain to keep (:meth:`_net_gain`), given the one it had (``net_gain``)."""
        height = camera_height_m if camera_height_m is not None else self.camera_height_m
        if images1.shape[1:3] != (self.config.image_height, self.config.image_width):
            raise ShapeError(
                f"VisualOdometry: images must be {self.config.image_width}x{self.config.image_height}, "
                f"got {images1.shape[2]}x{images1.shape[1]}"
            )
        t0 = time.perf_counter()
        # the backward flow is what tells reliable correspondences from biased ones
        if self.mode == "net":
            flow, back = self.flow(images1, images2), None
        else:
            flow, back = forward_backward(self.flow, images1, images2)
        fit_flow, fit_back = flow, back
        if self.warp_refine and back is not None:
            fit_flow, fit_back = warp_refine(self.flow, images1, images2, flow, back)
        t1 = time.perf_counter()
        vecs = self.predict_vec(downsample_flow(flow, self.config.downsample), intrinsics)
        gain = 1.0 if net_gain is None else float(net_gain)
        if net_gain is not None:  # the drive's camera is one the net is far off: its speeds as calibrated
            vecs = vecs.copy()
            vecs[:, :3] *= gain
        t2 = time.perf_counter()
        n = len(vecs)
        out = np.empty((n, 4, 4))
        from_road = np.zeros(n, dtype=bool)
        refused = np.full(n, np.nan)
        scales = np.full(n, np.nan)
        roads: list[np.ndarray | None] = [None] * n
        geos: list[tuple[np.ndarray, np.ndarray, float] | None] = [None] * n
        points: list[np.ndarray | None] = [None] * n  # each pair's correspondences triangulated, for the road
        for b, v in enumerate(vecs):
            if back is not None and fit_back is not None:
                p1, p2 = consistent_points(fit_flow[b], fit_back[b], step=4)
                geos[b] = geo = refine_essential(p1, p2, intrinsics, v, reject_moving=self.reject_moving)
                if geo is not None and self.mode == "geometric" and height:
                    if fit_flow is not flow:  # the road on the plain flow
                        p1, p2 = consistent_points(flow[b], back[b], step=4)
                    points[b] = triangulate(p1, p2, intrinsics, geo[0], geo[1])

        def fuse(b: int, v: np.ndarray) -> bool:
            """Pair ``b``'s pose from the net's vector ``v``, its essential matrix and its road."""
            scale, road = None, None
            speed = float(np.linalg.norm(v[:3]))
            X = points[b]
            if X is not None and height and speed > 0:
                scale, road = settled_scale(X, speed, height, rounds=self.settle_road)  # 0 rounds: once
            out[b], used = fuse_with_essential(v, geos[b], self.mode, self.gate, scale)
            scales[b] = np.nan if scale is None else scale
            from_road[b] = used and scale is not None and self.gate.scale_plausible(scale, speed)
            # where the net disagreed, the drive's own speed may yet admit the road's length
            refused[b] = scale if used and scale is not None and not from_road[b] else np.nan
            roads[b] = road if used else None
            return used

        used = [fuse(b, v) for b, v in enumerate(vecs)]
        more = self._net_gain(vecs, points, scales, from_road, height, intrinsics)
        if more is not None:  # the net is far off this camera's speeds: the batch again, its speeds scaled
            vecs = vecs.copy()
            vecs[:, :3] *= more
            gain *= more
            used = [fuse(b, v) for b, v in enumerate(vecs)]
            self.stats.calibrated += 1
        self.stats.geometric += sum(used)
        kept = self._gain_to_keep(vecs, scales, from_road, gain, calibrated=net_gain is not None or more is not None)
        t3 = time.perf_counter()
        self.stats.pairs += len(vecs)
        self.stats.seconds["flow"] += t1 - t0
        self.stats.seconds["net"] += t2 - t1
        self.stats.seconds["essential"] += t3 - t2
        return out, from_road, roads, refused, kept

    def _gain_to_keep(
        self, vecs: np.ndarray, scales: np.ndarray, from_road: np.ndarray, gain: float, calibrated: bool
    ) -> float | None:
        """The net gain a drive keeps for its next batch: ``gain`` (what this one's net speeds
        were scaled by) corrected by the median ratio of its road lengths to them, where at
        least :data:`NET_GAIN_MIN_PAIRS` pairs measured the road; None where it comes within
        :data:`NET_GAIN_BEYOND` of 1 (the net's speeds as they come) or nothing was calibrated."""
        if not calibrated:
            return None
        speeds = np.linalg.norm(vecs[:, :3], axis=1)
        ok = from_road & np.isfinite(scales) & (speeds > 0)
        if int(ok.sum()) >= NET_GAIN_MIN_PAIRS:
            gain *= float(np.median(scales[ok] / speeds[ok]))
        return None if 1.0 / NET_GAIN_BEYOND < gain < NET_GAIN_BEYOND else gain

    def _net_gain(
        self,
        vecs: np.ndarray,
        points: list[np.ndarray | None],
        scales: np.ndarray,
        from_road: np.ndarray,
        height: float | None,
        intrinsics: Intrinsics,
    ) -> float | None:
        """The factor that brings the net's speeds to the road's in this batch, where the net is
        far off (another vehicle's camera): else None, and the batch stands. On the camera the
        net was trained with (KITTI's intrinsics, 1.65 m up) it is never looked for: there the
        road is refused in traffic and where the speed changes fast, not because the net is off
        the camera, and calibrating on those batches cost the held-out route in traffic 0.83 ->
        1.09 % t_err (BENCHMARKS §3, a thirteenth session).

        The net learned its speeds from KITTI's camera. On another vehicle's camera (95 degrees,
        1.95 m up) it read 2.07 times the true length, the road at its prior was found on 2
        pairs of 32, and the net's length stood everywhere (BENCHMARKS §8, a thirteenth
        session). So where the road told nothing, or was refused, on at least
        :data:`NET_GAIN_FAILED_SHARE` of the pairs, each pair's road is measured with no prior
        (:func:`models.epipolar.prior_free_scale`) and the median ratio of the road's lengths
        to the net's is the gain, applied when it is beyond :data:`NET_GAIN_BEYOND` either way.
        """
        if self.mode != "geometric" or not height or not self.calibrate_speed:
            return None
        if is_canonical(intrinsics) and abs(height - NET_CAMERA_HEIGHT_M) < 0.05:
            return None
        have = [b for b, X in enumerate(points) if X is not None]
        failed = [b for b in have if not from_road[b]]
        if len(failed) < max(NET_GAIN_MIN_PAIRS, NET_GAIN_FAILED_SHARE * len(have)):
            return None
        ratios = []
        for b in have:
            speed = float(np.linalg.norm(vecs[b][:3]))
            X = points[b]
            if speed <= 0 or X is None:
                continue
            scale = float(scales[b]) if from_road[b] else prior_free_scale(X, height)
            if scale is not None and np.isfinite(scale):
                ratios.append(scale / speed)
        if len(ratios) < NET_GAIN_MIN_PAIRS:
            return None
        gain = float(np.median(ratios))
        return gain if not 1.0 / NET_GAIN_BEYOND < gain < NET_GAIN_BEYOND else None

    def run(
        self,
        images: Sequence[np.ndarray] | np.ndarray,
        intrinsics: Intrinsics,
        batch: int = 32,
        progress: bool = False,
        times: Sequence[float] | np.ndarray | None = None,
    ) -> np.ndarray:
        """Compose the trajectory (N, 4, 4) of a frame sequence, starting at the identity.

        The frames go through :meth:`estimate_drive` ``batch`` steps at a time, as the service
        gets them; ``times`` default to KITTI's 10 Hz.
        """
        from models.geometry import trajectory_from_relative

        n = len(images)
        t = np.arange(n) * KITTI_FRAME_S if times is None else np.asarray(times, dtype=np.float64)
        if t.shape != (n,):
            raise ShapeError(f"VisualOdometry.run: {n} frames need {n} times, got {t.shape}")
        rel = np.empty((max(n - 1, 0), 4, 4))
        starts = range(0, n - 1, batch)
        if progress:
            from tqdm import tqdm

            starts = tqdm(starts, desc="vo", unit="batch")
        track = None
        for s in starts:
            e = min(n - 1, s + batch)
            a = np.stack([images[i] for i in range(s, e)])
            b = np.stack([images[i + 1] for i in range(s, e)])
            rel[s:e], track = self.estimate_drive(a, b, intrinsics, t[s : e + 1], track)
        return trajectory_from_relative(rel)
