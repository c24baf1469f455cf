"""The objects of a world: buildings, parked cars, street lights and trees, as ray-traceable primitives.

Objects are placed along the deduplicated centreline, on both sides, and every candidate is
checked against the whole route (all passes, every ~0.5 m): nothing comes within
``MIN_OBJECT_CLEARANCE_M`` of the driven path, and buildings keep clear of every driven street's
sidewalk, so that where the route crosses or revisits itself no house stands on another street.

Primitives are stored as a struct of arrays (``Primitives``) for the renderer; ``SceneObject``
keeps each object's kind and ground footprint (a convex polygon) for clearance checks.

Box faces are numbered ``2 * axis + (sign > 0)`` in the box's local frame (x along the road,
y down, z across), so face 2 (-y) is the roof.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields
from enum import IntEnum

import cv2
import numpy as np
from scipy.spatial import cKDTree

from models.data.synth.ground import Centreline, GroundField
from models.data.synth.street import (
    BUILDING_CLEARANCE_M,
    CURB_OUTER_M,
    MIN_OBJECT_CLEARANCE_M,
    ROAD_HALF_WIDTH_M,
    Material,
)
from models.data.synth.textures import TILE
from models.data.synth.tiles import (
    BARK_TILE_M,
    CAR_BODY_TOP_M,
    FACADE_BAYS,
    FACADE_FLOORS,
    FOLIAGE_TILE_M,
    METAL_TILE_M,
    ROOF_TILE_M,
    FacadeStyle,
    TileSet,
)

Array = np.ndarray


class Kind(IntEnum):
    BOX = 0
    CYLINDER = 1  # vertical; half = (radius, half height, radius)
    ELLIPSOID = 2  # axis-aligned; half = radii


@dataclass(frozen=True)
class SceneObject:
    """One object: ``kind`` is "building", "car", "pole" or "tree"; ``footprint`` (K, 2) is a
    convex polygon in world (x, z) that contains the object's ground shadow from above."""

    kind: str
    footprint: Array
    primitives: tuple[int, ...]


@dataclass
class Primitives:
    """All primitives of a world, struct-of-arrays, P entries each."""

    kind: Array  # (P,) int8 Kind
    centre: Array  # (P, 3) float64
    half: Array  # (P, 3) float64
    yaw: Array  # (P,) float64, rotation about world y: local x -> (cos, 0, -sin)
    material: Array  # (P,) uint8 Material
    face_tex: Array  # (P, 6) int32 tile per face (cylinders/ellipsoids use face 0)
    face_scale: Array  # (P, 6, 2) float32 texels per metre (u, v)
    tint: Array  # (P, 3) float32
    ground_floor_tex: Array  # (P,) int32, -1 when the facade has no separate ground floor
    ground_floor_m: Array  # (P,) float32
    ground_line_m: Array  # (P,) float32, height of the facade's ground line above the box bottom
    object_id: Array  # (P,) int32

    def __len__(self) -> int:
        return len(self.kind)

    def corners(self) -> Array:
        """(P, 8, 3) world corners of each primitive's oriented bounding box."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
        local = signs[None] * self.half[:, None, :]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = c * local[..., 0] + s * local[..., 2]
        z = -s * local[..., 0] + c * local[..., 2]
        return np.stack([x, local[..., 1], z], -1) + self.centre[:, None, :]

    def take(self, idx: Array) -> Primitives:
        """The primitives at ``idx`` (an index array or boolean mask), in that order."""
        return Primitives(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def concatenate(self, other: Primitives) -> Primitives:
        """These primitives, then ``other``'s (indices of these stay valid)."""
        return Primitives(
            **{f.name: np.concatenate([getattr(self, f.name), getattr(other, f.name)]) for f in fields(self)}
        )


@dataclass
class _Builder:
    """Accumulates primitives and objects while placing them."""

    rows: list[dict[str, object]] = field(default_factory=list)
    objects: list[SceneObject] = field(default_factory=list)

    def prim(self, **kw: object) -> int:
        self.rows.append(kw)
        return len(self.rows) - 1

    def finish(self) -> Primitives:
        n = len(self.rows)

        def col(name: str, default: object, dtype: type, shape: tuple[int, ...] = ()) -> Array:
            out: Array = np.empty((n, *shape), dtype)
            for i, r in enumerate(self.rows):
                out[i] = r.get(name, default)
            return out

        return Primitives(
            kind=col("kind", 0, np.int8),
            centre=col("centre", 0.0, np.float64, (3,)),
            half=col("half", 0.0, np.float64, (3,)),
            yaw=col("yaw", 0.0, np.float64),
            material=col("material", 0, np.uint8),
            face_tex=col("face_tex", 0, np.int32, (6,)),
            face_scale=col("face_scale", 1.0, np.float32, (6, 2)),
            tint=col("tint", 1.0, np.float32, (3,)),
            ground_floor_tex=col("gf_tex", -1, np.int32),
            ground_floor_m=col("gf_m", 0.0, np.float32),
            ground_line_m=col("ground_line", 0.0, np.float32),
            object_id=col("object_id", -1, np.int32),
        )


