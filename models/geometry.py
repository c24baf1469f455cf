"""Rigid-body geometry in the KITTI convention.

Camera axes: x right, y down, z forward. A pose is ``T_world_camera``: it maps points in
the camera frame into the world frame. On disk a pose is 3x4 row-major (12 floats); in
memory it is a (..., 4, 4) homogeneous matrix.

The numpy functions are the reference; the ``*_torch`` twins are differentiable and
batched, for the losses (the windowed composition of CLVO needs them).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from models.errors import ShapeError

Array = np.ndarray

_EPS = 1e-9


def _check_last(x: Array | torch.Tensor, shape: tuple[int, ...], name: str) -> None:
    if tuple(x.shape[-len(shape) :]) != shape:
        raise ShapeError(f"{name}: expected shape (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}")


# --------------------------------------------------------------------------- SE(3) basics


def to_homogeneous(T: Array) -> Array:
    """(..., 3, 4) or (..., 12) -> (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-1] == 12:
        T = T.reshape(*T.shape[:-1], 3, 4)
    _check_last(T, (3, 4), "to_homogeneous")
    out = np.zeros((*T.shape[:-2], 4, 4))
    out[..., :3, :] = T
    out[..., 3, 3] = 1.0
    return out


def to_3x4(T: Array) -> Array:
    """(..., 4, 4) -> (..., 3, 4)."""
    _check_last(T, (4, 4), "to_3x4")
    return np.asarray(T)[..., :3, :].copy()


def make_pose(R: Array, t: Array) -> Array:
    """Rotation (..., 3, 3) and translation (..., 3) -> (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    _check_last(R, (3, 3), "make_pose R")
    _check_last(t, (3,), "make_pose t")
    out = np.zeros((*np.broadcast_shapes(R.shape[:-2], t.shape[:-1]), 4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def se3_inverse(T: Array) -> Array:
    """Inverse of (..., 4, 4) rigid transforms, using R^T rather than a general inverse."""
    _check_last(T, (4, 4), "se3_inverse")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def se3_compose(*Ts: Array) -> Array:
    """T_0 @ T_1 @ ... for (..., 4, 4) transforms."""
    if not Ts:
        raise ValueError("se3_compose needs at least one transform")
    out = np.asarray(Ts[0], dtype=np.float64)
    _check_last(out, (4, 4), "se3_compose")
    for T in Ts[1:]:
        _check_last(T, (4, 4), "se3_compose")
        out = out @ T
    return out


def relative_pose(T_world_a: Array, T_world_b: Array) -> Array:
    """T_a_b = inv(T_world_a) @ T_world_b: the motion from camera a to camera b, in a's frame."""
    return se3_inverse(T_world_a) @ T_world_b


# --------------------------------------------------------------------------- SO(3)


def hat(w: Array) -> Array:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrices, hat(w) @ v == cross(w, v)."""
    w = np.asarray(w, dtype=np.float64)
    _check_last(w, (3,), "hat")
    S = np.zeros((*w.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def so3_exp(w: Array) -> Array:
    """Axis-angle (..., 3) (direction = axis, norm = angle in radians) -> rotation (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    _check_last(w, (3,), "so3_exp")
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def so3_log(R: Array) -> Array:
    """Rotation (..., 3, 3) -> axis-angle (..., 3), angle in [0, pi].

    Near pi the skew part vanishes, so the axis is read from the symmetric part instead.
    """
    R = np.asarray(R, dtype=np.float64)
    _check_last(R, (3, 3), "so3_log")
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.sin(theta)
    small = theta < 1e-6
    factor = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    out = factor[..., None] * v
    near_pi = theta > math.pi - 1e-3
    if np.any(near_pi):
        Rp = R[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) / 2.0 - np.eye(3) * cos[near_pi][..., None, None]
        B = B / np.maximum(1.0 - cos[near_pi], _EPS)[..., None, None]
        diag = np.clip(np.diagonal(B, axis1=-2, axis2=-1), 0.0, None)
        k = np.argmax(diag, axis=-1)
        rows = np.take_along_axis(B, k[..., None, None].repeat(3, -1), axis=-2)[..., 0, :]
        axis = rows / np.maximum(np.sqrt(diag[np.arange(len(k)), k])[..., None], _EPS)
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        # choose the sign that agrees with the (tiny) skew part, when it has any
        sign = np.where(np.einsum("...i,...i->...", axis, v[near_pi]) < 0, -1.0, 1.0)
        out[near_pi] = axis * (theta[near_pi] * sign)[..., None]
    return out


def rotation_angle(R: Array) -> Array:
    """Geodesic angle of (..., 3, 3) rotations in radians, clamped as the KITTI devkit does."""
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))


# axis-angle is the so(3) vector; these names read better at call sites
axis_angle_to_matrix = so3_exp
matrix_to_axis_angle = so3_log


