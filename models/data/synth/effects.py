"""Per-pixel effects of the conditions (``conditions.Condition``), for the renderer's shading.

They work on the renderer's planes: colour as separate (H, W) float32 planes, masks as 0/1
factors (see the speed notes in ``render``). None of them runs for the base condition.

    world_noise        the condition's periodic noise at world (x, z): where snow drifts and puddles lie
    cover              autumn grass, fallen leaves and snow on the albedo
    wetness            how wet each street pixel is; ``sky_reflection`` adds what it mirrors
    headlight          light of the camera car's low beams at each hit point
    street_light_grid  the street lights' light on the ground, baked once per world
    window_glow        which window panes are lit after dark
    rain_streaks       the streaks of one frame's falling rain
    twig_crown_hit     a bare tree's crown: twigs, with the sky between them
"""

from __future__ import annotations

import cv2
import numpy as np

from models.data.synth.ground import GroundField
from models.data.synth.objects import Primitives, SceneObject
from models.data.synth.textures import TILE
from models.data.synth.tiles import FACADE_BAYS, FACADE_FLOORS

Array = np.ndarray
_F = np.float32

SNOW = (0.84, 0.86, 0.9)
LEAVES = (0.46, 0.24, 0.08)
HEADLIGHT = (1.0, 0.96, 0.88)
STREET_LIGHT = (1.0, 0.76, 0.46)
WINDOW_LIGHT = (1.0, 0.74, 0.45)
NOISE_TEXELS_PER_M = 4.0  # the noise tile (256 texels) repeats every 64 m; its blobs are ~1.5 m
_LAMP_HEIGHT_M = 0.65  # headlights above the road
_STREET_LIGHT_REACH_M = 30.0
_LAMPS = ((-0.75, 1.9), (0.75, 1.9))  # (right, ahead) of the camera, metres, in the car's frame


