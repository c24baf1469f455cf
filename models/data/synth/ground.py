"""The ground of a world: a height field that follows the route, and the street fields.

Both live on one regular grid over the route's bounding box (plus a margin), cell ``res`` metres,
row = z, column = x, so the renderer samples them with ``cv2.remap``:

- ``height`` (rows, cols, 3): ground y (world, y down) and its slopes dy/dx, dy/dz;
- ``street`` (rows, cols, 5): distance to the nearest centreline, that centreline's arc length
  at the point, a junction flag (no paint inside junctions),
  sun visibility (cast shadows) and ambient occlusion.

The height field is a normalised Gaussian convolution of the ground heights under the route
(1.65 m below each camera), blended into a much broader fill far from the route, then corrected
by a few residual passes so that it meets the route to about a millimetre.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from models.errors import ShapeError

Array = np.ndarray

CAMERA_HEIGHT_M = 1.65
STREET_CHANNELS = ("dist", "arc", "junction", "sun", "ao")
ST_DIST, ST_ARC, ST_JUNCTION, ST_SUN, ST_AO = range(len(STREET_CHANNELS))
FAR_DISTANCE_M = 60.0
EXTENSION_M = 120.0  # the street continues this far straight beyond both ends of the route


@dataclass(frozen=True)
class Centreline:
    """The deduplicated driven path on the ground, densely resampled.

    ``xz`` (M, 2) sample positions, ``tangent`` (M, 2) unit directions, ``arc`` (M,) arc length
    along the route where the sample was first driven, ``curvature`` (M,) signed (1/m, > 0
    turning left, towards cross(t, n) > 0), ``junction`` (M,) 1 where another street of the
    route crosses nearby, ``driven`` (M,) False on the straight extensions beyond the route's ends.
    """

    xz: Array
    tangent: Array
    arc: Array
    curvature: Array
    junction: Array
    driven: Array
    spacing: float


def _route_xz(route_poses: Array) -> Array:
    route_poses = np.asarray(route_poses, dtype=np.float64)
    if route_poses.ndim != 3 or route_poses.shape[1:] != (4, 4) or len(route_poses) == 0:
        raise ShapeError(f"route poses: expected (N, 4, 4) with N >= 1, got {route_poses.shape}")
    return route_poses[:, [0, 2], 3]


def _resample(xz: Array, spacing: float) -> tuple[Array, Array, Array, Array]:
    """A polyline (M, 2) every ``spacing`` metres: points, arc length, unit tangents, curvature."""
    steps = np.linalg.norm(np.diff(xz, axis=0), axis=1)
    keep = np.concatenate([[True], steps > 1e-6])
    xz_k = xz[keep]
    s_k = np.concatenate([[0.0], np.cumsum(steps[steps > 1e-6])])
    s = np.arange(0.0, s_k[-1] + 1e-9, spacing)
    pts = np.stack([np.interp(s, s_k, xz_k[:, 0]), np.interp(s, s_k, xz_k[:, 1])], 1)
    # tangent from positions 2 m apart, so that GPS-like jitter of a real route does not wobble it
    k = max(1, round(2.0 / spacing))
    idx = np.arange(len(pts))
    tan = pts[np.minimum(idx + k, len(pts) - 1)] - pts[np.maximum(idx - k, 0)]
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    t_ahead, t_behind = tan[np.minimum(idx + k, len(pts) - 1)], tan[np.maximum(idx - k, 0)]
    curv = (t_behind[:, 0] * t_ahead[:, 1] - t_behind[:, 1] * t_ahead[:, 0]) / (2.0 * k * spacing)
    return pts, s, tan, curv


def route_centreline(
    route_poses: Array, spacing: float = 0.25, dedupe_radius: float = 3.5, streets: Sequence[Array] = ()
) -> Centreline:
    """Resample the camera path every ``spacing`` metres and drop later passes over a street.

    A revisit (the route coming back along a street it already drove, in either direction)
    would otherwise give each point two arc lengths, and the lane dashes would be garbled.
    ``streets`` are further centrelines (polylines (M, 2) in world x, z) that the route does not
    drive, such as the side streets of its junctions; they come after the route, so where one
    runs along a driven street it is the one dropped.
    """
    xz = _route_xz(route_poses)
    if float(np.linalg.norm(np.diff(xz, axis=0), axis=1).sum()) < 1.0:
        # A (nearly) standing car: lay a short straight street along its heading.
        fwd = np.asarray(route_poses)[0, [0, 2], 2]
        fwd = fwd / np.linalg.norm(fwd) if np.linalg.norm(fwd) > 1e-6 else np.array([0.0, 1.0])
        xz = np.stack([xz[0] - 40.0 * fwd, xz[0] + 40.0 * fwd])
    pts, s, tan, curv = _resample(xz, spacing)

    # The street goes on beyond both ends of the drive: a camera at the last pose looks ahead
    # onto road, not onto a field where the route happens to stop.
    ext = np.arange(1, int(EXTENSION_M / spacing) + 1) * spacing
    parts = [
        (pts[0] - ext[::-1, None] * tan[0], -ext[::-1], np.repeat(tan[:1], len(ext), 0), np.zeros(len(ext)), False),
        (pts, s, tan, curv, True),
        (pts[-1] + ext[:, None] * tan[-1], s[-1] + ext, np.repeat(tan[-1:], len(ext), 0), np.zeros(len(ext)), False),
    ]
    # side streets get arc lengths of their own, far from the route's and from each other's
    offset = float(s[-1] + EXTENSION_M + 100.0)
    for street in streets:
        street = np.asarray(street, np.float64)
        if street.ndim != 2 or street.shape[1] != 2 or len(street) < 2:
            raise ShapeError(f"street: expected a polyline (M, 2) with M >= 2, got {street.shape}")
        sp, ss, st_, sc = _resample(street, spacing)
        parts.append((sp, ss + offset, st_, sc, False))
        offset += float(ss[-1]) + 100.0
    pts = np.concatenate([p[0] for p in parts])
    s = np.concatenate([p[1] for p in parts])
    tan = np.concatenate([p[2] for p in parts])
    curv = np.concatenate([p[3] for p in parts])
    driven = np.concatenate([np.full(len(p[0]), p[4]) for p in parts])

    pairs = cKDTree(pts).query_pairs(dedupe_radius, output_type="ndarray")
    drop = np.zeros(len(pts), bool)
    if len(pairs):
        i, j = pairs.min(1), pairs.max(1)
        revisit = (s[j] - s[i] > 4.0 * dedupe_radius) & (np.abs(np.sum(tan[i] * tan[j], 1)) > 0.7)
        drop[j[revisit]] = True
    pts, tan, s, curv, driven = pts[~drop], tan[~drop], s[~drop], curv[~drop], driven[~drop]

    junction = np.zeros(len(pts), np.float32)
    pairs = cKDTree(pts).query_pairs(9.0, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        crossing = (np.abs(s[i] - s[j]) > 25.0) & (np.abs(np.sum(tan[i] * tan[j], 1)) < 0.8)
        junction[i[crossing]] = 1.0
        junction[j[crossing]] = 1.0
    return Centreline(xz=pts, tangent=tan, arc=s, curvature=curv, junction=junction, driven=driven, spacing=spacing)


def _splat(shape: tuple[int, int], col: Array, row: Array, values: Array) -> Array:
    """Bilinear splat of point values onto a grid (the adjoint of bilinear sampling)."""
    c0, r0 = np.floor(col).astype(np.int64), np.floor(row).astype(np.int64)
    fc, fr = col - c0, row - r0
    out = np.zeros(shape[0] * shape[1])
    for dr, dc, w in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        rr = np.clip(r0 + dr, 0, shape[0] - 1)
        cc = np.clip(c0 + dc, 0, shape[1] - 1)
        out += np.bincount(rr * shape[1] + cc, weights=w * values, minlength=out.size)
    return out.reshape(shape)


def bilinear(grid: Array, col: Array, row: Array) -> Array:
    """Bilinear samples of grid (rows, cols[, C]) at fractional (col, row), edges clamped (float64)."""
    rows, cols = grid.shape[:2]
    col = np.clip(np.asarray(col, np.float64), 0.0, cols - 1.0)
    row = np.clip(np.asarray(row, np.float64), 0.0, rows - 1.0)
    c0 = np.minimum(np.floor(col).astype(np.int64), cols - 2) if cols > 1 else np.zeros(col.shape, np.int64)
    r0 = np.minimum(np.floor(row).astype(np.int64), rows - 2) if rows > 1 else np.zeros(row.shape, np.int64)
    fc, fr = col - c0, row - r0
    if grid.ndim == 3:
        fc, fr = fc[..., None], fr[..., None]
    c1, r1 = np.minimum(c0 + 1, cols - 1), np.minimum(r0 + 1, rows - 1)

    def at(r: Array, c: Array) -> Array:
        return grid[r, c].astype(np.float64)

    top = at(r0, c0) * (1 - fc) + at(r0, c1) * fc
    bot = at(r1, c0) * (1 - fc) + at(r1, c1) * fc
    return top * (1 - fr) + bot * fr


def _blur(img: Array, sigma_cells: float) -> Array:
    img = np.asarray(img, np.float64)
    if sigma_cells > 8.0:
        # broad blurs on a coarser copy: same result to well under a centimetre, far cheaper
        f = int(sigma_cells // 4)
        small = cv2.resize(img, (max(img.shape[1] // f, 1), max(img.shape[0] // f, 1)), interpolation=cv2.INTER_AREA)
        small = cv2.GaussianBlur(small.astype(np.float64), (0, 0), sigma_cells / f, borderType=cv2.BORDER_REPLICATE)
        return cv2.resize(small, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)
    return cv2.GaussianBlur(img, (0, 0), sigma_cells, borderType=cv2.BORDER_REPLICATE)


@dataclass
class GroundField:
    """Height and street fields on one grid; see the module docstring for the channels."""

    x0: float
    z0: float
    res: float
    height: Array  # (rows, cols, 3) float32
    street: Array  # (rows, cols, 5) float32

    def to_grid(self, x: Array, z: Array) -> tuple[Array, Array]:
        """World (x, z) -> fractional (col, row) of the grid."""
        return (np.asarray(x) - self.x0) / self.res, (np.asarray(z) - self.z0) / self.res

    def ground_y(self, x: Array, z: Array) -> Array:
        """Ground height (world y, down) at world (x, z); any shape, vectorised."""
        col, row = self.to_grid(x, z)
        return bilinear(self.height[..., 0], col, row)

    def ground_normal(self, x: Array, z: Array) -> Array:
        """Unit upward normal (..., 3) of the ground at world (x, z)."""
        col, row = self.to_grid(x, z)
        g = bilinear(self.height[..., 1:], col, row)
        n = np.stack([g[..., 0], -np.ones(g.shape[:-1]), g[..., 1]], -1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def street_at(self, x: Array, z: Array) -> Array:
        """Street channels (..., 5) at world (x, z), in the order of ``STREET_CHANNELS``."""
        col, row = self.to_grid(x, z)
        return bilinear(self.street, col, row)

    def polygon_to_grid(self, poly_xz: Array) -> Array:
        """(K, 2) world polygon -> (K, 2) float grid coordinates (col, row)."""
        col, row = self.to_grid(poly_xz[:, 0], poly_xz[:, 1])
        return np.stack([col, row], 1)


def _dense_route_ground(route_poses: Array, step: float = 0.5) -> tuple[Array, Array]:
    """Ground points (x, z) and heights under the camera path, every ~``step`` metres and at each pose."""
    c = np.asarray(route_poses)[:, :3, 3]
    pts = [c[:1]]
    for a, b in itertools.pairwise(c):
        n = int(np.linalg.norm(b[[0, 2]] - a[[0, 2]]) // step)
        if n:
            t = (np.arange(1, n + 1) / (n + 1))[:, None]
            pts.append(a + t * (b - a))
        pts.append(b[None])
    p = np.concatenate(pts)
    return p[:, [0, 2]], p[:, 1] + CAMERA_HEIGHT_M


def build_ground(route_poses: Array, centreline: Centreline, res: float = 0.5, margin: float = 90.0) -> GroundField:
    """Height and street fields for a route (sun and AO channels start clear: 1)."""
    xz_all = np.concatenate([_route_xz(route_poses), centreline.xz])
    lo, hi = xz_all.min(0) - margin, xz_all.max(0) + margin
    cols, rows = int(np.ceil((hi[0] - lo[0]) / res)) + 1, int(np.ceil((hi[1] - lo[1]) / res)) + 1
    field = GroundField(
        x0=float(lo[0]),
        z0=float(lo[1]),
        res=res,
        height=np.zeros((rows, cols, 3), np.float32),
        street=np.zeros((rows, cols, len(STREET_CHANNELS)), np.float32),
    )
    _fill_height(field, route_poses)
    _fill_street(field, centreline)
    return field


def _revisit_conflict(pxz: Array, ph: Array, radius: float = 3.0) -> Array:
    """Per route ground sample, in [0, 1]: how much another pass over the same spot disagrees in height.

    Real ground truth (KITTI-00) revisits a street up to a metre higher or lower than before, half
    a metre to the side; no single smooth surface meets both passes, so there the field keeps its
    smooth average instead of being forced onto each pass (which would raise a ridge in the road).
    """
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pxz, axis=0), axis=1))])
    pairs = cKDTree(pxz).query_pairs(radius, output_type="ndarray")
    gap = np.zeros(len(ph))
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        other = np.abs(arc[i] - arc[j]) > 20.0
        i, j = i[other], j[other]
        dh = np.abs(ph[i] - ph[j])
        np.maximum.at(gap, i, dh)
        np.maximum.at(gap, j, dh)
    c = np.clip((gap - 0.03) / 0.12, 0.0, 1.0)
    if c.any():
        # fade in and out along the route over ~10 m, so that the road does not kink where it starts
        step = max(float(np.median(np.diff(arc))), 1e-3) if len(arc) > 1 else 1.0
        c = np.clip(1.5 * cv2.GaussianBlur(c.reshape(1, -1), (0, 0), 10.0 / step).ravel(), c, 1.0)
    return c


def _fill_height(field: GroundField, route_poses: Array) -> None:
    shape = field.height.shape[:2]
    pxz, ph = _dense_route_ground(route_poses)
    col, row = field.to_grid(pxz[:, 0], pxz[:, 1])
    w = _splat(shape, col, row, np.ones(len(ph)))
    wh = _splat(shape, col, row, ph)
    sigma_near, sigma_far = 4.0 / field.res, 40.0 / field.res
    den_n, num_n = _blur(w, sigma_near), _blur(wh, sigma_near)
    den_f, num_f = _blur(w, sigma_far), _blur(wh, sigma_far)
    on_route = float(np.median(bilinear(den_n, col, row)))
    # far from the route the fill relaxes to the mean height instead of dividing tiny numbers
    mean_h, prior = float(ph.mean()), 1e-3 * on_route
    far = (num_f + prior * mean_h) / (den_f + prior)
    near = num_n / np.maximum(den_n, 1e-12)
    beta = den_n / (den_n + 0.15 * on_route)
    h = beta * near + (1 - beta) * far
    # residual passes: pull the field onto the route where the blur left it off
    target = ph - (ph - bilinear(h, col, row)) * _revisit_conflict(pxz, ph)
    sigma_fix = 1.5 / field.res
    den_fix = _blur(w, sigma_fix)
    eps = 0.05 * float(np.median(bilinear(den_fix, col, row)))
    for _ in range(12):
        r = target - bilinear(h, col, row)
        if np.abs(r).max() < 5e-4:
            break
        h += _blur(_splat(shape, col, row, r), sigma_fix) / (den_fix + eps)
    gz, gx = np.gradient(h, field.res)
    field.height[..., 0] = h
    field.height[..., 1] = gx
    field.height[..., 2] = gz


def _fill_street(field: GroundField, line: Centreline) -> None:
    rows, cols = field.street.shape[:2]
    xs = field.x0 + field.res * np.arange(cols)
    zs = field.z0 + field.res * np.arange(rows)
    tree = cKDTree(line.xz)
    out = field.street
    out[..., ST_DIST] = FAR_DISTANCE_M
    out[..., ST_SUN] = 1.0
    out[..., ST_AO] = 1.0
    band = 512
    for r0 in range(0, rows, band):
        gz, gx = np.meshgrid(zs[r0 : r0 + band], xs, indexing="ij")
        q = np.stack([gx.ravel(), gz.ravel()], 1)
        dist, idx = tree.query(q, distance_upper_bound=FAR_DISTANCE_M, workers=-1)
        ok = np.isfinite(dist)
        k = idx[ok]
        rel = q[ok] - line.xz[k]
        t = line.tangent[k]
        along = rel[:, 0] * t[:, 0] + rel[:, 1] * t[:, 1]
        signed = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]  # > 0 on the left
        across = np.abs(signed)
        # On a curve the arc length at lateral offset d advances 1 / (1 - curvature d) times
        # slower than the centreline's; without this the arc field jumps between samples and
        # dashes and paving joints come out ragged on the inside of bends.
        stretch = 1.0 / np.clip(1.0 - line.curvature[k] * signed, 0.3, 3.0)
        # beyond the ends of a centreline piece the distance is to its end, not to the tangent line
        past = np.maximum(np.abs(along) - 0.5 * line.spacing, 0.0)
        block = out[r0 : r0 + band].reshape(-1, out.shape[2])
        block[ok, ST_DIST] = np.minimum(np.sqrt(across**2 + past**2), FAR_DISTANCE_M)
        block[ok, ST_ARC] = line.arc[k] + along * stretch
        block[ok, ST_JUNCTION] = line.junction[k]
        out[r0 : r0 + band] = block.reshape(out[r0 : r0 + band].shape)