# --------------------------------------------------------------------------- geometry helpers


def polygon_distance(poly: Array, pts: Array) -> Array:
    """Distance (N,) from points (N, 2) to a convex polygon (K, 2) in the plane; 0 inside."""
    poly = np.asarray(poly, np.float64)
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    ap = pts[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(pts[:, None, :] - closest, axis=-1).min(1)
    cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
    inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
    return np.where(inside, 0.0, d)


def _rect(centre: Array, t: Array, n: Array, length: float, width: float) -> Array:
    """Corners (4, 2) of a rectangle with sides ``length`` along unit ``t`` and ``width`` along ``n``."""
    hl, hw = 0.5 * length * t, 0.5 * width * n
    return np.stack([centre - hl - hw, centre + hl - hw, centre + hl + hw, centre - hl + hw])


def _circle(centre: Array, radius: float, k: int = 12) -> Array:
    """A k-gon that contains the circle (vertices at radius / cos(pi / k))."""
    ang = np.arange(k) * 2 * np.pi / k
    r = radius / np.cos(np.pi / k)
    return centre[None] + r * np.stack([np.cos(ang), np.sin(ang)], 1)


def shadow_points(prims: Primitives, k: int) -> Array:
    """Points (M, 3) on or around primitive k whose sun projections hull its shadow."""
    c, h = prims.centre[k], prims.half[k]
    if prims.kind[k] == Kind.BOX:
        return prims.corners()[k] if len(prims) else np.zeros((0, 3))
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    if prims.kind[k] == Kind.CYLINDER:
        ring = np.stack([h[0] * np.cos(ang), np.zeros_like(ang), h[2] * np.sin(ang)], 1)
        return np.concatenate([c + ring + [0, -h[1], 0], c + ring + [0, h[1], 0]])
    pts = []
    for lat in np.linspace(-1.2, 1.2, 5):
        pts.append(
            np.stack(
                [
                    h[0] * np.cos(lat) * np.cos(ang),
                    h[1] * np.sin(lat) * np.ones_like(ang),
                    h[2] * np.cos(lat) * np.sin(ang),
                ],
                1,
            )
        )
    return c + np.concatenate(pts)


def _hull(points: Array) -> Array:
    hull = cv2.convexHull(np.asarray(points, np.float32))
    return hull.reshape(-1, 2).astype(np.float64)


def _yaw_of(t: Array) -> float:
    """Yaw that maps the box's local x onto the unit ground direction ``t`` = (tx, tz)."""
    return float(np.arctan2(-t[1], t[0]))


class _Occupancy:
    """A 0.5 m raster of what is already built, so new objects do not overlap old ones."""

    def __init__(self, ground: GroundField, cell: float = 0.5) -> None:
        rows, cols = ground.street.shape[:2]
        scale = ground.res / cell
        self.x0, self.z0, self.cell = ground.x0, ground.z0, cell
        self.mask = np.zeros((int(rows * scale) + 2, int(cols * scale) + 2), np.uint8)

    def _px(self, poly: Array) -> Array:
        return np.round(np.stack([(poly[:, 0] - self.x0) / self.cell, (poly[:, 1] - self.z0) / self.cell], 1)).astype(
            np.int32
        )

    def free(self, poly: Array) -> bool:
        px = self._px(poly)
        lo = np.maximum(px.min(0) - 1, 0)
        hi = np.minimum(px.max(0) + 2, [self.mask.shape[1], self.mask.shape[0]])
        if np.any(hi <= lo):
            return True
        patch = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
        cv2.fillConvexPoly(patch, px - lo, 1)
        return not np.any(patch & self.mask[lo[1] : hi[1], lo[0] : hi[0]])

    def add(self, poly: Array) -> None:
        cv2.fillConvexPoly(self.mask, self._px(poly), 1)


class _Clearance:
    """Distance checks of footprints against the whole driven path."""

    def __init__(self, path_xz: Array) -> None:
        self.path = path_xz
        self.tree = cKDTree(path_xz)

    def ok(self, poly: Array, min_dist: float) -> bool:
        centre = poly.mean(0)
        reach = float(np.linalg.norm(poly - centre, axis=1).max())
        idx = self.tree.query_ball_point(centre, reach + min_dist)
        if not idx:
            return True
        return bool(polygon_distance(poly, self.path[idx]).min() >= min_dist)


def dense_path(route_poses: Array, step: float = 0.5) -> Array:
    """Camera positions (x, z) of the route, plus linear in-betweens every ``step`` metres."""
    xz = np.asarray(route_poses)[:, [0, 2], 3]
    out = [xz[:1]]
    for a, b in itertools.pairwise(xz):
        n = int(np.linalg.norm(b - a) // step)
        if n:
            t = (np.arange(1, n + 1) / (n + 1))[:, None]
            out.append(a + t * (b - a))
        out.append(b[None])
    return np.concatenate(out)


def centreline_runs(line: Centreline) -> list[tuple[int, int]]:
    """Index ranges [a, b) of centreline samples that follow each other without a gap."""
    if len(line.arc) == 0:
        return []
    breaks = np.nonzero(np.diff(line.arc) > 2.5 * line.spacing)[0] + 1
    edges = np.concatenate([[0], breaks, [len(line.arc)]])
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b - a > 4]


# --------------------------------------------------------------------------- placement

CAR_COLOURS = np.array(
    [
        (1.12, 1.12, 1.12),
        (0.85, 0.88, 0.92),
        (0.13, 0.13, 0.14),
        (0.38, 0.39, 0.42),
        (0.14, 0.2, 0.42),
        (0.75, 0.1, 0.08),
        (0.16, 0.3, 0.2),
        (0.85, 0.78, 0.6),
        (0.5, 0.65, 0.85),
    ],
    np.float32,
)
CAR_WEIGHTS = np.array([0.22, 0.2, 0.16, 0.14, 0.08, 0.07, 0.04, 0.04, 0.05])


@dataclass
class _Context:
    rng: np.random.Generator
    line: Centreline
    ground: GroundField
    tiles: TileSet
    clearance: _Clearance
    occupancy: _Occupancy
    out: _Builder

    def frame_at(self, a: int, b: int, arc: float) -> tuple[Array, Array]:
        """Centreline point and unit tangent of run [a, b) at arc length ``arc``."""
        k = int(np.clip(np.searchsorted(self.line.arc[a:b], arc) + a, a, b - 1))
        return self.line.xz[k], self.line.tangent[k]

    def near_junction(self, a: int, b: int, arc: float, reach: float) -> bool:
        lo = int(np.searchsorted(self.line.arc[a:b], arc - reach)) + a
        hi = int(np.searchsorted(self.line.arc[a:b], arc + reach)) + a
        return bool(self.line.junction[lo : max(hi, lo + 1)].any())


def _side_normal(t: Array, side: int) -> Array:
    return side * np.array([t[1], -t[0]])


def _ground_span(ground: GroundField, poly: Array) -> tuple[float, float]:
    """(highest, lowest) ground y under a footprint: min and max of y (y points down)."""
    pts = np.concatenate([poly, poly.mean(0, keepdims=True)])
    y = ground.ground_y(pts[:, 0], pts[:, 1])
    return float(y.min()), float(y.max())


def _place_buildings(ctx: _Context, a: int, b: int, side: int) -> None:
    rng, tiles = ctx.rng, ctx.tiles
    arc = float(ctx.line.arc[a]) + rng.uniform(0.0, 6.0)
    end = float(ctx.line.arc[b - 1])
    while arc < end - 6.0:
        style = tiles.facades[rng.integers(len(tiles.facades))]
        bays = int(rng.integers(3, 10))
        depth = float(rng.uniform(8.0, 18.0))
        floors = int(rng.integers(1, 8))
        shop = rng.random() < 0.5
        gf_m = float(rng.uniform(3.6, 4.4)) if shop else 0.0
        height = min(max(gf_m, style.floor_m) + (floors - 1) * style.floor_m + rng.uniform(0.0, 0.8), 25.0)
        height = max(height, 4.0)
        setback = BUILDING_CLEARANCE_M + float(rng.uniform(0.2, 2.5))
        placed = False
        for shrink in (1.0, 0.6, 0.4):
            width = max(2, int(bays * shrink)) * style.bay_m
            dep = max(depth * shrink, 6.0)
            p, t = ctx.frame_at(a, b, arc + 0.5 * width)
            n = _side_normal(t, side)
            centre = p + n * (setback + 0.5 * dep)
            poly = _rect(centre, t, n, width, dep)
            if ctx.clearance.ok(poly, BUILDING_CLEARANCE_M) and ctx.occupancy.free(poly):
                _add_building(ctx, poly, centre, t, width, dep, height, style, gf_m, shop)
                arc += width
                placed = True
                break
        r = rng.random()
        gap = rng.uniform(1.0, 4.0) if r < 0.55 else rng.uniform(4.0, 12.0) if r < 0.88 else rng.uniform(12.0, 30.0)
        arc += gap if placed else 3.0


def _add_building(
    ctx: _Context,
    poly: Array,
    centre: Array,
    t: Array,
    width: float,
    depth: float,
    height: float,
    style: FacadeStyle,
    gf_m: float,
    shop: bool,
) -> None:
    rng, tiles = ctx.rng, ctx.tiles
    y_high, y_low = _ground_span(ctx.ground, poly)
    bottom = y_low + 0.3
    top = y_high - height
    su = TILE / (FACADE_BAYS * style.bay_m)
    sv = TILE / (FACADE_FLOORS * style.floor_m)
    roof = tiles.ids["roof"]
    fac = style.tex
    rs = TILE / ROOF_TILE_M
    oid = len(ctx.out.objects)
    tint = rng.uniform(0.82, 1.08) * rng.uniform(0.93, 1.07, 3)
    k = ctx.out.prim(
        kind=Kind.BOX,
        centre=(centre[0], 0.5 * (bottom + top), centre[1]),
        half=(0.5 * width, 0.5 * (bottom - top), 0.5 * depth),
        yaw=_yaw_of(t),
        material=Material.BUILDING,
        face_tex=(fac, fac, roof, roof, fac, fac),
        face_scale=((su, sv), (su, sv), (rs, rs), (rs, rs), (su, sv), (su, sv)),
        tint=tint,
        gf_tex=tiles.shopfronts[rng.integers(len(tiles.shopfronts))] if shop else -1,
        gf_m=gf_m,
        ground_line=bottom - y_high,
        object_id=oid,
    )
    ctx.out.objects.append(SceneObject("building", poly, (k,)))
    ctx.occupancy.add(poly)


def _place_cars(ctx: _Context, a: int, b: int, side: int) -> None:
    rng, _tiles = ctx.rng, ctx.tiles
    arc = float(ctx.line.arc[a]) + rng.uniform(0.0, 6.0)
    end = float(ctx.line.arc[b - 1])
    parked = rng.random() < 0.3
    while arc < end - 4.0:
        slot = float(rng.uniform(5.6, 7.2))
        parked = rng.random() < (0.65 if parked else 0.18)
        if parked and not ctx.near_junction(a, b, arc, 14.0):
            length, width = float(rng.uniform(3.8, 4.8)), float(rng.uniform(1.65, 1.85))
            p, t = ctx.frame_at(a, b, arc + 0.5 * slot)
            n = _side_normal(t, side)
            # outer side against the curb, the inner side ~3.6 m from the centreline
            lateral = ROAD_HALF_WIDTH_M - 0.05 - 0.5 * width - float(rng.uniform(0.0, 0.1))
            centre = p + n * lateral
            jitter = float(rng.normal(0.0, 0.03))
            heading = t if side > 0 else -t
            c, s = np.cos(jitter), np.sin(jitter)
            heading = np.array([c * heading[0] - s * heading[1], s * heading[0] + c * heading[1]])
            across = np.array([heading[1], -heading[0]])
            poly = _rect(centre, heading, across, length, width)
            if ctx.clearance.ok(poly, MIN_OBJECT_CLEARANCE_M) and ctx.occupancy.free(poly):
                _add_car(ctx, poly, centre, heading, length, width)
        arc += slot


def _add_car(ctx: _Context, poly: Array, centre: Array, heading: Array, length: float, width: float) -> None:
    rng, ids = ctx.rng, ctx.tiles.ids
    y_high, y_low = _ground_span(ctx.ground, poly)
    colour = CAR_COLOURS[rng.choice(len(CAR_COLOURS), p=CAR_WEIGHTS)] * rng.uniform(0.92, 1.05)
    yaw = _yaw_of(heading)
    oid = len(ctx.out.objects)
    bottom = y_low + 0.05
    top = y_high - CAR_BODY_TOP_M
    hb = 0.5 * (bottom - top)
    body = ctx.out.prim(
        kind=Kind.BOX,
        centre=(centre[0], 0.5 * (bottom + top), centre[1]),
        half=(0.5 * length, hb, 0.5 * width),
        yaw=yaw,
        material=Material.CAR,
        face_tex=(ids["car_back"], ids["car_front"], ids["paint"], ids["paint"], ids["car_side"], ids["car_side"]),
        face_scale=(
            (TILE / width, TILE / (2 * hb)),
            (TILE / width, TILE / (2 * hb)),
            (TILE / 2.0, TILE / 2.0),
            (TILE / 2.0, TILE / 2.0),
            (TILE / length, TILE / (2 * hb)),
            (TILE / length, TILE / (2 * hb)),
        ),
        tint=colour,
        object_id=oid,
    )
    cl = length * float(rng.uniform(0.46, 0.58))
    cw = width - 0.14
    ch = float(rng.uniform(0.42, 0.55))
    back = -0.06 * length
    cab_centre = centre + heading * back
    cabin = ctx.out.prim(
        kind=Kind.BOX,
        centre=(cab_centre[0], top - 0.5 * ch, cab_centre[1]),
        half=(0.5 * cl, 0.5 * ch, 0.5 * cw),
        yaw=yaw,
        material=Material.CAR,
        face_tex=(ids["cabin_end"], ids["cabin_end"], ids["paint"], ids["paint"], ids["cabin_side"], ids["cabin_side"]),
        face_scale=(
            (TILE / cw, TILE / ch),
            (TILE / cw, TILE / ch),
            (TILE / 2.0, TILE / 2.0),
            (TILE / 2.0, TILE / 2.0),
            (TILE / cl, TILE / ch),
            (TILE / cl, TILE / ch),
        ),
        tint=colour,
        object_id=oid,
    )
    ctx.out.objects.append(SceneObject("car", poly, (body, cabin)))
    ctx.occupancy.add(poly)


def _place_poles(ctx: _Context, a: int, b: int, side: int) -> None:
    rng, ids = ctx.rng, ctx.tiles.ids
    spacing = float(rng.uniform(28.0, 42.0))
    arc = float(ctx.line.arc[a]) + (0.5 * spacing if side > 0 else 0.0) + rng.uniform(0.0, 5.0)
    end = float(ctx.line.arc[b - 1])
    metal = ids["metal"]
    ms = TILE / METAL_TILE_M
    while arc < end:
        p, t = ctx.frame_at(a, b, arc)
        n = _side_normal(t, side)
        base = p + n * 6.1
        height = float(rng.uniform(7.0, 9.0))
        arm_len = 1.9
        arm_c = base - n * (0.5 * arm_len)
        head_c = base - n * arm_len
        poly = _hull(
            np.concatenate([_circle(base, 0.12, 8), _rect(arm_c, n, t, arm_len, 0.3), _rect(head_c, t, n, 0.7, 0.4)])
        )
        ok = ctx.clearance.ok(_circle(base, 0.12, 8), CURB_OUTER_M) and ctx.clearance.ok(poly, MIN_OBJECT_CLEARANCE_M)
        if ok and not ctx.near_junction(a, b, arc, 8.0) and ctx.occupancy.free(poly):
            y_ground = float(ctx.ground.ground_y(base[0], base[1]))
            oid = len(ctx.out.objects)
            common = {"material": Material.POLE, "object_id": oid, "tint": (1.0, 1.0, 1.0)}
            pole = ctx.out.prim(
                kind=Kind.CYLINDER,
                centre=(base[0], y_ground - 0.5 * height + 0.15, base[1]),
                half=(0.12, 0.5 * height + 0.15, 0.12),
                face_tex=(metal,) * 6,
                face_scale=((TILE / (2 * np.pi), ms),) * 6,  # u per radian: one tile around
                **common,
            )
            yaw = _yaw_of(t)
            arm = ctx.out.prim(
                kind=Kind.BOX,
                centre=(arm_c[0], y_ground - height + 0.2, arm_c[1]),
                half=(0.06, 0.06, 0.5 * arm_len),
                yaw=yaw,
                face_tex=(metal,) * 6,
                face_scale=((ms, ms),) * 6,
                **common,
            )
            head = ctx.out.prim(
                kind=Kind.BOX,
                centre=(head_c[0], y_ground - height + 0.3, head_c[1]),
                half=(0.35, 0.1, 0.2),
                yaw=yaw,
                face_tex=(metal, metal, metal, ids["paint"], metal, metal),
                face_scale=((ms, ms),) * 6,
                **common,
            )
            ctx.out.objects.append(SceneObject("pole", poly, (pole, arm, head)))
            ctx.occupancy.add(_circle(base, 0.3, 8))
        arc += spacing


def _add_tree(ctx: _Context, base: Array) -> bool:
    rng, ids = ctx.rng, ctx.tiles.ids
    rh = float(rng.uniform(1.6, 2.8))
    rv = float(rng.uniform(2.0, 3.4))
    trunk_h = float(rng.uniform(2.4, 3.6))
    trunk_r = float(rng.uniform(0.14, 0.24))
    crown = _circle(base, rh, 12)
    if not (
        ctx.clearance.ok(crown, MIN_OBJECT_CLEARANCE_M) and ctx.clearance.ok(_circle(base, trunk_r, 8), CURB_OUTER_M)
    ):
        return False
    if not ctx.occupancy.free(_circle(base, rh * 0.8, 12)):
        return False
    y_ground = float(ctx.ground.ground_y(base[0], base[1]))
    oid = len(ctx.out.objects)
    bs, fs = TILE / BARK_TILE_M, TILE / FOLIAGE_TILE_M
    trunk = ctx.out.prim(
        kind=Kind.CYLINDER,
        centre=(base[0], y_ground - 0.5 * (trunk_h + 0.5) + 0.2, base[1]),
        half=(trunk_r, 0.5 * (trunk_h + 0.5) + 0.2, trunk_r),
        material=Material.TREE,
        face_tex=(ids["bark"],) * 6,
        face_scale=((TILE / (2 * np.pi), bs),) * 6,
        tint=rng.uniform(0.85, 1.1, 3),
        object_id=oid,
    )
    # a whole number of tiles around the crown, so that the texture has no seam at the wrap
    around = max(1, round(2 * np.pi * rh / FOLIAGE_TILE_M))
    crown_prim = ctx.out.prim(
        kind=Kind.ELLIPSOID,
        centre=(base[0], y_ground - trunk_h - 0.8 * rv, base[1]),
        half=(rh, rv, rh * float(rng.uniform(0.85, 1.15))),
        material=Material.TREE,
        face_tex=(ids["foliage"],) * 6,
        face_scale=((TILE * around / (2 * np.pi), fs),) * 6,
        tint=rng.uniform(0.8, 1.15) * rng.uniform(0.9, 1.1, 3),
        object_id=oid,
    )
    ctx.out.objects.append(SceneObject("tree", crown, (trunk, crown_prim)))
    ctx.occupancy.add(_circle(base, 0.5, 8))
    return True


def _place_trees(ctx: _Context, a: int, b: int, side: int) -> None:
    rng = ctx.rng
    arc = float(ctx.line.arc[a]) + rng.uniform(0.0, 8.0)
    end = float(ctx.line.arc[b - 1])
    lined = rng.random() < 0.4
    while arc < end:
        step = float(rng.uniform(8.0, 15.0))
        lined = rng.random() < (0.85 if lined else 0.12)
        p, t = ctx.frame_at(a, b, arc)
        n = _side_normal(t, side)
        if lined and not ctx.near_junction(a, b, arc, 10.0):
            _add_tree(ctx, p + n * float(rng.uniform(7.3, 7.8)))
        if rng.random() < 0.35:  # yards and empty lots behind the sidewalk
            _add_tree(ctx, p + n * float(rng.uniform(10.5, 24.0)))
        arc += step


def place_objects(
    rng: np.random.Generator,
    line: Centreline,
    route_poses: Array,
    ground: GroundField,
    tiles: TileSet,
) -> tuple[Primitives, list[SceneObject]]:
    """Buildings, then cars, poles and trees along both sides of every centreline run."""
    ctx = _Context(
        rng=rng,
        line=line,
        ground=ground,
        tiles=tiles,
        # the extensions of the street beyond the route's ends are kept clear as well
        clearance=_Clearance(np.concatenate([dense_path(route_poses), line.xz[~line.driven]])),
        occupancy=_Occupancy(ground),
        out=_Builder(),
    )
    runs = centreline_runs(line)
    for place in (_place_buildings, _place_poles, _place_cars, _place_trees):
        for a, b in runs:
            for side in (-1, 1):
                place(ctx, a, b, side)
    return ctx.out.finish(), ctx.out.objects