def _sample(pattern: Array, col: Array, row: Array) -> Array:
    """Bilinear samples of a periodic (n, n) pattern at any (col, row): it wraps."""
    return cv2.remap(pattern, np.asarray(col, _F), np.asarray(row, _F), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def _smoothstep(e0: float, e1: float, x: Array) -> Array:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def world_noise(pattern: Array, x: Array, z: Array) -> Array:
    """The condition's unit-variance noise at world (x, z): fixed to the ground, so drifts stay put."""
    n = _F(pattern.shape[0])
    k = _F(NOISE_TEXELS_PER_M)
    # wrapped here as well, so that the coordinates handed to remap stay small
    u, v = x * k, z * k
    return _sample(pattern, u - np.floor(u / n) * n, v - np.floor(v / n) * n)


def cover(
    albedo: list[Array],
    *,
    snow: float,
    leaves: float,
    grass_tint: tuple[float, float, float] | None,
    dist: Array,
    ground: Array,
    grassy: Array,
    up: Array,
    noise: Array | None,
) -> None:
    """Autumn grass, fallen leaves and snow, blended into the albedo planes in place.

    ``ground`` and ``grassy`` are 0/1 planes (ground pixels; the grass texture), ``up`` (0-1)
    how much an object pixel faces the sky, ``dist`` the distance to the street's centreline.
    Snow lies where nothing clears it: on the verge, piled along the curb and the sidewalk's
    outer edge, thin on the trodden middle of the sidewalk and as slush along the road's edge,
    and on roofs, car roofs and bonnets.
    """
    if grass_tint is not None:
        g = grassy * ground
        for c in range(3):
            albedo[c] *= 1.0 + g * _F(grass_tint[c] - 1.0)
    n = np.zeros_like(dist) if noise is None else noise
    # (amount, colour, cover across the street: distances from the centreline (m) and cover there, on roofs)
    for amount, colour, xs, ys, on_top in (
        (leaves, LEAVES, (5.6, 6.0, 6.6, 7.8, 8.4, 9.0, 12.0), (0.0, 0.45, 0.15, 0.15, 0.55, 0.6, 0.35), 0.0),
        (snow, SNOW, (4.3, 5.5, 5.8, 6.4, 7.0, 7.9, 8.5), (0.0, 0.5, 0.75, 0.95, 0.4, 0.5, 0.98), 0.95),
    ):
        if not amount:
            continue
        base = np.interp(dist, xs, ys).astype(_F) * ground
        if on_top:
            base = np.maximum(base, _F(on_top) * up)
        c_amount = np.clip((base - _F(0.5)) * _F(3.0) + _F(0.5) + _F(0.45) * n, _F(0.0), _F(1.0))
        c_amount *= (base > 0.0) * _F(amount)
        shade = _F(0.95) + _F(0.05) * np.clip(n, _F(-1.0), _F(1.0))
        for c in range(3):
            albedo[c] += c_amount * (_F(colour[c]) * shade - albedo[c])


def wetness(amount: float, dist: Array, ground: Array, noise: Array | None) -> Array:
    """How wet (0-1) each pixel's surface is: road and curb soaked, the sidewalk less, grass hardly;
    puddles where the noise is high."""
    street = np.interp(dist, (0.0, 5.75, 5.8, 8.5, 8.6), (1.0, 1.0, 0.75, 0.75, 0.15)).astype(_F)
    puddles = _F(0.65) if noise is None else _F(0.65) + _F(0.35) * _smoothstep(-0.2, 0.8, noise)
    return (_F(amount) * ground * street * puddles).astype(_F)


def sky_reflection(
    rad: list[Array],
    wet: Array,
    D: list[Array],
    ray_len: Array,
    normal: list[Array],
    horizon: Array,
    zenith: Array,
    clear: Array,
) -> None:
    """Mirror the sky in wet surfaces (Schlick's Fresnel term, water's F0 = 0.02), in place."""
    dx, dy, dz = (d / ray_len for d in D)
    dn = dx * normal[0] + dy * normal[1] + dz * normal[2]
    cos = np.clip(-dn, _F(0.0), _F(1.0))
    fresnel = _F(0.02) + _F(0.98) * (_F(1.0) - cos) ** 5
    ry = dy - _F(2.0) * dn * normal[1]  # y of the reflected ray
    grad = np.sqrt(np.clip(-ry, _F(0.0), _F(1.0)))
    k = wet * fresnel * clear * _F(0.45)  # rough wet asphalt, not a mirror
    for c in range(3):
        sky = _F(horizon[c]) + grad * _F(zenith[c] - horizon[c])
        rad[c] += k * (sky - rad[c])


def headlight(P: list[Array], normal: list[Array], R_car: Array, o: Array, mount_height_m: float) -> Array:
    """Irradiance (H, W) of the camera car's two low beams at the hit points ``P``.

    The lamps sit 0.65 m above the road, 1.9 m ahead of the camera; ``R_car`` is the car's
    rotation (world from car; camera yaw and pitch undone), so the beams follow the road, not
    the camera. Low beams: a cut-off just above the horizontal, a wide spread across, and less
    light aimed at the road close by than far away, as real ones are made.
    """
    out = np.zeros_like(P[0])
    right, down, fwd = (R_car[:, k].astype(_F) for k in range(3))
    for across, ahead in _LAMPS:
        lamp = o + R_car @ np.array([across, mount_height_m - _LAMP_HEIGHT_M, ahead])
        vx, vy, vz = (P[k] - _F(lamp[k]) for k in range(3))
        d2 = np.maximum(vx * vx + vy * vy + vz * vz, _F(0.25))
        cz = vx * fwd[0] + vy * fwd[1] + vz * fwd[2]
        inv_z = _F(1.0) / np.maximum(cz, _F(1e-3))
        h = (vx * right[0] + vy * right[1] + vz * right[2]) * inv_z
        v = (vx * down[0] + vy * down[1] + vz * down[2]) * inv_z  # > 0 below the lamp
        beam = np.exp(-((h * _F(2.6)) ** 2)) * _smoothstep(-0.01, 0.015, v) / (_F(1.0) + (v * _F(33.0)) ** 2)
        incidence = np.maximum(-(vx * normal[0] + vy * normal[1] + vz * normal[2]), _F(0.0)) / np.sqrt(d2)
        out += beam * (cz > 0) * incidence / d2
    return out * _F(900.0)


def street_light_grid(ground: GroundField, prims: Primitives, objects: list[SceneObject]) -> Array:
    """(rows, cols) float32 irradiance of every street light on the ground grid (cos / d^2, 30 m reach)."""
    rows, cols = ground.street.shape[:2]
    out = np.zeros((rows, cols), np.float32)
    reach = int(_STREET_LIGHT_REACH_M / ground.res)
    height = ground.height[..., 0]
    for obj in objects:
        if obj.kind != "pole":
            continue
        head = obj.primitives[2]
        x, y, z = prims.centre[head]
        y += prims.half[head, 1]  # the glowing bottom of the head
        col, row = ground.to_grid(x, z)
        c0, r0 = int(np.round(col)), int(np.round(row))
        rs = slice(max(r0 - reach, 0), min(r0 + reach + 1, rows))
        cs = slice(max(c0 - reach, 0), min(c0 + reach + 1, cols))
        if rs.start >= rs.stop or cs.start >= cs.stop:
            continue
        gz = ground.z0 + ground.res * np.arange(rs.start, rs.stop)[:, None] - z
        gx = ground.x0 + ground.res * np.arange(cs.start, cs.stop)[None, :] - x
        h = np.maximum(height[rs, cs] - y, 0.5)
        d2 = gx * gx + gz * gz + h * h
        fade = np.clip(1.0 - d2 / _STREET_LIGHT_REACH_M**2, 0.0, 1.0) ** 2
        out[rs, cs] += (h / d2**1.5 * fade).astype(np.float32)
    return out * np.float32(30.0)


def lamp_heads(objects: list[SceneObject], count: int) -> Array:
    """(count,) bool: which primitives are street-light heads (their bottoms glow after dark)."""
    out = np.zeros(count, bool)
    for obj in objects:
        if obj.kind == "pole":
            out[obj.primitives[2]] = True
    return out


def window_glow(u: Array, v: Array, pid: Array, fraction: float) -> Array:
    """(H, W) 0/1: the pixels whose window bay (facade tile cell, ``u``/``v`` in texels) is lit.

    Which bays are lit is a hash of the bay and the primitive, so it stays put from frame to frame.
    """
    bay = np.floor(u * _F(FACADE_BAYS / TILE)).astype(np.int64)
    floor = np.floor(v * _F(FACADE_FLOORS / TILE)).astype(np.int64)
    h = (bay * 73856093) ^ (floor * 19349663) ^ (pid.astype(np.int64) * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return (((h >> 8) & 0xFFFF) < int(fraction * 65536)).astype(_F)


def rain_streaks(height: int, width: int, rng: np.random.Generator, count: int, slant: float) -> Array:
    """(H, W) float32 in [0, 1]: one frame's streaks of falling rain, ``count`` at 416x128."""
    n = max(1, round(count * height * width / (416 * 128)))
    x0 = rng.uniform(-0.1 * width, 1.1 * width, n)
    y0 = rng.uniform(-0.2 * height, height, n)
    length = rng.uniform(0.05, 0.16, n) * height
    x1, y1 = x0 + slant * length, y0 + length
    pts = np.round(np.stack([np.stack([x0, y0], 1), np.stack([x1, y1], 1)], 1) * 16).astype(np.int32)
    canvas = np.zeros((height, width), np.float32)
    half = n // 2  # nearer drops brighter than far ones
    cv2.polylines(canvas, list(pts[:half]), False, 1.0, 1, cv2.LINE_AA, shift=4)
    cv2.polylines(canvas, list(pts[half:]), False, 0.45, 1, cv2.LINE_AA, shift=4)
    return canvas


def ellipsoid_quadratic(
    rel: Array, h: Array, dx: Array, dy: Array, dz: Array
) -> tuple[tuple[Array, Array, Array], tuple[Array, Array, Array], Array, Array, Array]:
    """A ray against an axis-aligned ellipsoid (radii ``h``; ``rel`` = origin - centre), in the
    frame where it is the unit sphere: (origin, direction, a, b, disc), the ray's hits being at
    t = (-b +- sqrt(disc)) / a where disc >= 0."""
    ox, oy, oz = rel[0] / h[0], rel[1] / h[1], rel[2] / h[2]
    ex, ey, ez = dx * _F(1.0 / h[0]), dy * _F(1.0 / h[1]), dz * _F(1.0 / h[2])
    a = ex * ex + ey * ey + ez * ez
    b = _F(ox) * ex + _F(oy) * ey + _F(oz) * ez
    c = _F(ox * ox + oy * oy + oz * oz - 1.0)
    return (ox, oy, oz), (ex, ey, ez), a, b, b * b - a * c


def twig_crown_hit(rel: Array, h: Array, dx: Array, dy: Array, dz: Array, pattern: Array, near: float) -> Array:
    """Ray parameter of the first twig of a bare crown (an ellipsoid, radii ``h``; ``rel`` = origin
    - centre), front or back of the shell; 1e30 where the ray passes between the twigs.

    The twigs are the thin zero-crossings of the noise ``pattern``, mapped around the crown and
    stretched upwards, so they read as branches rising from the trunk.
    """
    (ox, oy, oz), (ex, ey, ez), a, b, disc = ellipsoid_quadratic(rel, h, dx, dy, dz)
    root = np.sqrt(np.maximum(disc, _F(0.0)))
    # how close the ray passes to the crown's centre: 1 through it, 0 at the silhouette; the
    # twigs thin out towards the silhouette, so that the crown has no hard outline
    inner = np.sqrt(np.clip(disc / np.maximum(a, _F(1e-12)), _F(0.0), _F(1.0)))
    n = _F(pattern.shape[0])
    out = np.full(dx.shape, _F(1e30))
    for sign in (1.0, -1.0):  # the back of the shell first, so that the front overwrites it
        t = (-b + _F(sign) * root) / a
        qx, qy, qz = _F(ox) + t * ex, _F(oy) + t * ey, _F(oz) + t * ez
        col = (np.arctan2(qz, qx) + _F(np.pi)) * (_F(1.5) * n / _F(2.0 * np.pi))
        row = (qy + _F(1.0)) * _F(0.15) * n
        width = (_F(0.45) + _F(0.3) * np.clip(qy, _F(0.0), _F(1.0))) * inner  # thicker towards the trunk
        twig = np.abs(_sample(pattern, col, row)) < width
        hit = twig & (disc >= 0) & (t > near)
        out = np.where(hit, t, out)
    return out