def _axis_rotation(axis: str, angle: Array) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    if axis == "x":
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == "y":
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def euler_to_matrix(angles: Array, order: str = "xyz") -> Array:
    """Intrinsic Euler angles (..., 3) in radians -> rotation (..., 3, 3).

    ``order="xyz"`` means R = Rx(a0) @ Ry(a1) @ Rz(a2). Any permutation of "xyz" works.
    """
    angles = np.asarray(angles, dtype=np.float64)
    _check_last(angles, (3,), "euler_to_matrix")
    if sorted(order) != ["x", "y", "z"]:
        raise ValueError(f"euler order must be a permutation of 'xyz', got {order!r}")
    R = _axis_rotation(order[0], angles[..., 0])
    R = R @ _axis_rotation(order[1], angles[..., 1])
    return R @ _axis_rotation(order[2], angles[..., 2])


def matrix_to_euler(R: Array, order: str = "xyz") -> Array:
    """Inverse of :func:`euler_to_matrix` (middle angle in [-pi/2, pi/2])."""
    R = np.asarray(R, dtype=np.float64)
    _check_last(R, (3, 3), "matrix_to_euler")
    if sorted(order) != ["x", "y", "z"]:
        raise ValueError(f"euler order must be a permutation of 'xyz', got {order!r}")
    i, j, k = ("xyz".index(c) for c in order)
    # parity of the permutation decides the signs in the closed form
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    a1 = np.arcsin(np.clip(sign * R[..., i, k], -1.0, 1.0))
    a0 = np.arctan2(-sign * R[..., j, k], R[..., k, k])
    a2 = np.arctan2(-sign * R[..., i, j], R[..., i, i])
    return np.stack([a0, a1, a2], -1)


def matrix_to_quaternion(R: Array) -> Array:
    """Rotation (..., 3, 3) -> unit quaternion (..., 4) as (qx, qy, qz, qw), qw >= 0 (TUM order)."""
    R = np.asarray(R, dtype=np.float64)
    _check_last(R, (3, 3), "matrix_to_quaternion")
    w = so3_log(R)
    theta = np.linalg.norm(w, axis=-1, keepdims=True)
    axis = np.where(theta > _EPS, w / np.maximum(theta, _EPS), np.array([1.0, 0.0, 0.0]))
    q = np.concatenate([axis * np.sin(theta / 2.0), np.cos(theta / 2.0)], -1)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_matrix(q: Array) -> Array:
    """Quaternion (..., 4) as (qx, qy, qz, qw), normalised here -> rotation (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    _check_last(q, (4,), "quaternion_to_matrix")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < _EPS):
        raise ValueError("quaternion of zero norm")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


# --------------------------------------------------------------------------- 6-DoF vectors


def pose_to_vec(T: Array) -> Array:
    """(..., 4, 4) -> (..., 6) as (tx, ty, tz, wx, wy, wz): translation plus axis-angle."""
    _check_last(T, (4, 4), "pose_to_vec")
    return np.concatenate([T[..., :3, 3], so3_log(T[..., :3, :3])], -1)


def vec_to_pose(v: Array) -> Array:
    """(..., 6) translation plus axis-angle -> (..., 4, 4)."""
    v = np.asarray(v, dtype=np.float64)
    _check_last(v, (6,), "vec_to_pose")
    return make_pose(so3_exp(v[..., 3:]), v[..., :3])


# --------------------------------------------------------------------------- trajectories


def trajectory_from_relative(rel: Array, start: Array | None = None) -> Array:
    """Chain N relative poses T_{i,i+1} (N, 4, 4) into N+1 absolute poses, starting at ``start``."""
    rel = np.asarray(rel, dtype=np.float64)
    if rel.ndim != 3:
        raise ShapeError(f"trajectory_from_relative: expected (N, 4, 4), got {rel.shape}")
    _check_last(rel, (4, 4), "trajectory_from_relative")
    out = np.empty((len(rel) + 1, 4, 4))
    out[0] = np.eye(4) if start is None else start
    for i, T in enumerate(rel):
        out[i + 1] = out[i] @ T
    return out


def relative_from_trajectory(traj: Array, gap: int = 1) -> Array:
    """Absolute poses (N, 4, 4) -> relative poses T_{i,i+gap}, shape (N - gap, 4, 4)."""
    traj = np.asarray(traj, dtype=np.float64)
    if traj.ndim != 3:
        raise ShapeError(f"relative_from_trajectory: expected (N, 4, 4), got {traj.shape}")
    _check_last(traj, (4, 4), "relative_from_trajectory")
    if gap < 1:
        raise ValueError(f"gap must be >= 1, got {gap}")
    return relative_pose(traj[:-gap], traj[gap:])


def path_lengths(traj: Array) -> Array:
    """Cumulative distance travelled along the camera centres, (N,), starting at 0."""
    t = np.asarray(traj)[:, :3, 3]
    steps = np.linalg.norm(np.diff(t, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def umeyama_alignment(src: Array, dst: Array, with_scale: bool = True) -> tuple[Array, Array, float]:
    """Least-squares similarity (Umeyama 1991) mapping points ``src`` (N, 3) onto ``dst`` (N, 3).

    Returns (R, t, s) with dst ≈ s * R @ src + t. With ``with_scale=False``, s = 1 (rigid).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ShapeError(f"umeyama_alignment: expected two (N, 3) arrays, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ShapeError(f"umeyama_alignment: needs at least 3 points, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


# --------------------------------------------------------------------------- torch twins


def hat_torch(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3)."""
    _check_last(w, (3,), "hat_torch")
    zero = torch.zeros_like(w[..., 0])
    x, y, z = w.unbind(-1)
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        -2,
    )


def so3_exp_torch(w: torch.Tensor) -> torch.Tensor:
    """Differentiable Rodrigues map, (..., 3) -> (..., 3, 3); exact gradients at w = 0."""
    _check_last(w, (3,), "so3_exp_torch")
    theta2 = (w * w).sum(-1, keepdim=True).unsqueeze(-1)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    K = hat_torch(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def so3_log_torch(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3). Differentiable away from angle pi (poses per frame are far from it)."""
    _check_last(R, (3, 3), "so3_log_torch")
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0 + 1e-7, 1.0 - 1e-7)
    theta = torch.acos(cos)
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    small = theta < 1e-4
    sin_safe = torch.where(small, torch.ones_like(theta), torch.sin(theta))
    factor = torch.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * sin_safe))
    return factor.unsqueeze(-1) * v


