"""Procedural drives through a street grid, with KITTI-00-like motion.

The route is a random walk over the junctions of a street grid (irregular block sizes, gently
warped so that streets curve), biased to come back along streets it has driven, so that loops
and revisits occur. Corners are rounded with radii of 8-20 m. A speed profile along the path
(cruise 5-13 m/s, slow-downs, turn speed limited to ~25 deg/s of yaw rate and 3 m/s^2 lateral
acceleration, bounded acceleration and braking) is integrated at 10 Hz. The ground height is a
smooth function of world (x, z); the camera is 1.65 m above it, pitches and rolls with the road
and carries a small vibration.

All randomness comes from ``seed``; a route is a (N, 4, 4) array of ``T_world_camera`` with
pose 0 the identity (the KITTI world).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.data.kitti import KITTI_FRAME_S
from models.data.synth.ground import CAMERA_HEIGHT_M
from models.errors import ConfigError
from models.geometry import euler_to_matrix, make_pose, se3_inverse

Array = np.ndarray

FRAME_DT_S = KITTI_FRAME_S  # drives are rendered at KITTI's frame rate
_STREAM_ROUTE = 11


@dataclass(frozen=True)
class _Grid:
    xs: Array  # street positions along x (metres)
    zs: Array
    radius: Array  # (len(xs), len(zs)) corner radius per junction


def _grid(rng: np.random.Generator, n: int = 7) -> _Grid:
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 130.0, n - 1))])
    zs = np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 130.0, n - 1))])
    return _Grid(xs=xs - xs[n // 2], zs=zs - zs[n // 2], radius=rng.uniform(8.0, 20.0, (n, n)))


_DIRS = [(1, 0), (0, 1), (-1, 0), (0, -1)]  # +x, +z, -x, -z in grid steps


def _walk(rng: np.random.Generator, grid: _Grid, length_m: float) -> list[tuple[int, int]]:
    """Junctions (i, j) visited by a random walk that prefers streets it has driven before."""
    n = len(grid.xs)
    node = (n // 2, n // 2)
    heading = 1
    nodes = [node]
    seen: set[frozenset[tuple[int, int]]] = set()
    total = 0.0
    while total < length_m:
        options, weights = [], []
        for turn, w in ((0, 0.5), (1, 0.25), (-1, 0.25)):
            h = (heading + turn) % 4
            nxt = (node[0] + _DIRS[h][0], node[1] + _DIRS[h][1])
            if not (0 <= nxt[0] < n and 0 <= nxt[1] < n):
                continue
            if frozenset((node, nxt)) in seen:
                w *= 2.5  # revisits make loops
            options.append((h, nxt))
            weights.append(w)
        k = rng.choice(len(options), p=np.asarray(weights) / np.sum(weights))
        heading, nxt = options[k]
        seen.add(frozenset((node, nxt)))
        total += float(np.hypot(grid.xs[nxt[0]] - grid.xs[node[0]], grid.zs[nxt[1]] - grid.zs[node[1]]))
        node = nxt
        nodes.append(node)
    return nodes


def _rounded_path(grid: _Grid, nodes: list[tuple[int, int]], step: float = 0.05) -> Array:
    """Dense (M, 2) polyline through the junctions, corners replaced by circular arcs."""
    pts = np.array([[grid.xs[i], grid.zs[j]] for i, j in nodes])
    out: list[Array] = [pts[:1]]
    cursor = pts[0]
    for k in range(1, len(pts) - 1):
        a, b, c = pts[k - 1], pts[k], pts[k + 1]
        d1 = (b - a) / np.linalg.norm(b - a)
        d2 = (c - b) / np.linalg.norm(c - b)
        cross = d1[0] * d2[1] - d1[1] * d2[0]
        if abs(cross) < 1e-6 and np.dot(d1, d2) > 0:
            continue  # straight through
        r = float(grid.radius[nodes[k]])
        start, end = b - d1 * r, b + d2 * r
        out.append(_line(cursor, start, step))
        side = np.sign(cross)
        normal = side * np.array([-d1[1], d1[0]])
        centre = start + normal * r
        ang0 = np.arctan2(start[1] - centre[1], start[0] - centre[0])
        arc = ang0 + side * np.linspace(0.0, np.pi / 2, max(int(0.5 * np.pi * r / step), 2))
        out.append(centre + r * np.stack([np.cos(arc), np.sin(arc)], 1))
        cursor = end
    out.append(_line(cursor, pts[-1], step))
    path = np.concatenate(out)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6])
    return path[keep]


def _line(a: Array, b: Array, step: float) -> Array:
    n = max(int(np.linalg.norm(b - a) / step), 1)
    return a + (b - a) * (np.arange(1, n + 1) / n)[:, None]


def _warp_params(rng: np.random.Generator) -> list[tuple[int, float, float, float]]:
    """A smooth displacement of the plane, so that grid streets curve gently (radii of hundreds of m)."""
    out = []
    for axis in (0, 1):
        for _ in range(2):
            amp = rng.uniform(4.0, 12.0)
            wave = rng.uniform(350.0, 700.0)
            phase = rng.uniform(0.0, 2 * np.pi)
            out.append((axis, amp, wave, phase))
    return out


def _warp(params: list[tuple[int, float, float, float]], xz: Array) -> Array:
    out = xz.copy()
    for axis, amp, wave, phase in params:
        out[:, axis] += amp * np.sin(2 * np.pi * xz[:, 1 - axis] / wave + phase)
    return out


def _side_streets(grid: _Grid, nodes: list[tuple[int, int]], length: float = 60.0) -> list[Array]:
    """Straight stubs (M, 2) from each junction on the walk along all four grid directions.

    Where a stub runs along a street the route drives, the centreline drops it as a duplicate;
    what is left are the side streets of the junctions.
    """
    out = []
    for i, j in dict.fromkeys(nodes):
        start = np.array([grid.xs[i], grid.zs[j]])
        for dx, dz in _DIRS:
            ni, nj = i + dx, j + dz
            if 0 <= ni < len(grid.xs) and 0 <= nj < len(grid.zs):
                reach = min(length, float(np.hypot(grid.xs[ni] - grid.xs[i], grid.zs[nj] - grid.zs[j])))
            else:
                reach = length
            steps = np.arange(0.0, reach + 1e-9, 1.0)
            out.append(start + steps[:, None] * np.array([dx, dz], np.float64))
    return out


def _terrain(rng: np.random.Generator) -> tuple[Array, Array, Array]:
    """Parameters of a sum of plane waves: amplitudes (m), wave vectors (rad/m), phases."""
    k = 4
    amp = rng.uniform(0.8, 2.5, k)
    wave = rng.uniform(400.0, 1000.0, k)
    ang = rng.uniform(0.0, 2 * np.pi, k)
    vec = (2 * np.pi / wave)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    return amp, vec, rng.uniform(0.0, 2 * np.pi, k)


def _height(terrain: tuple[Array, Array, Array], xz: Array) -> tuple[Array, Array]:
    """Ground y (down) and its gradient (d/dx, d/dz) at points (M, 2)."""
    amp, vec, phase = terrain
    arg = xz @ vec.T + phase
    h = (amp * np.sin(arg)).sum(1)
    grad = (amp * np.cos(arg)) @ vec
    return h, grad


def _smooth_noise(rng: np.random.Generator, n: int, corr: float, sigma: float) -> Array:
    """n samples of Gaussian-filtered white noise: smooth (differentiable), correlation length
    ``corr`` samples, standard deviation ``sigma``. A route's headings and speeds are
    derivatives of it, so it must be smooth, not a random walk."""
    from scipy.ndimage import gaussian_filter1d

    pad = int(4 * corr) + 1
    white = rng.standard_normal(n + 2 * pad)
    out = gaussian_filter1d(white, max(corr, 1e-3), mode="wrap")[pad : pad + n]
    return out * (sigma / max(float(np.std(out)), 1e-12)) if n > 1 else out * 0.0


def _speed_profile(rng: np.random.Generator, s: Array, curvature: Array) -> Array:
    """Speed (m/s) at each path sample: cruise, slow-downs, turn limits, bounded acceleration."""
    ds = np.diff(s, prepend=s[0])
    n = len(s)
    step = max(float(np.median(ds[1:])) if n > 1 else 1.0, 1e-3)
    cruise = rng.uniform(9.5, 12.0) + _smooth_noise(rng, n, 150.0 / step, 1.5)
    # occasional slow-downs (traffic, crossings): dips to 2-5 m/s about 30 m long
    pos = rng.uniform(80.0, 400.0)
    while pos < s[-1]:
        depth = rng.uniform(2.0, 5.0)
        cruise = np.where(np.abs(s - pos) < 15.0, np.minimum(cruise, depth + 5.0 * np.abs(s - pos) / 15.0), cruise)
        pos += rng.uniform(250.0, 600.0)
    v = np.clip(cruise, 5.0, 13.0)
    yaw_rate = np.radians(rng.uniform(22.0, 26.0))
    kappa = np.abs(curvature)
    with np.errstate(divide="ignore"):
        v = np.minimum(v, np.where(kappa > 1e-6, yaw_rate / kappa, np.inf))
        v = np.minimum(v, np.where(kappa > 1e-6, np.sqrt(3.0 / kappa), np.inf))
    v = np.maximum(v, 1.5)
    acc, dec = 1.2, 2.0
    for i in range(1, n):  # forward: bounded acceleration
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * acc * ds[i]))
    for i in range(n - 2, -1, -1):  # backward: bounded braking
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * dec * ds[i + 1]))
    return v


def make_procedural_route(seed: int, frames: int) -> Array:
    """A drive of ``frames`` poses at 10 Hz through a procedural street grid; (N, 4, 4) T_world_camera."""
    return make_procedural_drive(seed, frames)[0]


def make_procedural_drive(seed: int, frames: int) -> tuple[Array, list[Array]]:
    """``make_procedural_route`` plus the side streets of the junctions it passes.

    Returns (poses (N, 4, 4), streets: polylines (M, 2) in the same world x, z), ready for
    ``World.build(poses, seed, streets=streets)``.
    """
    if frames < 1:
        raise ConfigError(f"a route needs at least 1 frame, got {frames}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _STREAM_ROUTE]))
    grid = _grid(rng)
    length = frames * 1.4 + 200.0
    nodes = _walk(rng, grid, length)
    warp = _warp_params(rng)
    path = _warp(warp, _rounded_path(grid, nodes))
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    # resample evenly (0.1 m), then heading and curvature from smoothed differences
    ss = np.arange(0.0, s[-1], 0.1)
    xz = np.stack([np.interp(ss, s, path[:, 0]), np.interp(ss, s, path[:, 1])], 1)
    # a little lateral wander inside the lane
    d = np.gradient(xz, axis=0)
    tan = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tan[:, 1], tan[:, 0]], 1)
    xz = xz + normal * _smooth_noise(rng, len(ss), 400.0, 0.15)[:, None]
    d = np.gradient(xz, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 0], d[:, 1]))  # yaw about y: forward = (sin, 0, cos)
    k = 20  # +-2 m
    curvature = (np.roll(heading, -k) - np.roll(heading, k)) / (2 * k * 0.1)
    curvature[:k] = curvature[k]
    curvature[-k:] = curvature[-k - 1]
    v = _speed_profile(rng, ss, curvature)

    # integrate the speed profile in time: s(t + dt) = s(t) + v(s) dt, in 10 sub-steps
    s_frames = np.empty(frames)
    pos = 0.0
    for i in range(frames):
        s_frames[i] = pos
        for _ in range(10):
            pos += float(np.interp(pos, ss, v)) * FRAME_DT_S / 10
        pos = min(pos, ss[-1])
    fx = np.interp(s_frames, ss, xz[:, 0])
    fz = np.interp(s_frames, ss, xz[:, 1])
    yaw = np.interp(s_frames, ss, heading)

    terrain = _terrain(rng)
    pts = np.stack([fx, fz], 1)
    ground_y, grad = _height(terrain, pts)
    fwd = np.stack([np.sin(yaw), np.cos(yaw)], 1)
    right = np.stack([np.cos(yaw), -np.sin(yaw)], 1)
    slope_fwd = np.sum(grad * fwd, 1)  # d ground_y / d forward (y down)
    slope_right = np.sum(grad * right, 1)
    # vibration: a few frames of correlation, about a tenth of a degree
    pitch = np.arctan(-slope_fwd) + np.radians(_smooth_noise(rng, frames, 3.0, 0.12))
    # The world's road is laterally level (it is built from the route's own heights), and real
    # roads are banked far less than the land they cross: roll gets only a small crossfall.
    roll = 0.15 * np.arctan(slope_right) + np.radians(_smooth_noise(rng, frames, 3.0, 0.10))
    yaw = yaw + np.radians(_smooth_noise(rng, frames, 5.0, 0.04))
    bounce = _smooth_noise(rng, frames, 2.0, 0.002)
    R = euler_to_matrix(np.stack([yaw, pitch, roll], 1), order="yxz")
    t = np.stack([fx, ground_y - CAMERA_HEIGHT_M + bounce, fz], 1)
    poses = make_pose(R, t)
    to_world = se3_inverse(poses[0])
    # side streets of the junctions the drive actually reaches, in the same world frame
    reached = poses[:, [0, 2], 3]
    streets = []
    for stub in _side_streets(grid, nodes):
        stub = _warp(warp, stub)
        if np.min(np.linalg.norm(reached[::5, None, :] - stub[None, :1, :], axis=-1)) > 30.0:
            continue
        h, _ = _height(terrain, stub)
        p = np.stack([stub[:, 0], h - CAMERA_HEIGHT_M, stub[:, 1]], 1) @ to_world[:3, :3].T + to_world[:3, 3]
        streets.append(p[:, [0, 2]])
    return to_world[None] @ poses, streets