def vec_to_pose_torch(v: torch.Tensor) -> torch.Tensor:
    """(..., 6) translation plus axis-angle -> (..., 4, 4), differentiable."""
    _check_last(v, (6,), "vec_to_pose_torch")
    R = so3_exp_torch(v[..., 3:])
    top = torch.cat([R, v[..., :3].unsqueeze(-1)], -1)
    bottom = torch.zeros((*v.shape[:-1], 1, 4), dtype=v.dtype, device=v.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def pose_to_vec_torch(T: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) -> (..., 6)."""
    _check_last(T, (4, 4), "pose_to_vec_torch")
    return torch.cat([T[..., :3, 3], so3_log_torch(T[..., :3, :3])], -1)


def se3_inverse_torch(T: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) rigid inverse, differentiable."""
    _check_last(T, (4, 4), "se3_inverse_torch")
    Rt = T[..., :3, :3].transpose(-1, -2)
    t = -(Rt @ T[..., :3, 3:4])
    top = torch.cat([Rt, t], -1)
    return torch.cat([top, T[..., 3:4, :]], -2)


def compose_window(rel: torch.Tensor) -> torch.Tensor:
    """Compose a window of relative poses (..., w, 4, 4) into (..., w, 4, 4) cumulative poses.

    Entry k is T_{0,k+1} = rel[0] @ ... @ rel[k]: the CLVO windowed composition layer, in the
    frame of the window's first camera.
    """
    _check_last(rel, (4, 4), "compose_window")
    if rel.dim() < 3:
        raise ShapeError(f"compose_window: expected (..., w, 4, 4), got {tuple(rel.shape)}")
    outs = [rel[..., 0, :, :]]
    for k in range(1, rel.shape[-3]):
        outs.append(outs[-1] @ rel[..., k, :, :])
    return torch.stack(outs, -3)


# --------------------------------------------------------------------------- following keyframes


def interpolate_corrections(
    frame_index: Array, keyframe_index: Array, corrections: Array, after_last: Array | None = None
) -> Array:
    """The correction of every frame of a drive, from the corrections of its keyframes.

    A pose-graph optimisation moves keyframes; the frames between two keyframes follow them
    with a correction ``C = T_optimised · inv(T_raw)`` interpolated along the geodesic between
    the two keyframes' (rotation by so(3), translation linearly, by frame index). Frames
    before the first keyframe take its correction; frames after the last take ``after_last``
    (default: the last keyframe's).

    Shape: frame_index (N,), keyframe_index (K,) ascending, corrections (K, 4, 4) -> (N, 4, 4).
    """
    f = np.asarray(frame_index, dtype=np.float64)
    k = np.asarray(keyframe_index, dtype=np.float64)
    C = np.asarray(corrections, dtype=np.float64)
    if C.ndim != 3 or C.shape[1:] != (4, 4) or C.shape[0] != k.shape[0]:
        raise ShapeError(f"interpolate_corrections: corrections {C.shape} for {k.shape[0]} keyframes")
    out = np.empty((len(f), 4, 4))
    if len(k) == 0:
        out[:] = np.eye(4) if after_last is None else np.asarray(after_last)
        return out
    tail = C[-1] if after_last is None else np.asarray(after_last, dtype=np.float64)
    hi = np.searchsorted(k, f, side="right")  # keyframes at or before each frame: hi of them
    for i, (fi, h) in enumerate(zip(f, hi, strict=True)):
        if h == 0:
            out[i] = C[0]
        elif h == len(k):
            out[i] = C[-1] if fi == k[-1] else tail
        else:
            a, b = h - 1, h
            alpha = (fi - k[a]) / (k[b] - k[a])
            Ra, Rb = C[a, :3, :3], C[b, :3, :3]
            R = Ra @ so3_exp(alpha * so3_log(Ra.T @ Rb))
            out[i] = make_pose(R, (1 - alpha) * C[a, :3, 3] + alpha * C[b, :3, 3])
    return out
