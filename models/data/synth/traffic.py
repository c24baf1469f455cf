"""Objects that change between drives: parked cars moved or gone, cars driving both ways, pedestrians.

Parked cars are rearranged once per world (:func:`rearrange_parked`). Moving cars and
pedestrians are agents (:class:`Traffic`): each keeps to one lane, a polyline at a fixed
offset from a stretch of the centreline, at its lane's constant speed (so agents of one lane
never catch each other up); it enters at the lane's start at its entry time and leaves at the
end. Its position is a function of time alone, so neighbouring frames agree and any worker can
render any frame. Cars keep right in the lanes beside the camera's (the camera car drives the
middle lane); pedestrians walk the sidewalks between the street lights and the tree trunks. An
agent that would pass within reach of the camera at the time the camera is there is dropped,
so nothing drives through the camera car, whichever lane it drives (``camera_xz``).

The world's ground shadows are baked once; moving objects cast theirs per frame into a small
grid around the view (:meth:`Traffic.shadows`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from models.data.synth.ground import Centreline, GroundField
from models.data.synth.objects import (
    CAR_COLOURS,
    CAR_WEIGHTS,
    Kind,
    Primitives,
    SceneObject,
    centreline_runs,
    polygon_distance,
)
from models.data.synth.street import MIN_OBJECT_CLEARANCE_M, Material
from models.data.synth.textures import TILE
from models.data.synth.tiles import CAR_BODY_TOP_M

Array = np.ndarray

CAR_LANE_OFFSET_M = 2.6  # between the lane line (1.8 m) and the parked cars (inner side at 3.5 m or more)
WALK_OFFSETS_M = (6.43, 6.85)  # between the street-light poles (6.22 m) and the tree trunks (7.06 m or more)
_MIN_LANE_M = 40.0
_LANE_GAP_M = 1000.0  # between lanes on the shared distance axis
_CAR, _PED = 0, 1
_CLEARANCE_M = {_CAR: 1.9, _PED: 2.3}  # agent centre to camera
_SHADOW_CELLS, _SHADOW_RES_M = 256, 0.5

_JACKETS = np.array(
    [(0.12, 0.12, 0.14), (0.15, 0.2, 0.38), (0.55, 0.1, 0.1), (0.75, 0.72, 0.66), (0.2, 0.32, 0.22), (0.8, 0.62, 0.15)],
    np.float32,
)
_TROUSERS = np.array([(0.12, 0.16, 0.3), (0.1, 0.1, 0.11), (0.35, 0.34, 0.33), (0.55, 0.48, 0.36)], np.float32)
_SKIN = np.array([(0.86, 0.66, 0.54), (0.7, 0.5, 0.38), (0.45, 0.3, 0.22), (0.92, 0.74, 0.62)], np.float32)


@dataclass(frozen=True)
class Lanes:
    """Every lane laid end to end on one distance axis, ``_LANE_GAP_M`` apart, for one ``np.interp``."""

    dist: Array  # (M,) increasing
    x: Array  # (M,) lane points, world x
    z: Array
    tx: Array  # (M,) unit direction of travel
    tz: Array
    start: Array  # (L,) distance where each lane starts
    length: Array  # (L,) metres
    kind: Array  # (L,) _CAR or _PED
    speed: Array  # (L,) m/s

    def at(self, d: Array) -> tuple[Array, Array, Array, Array]:
        """Position (x, z) and unit heading (tx, tz) at distances ``d`` on the shared axis."""
        x, z = np.interp(d, self.dist, self.x), np.interp(d, self.dist, self.z)
        tx, tz = np.interp(d, self.dist, self.tx), np.interp(d, self.dist, self.tz)
        n = np.maximum(np.hypot(tx, tz), 1e-9)
        return x, z, tx / n, tz / n


def _lanes(rng: np.random.Generator, line: Centreline) -> Lanes:
    """Two car lanes and four sidewalk lanes along every driven run of the centreline."""
    layout = [(_CAR, CAR_LANE_OFFSET_M, 1), (_CAR, -CAR_LANE_OFFSET_M, -1)]
    for side in (1, -1):
        layout += [(_PED, side * WALK_OFFSETS_M[0], side), (_PED, side * WALK_OFFSETS_M[1], -side)]
    cols: list[list[Array]] = [[], [], [], [], []]
    start, length, kind, speed = [], [], [], []
    offset = 0.0
    for a, b in centreline_runs(line):
        if not line.driven[a:b].any() or line.arc[b - 1] - line.arc[a] < _MIN_LANE_M:
            continue
        xz, tan = line.xz[a:b:2], line.tangent[a:b:2]
        right = np.stack([tan[:, 1], -tan[:, 0]], 1)
        for k, lateral, direction in layout:
            pts = xz + lateral * right
            if direction < 0:
                pts = pts[::-1]
            d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            t = np.gradient(pts, axis=0)
            t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
            for col, values in zip(cols, (offset + d, pts[:, 0], pts[:, 1], t[:, 0], t[:, 1]), strict=True):
                col.append(values)
            start.append(offset)
            length.append(float(d[-1]))
            kind.append(k)
            speed.append(rng.uniform(7.0, 12.0) if k == _CAR else rng.uniform(1.1, 1.5))
            offset += float(d[-1]) + _LANE_GAP_M
    dist, x, z, tx, tz = (np.concatenate(c) if c else np.zeros(0) for c in cols)
    return Lanes(dist, x, z, tx, tz, np.array(start), np.array(length), np.array(kind, int), np.array(speed))


@dataclass(frozen=True)
class ShadowPatch:
    """Shadows of the moving objects of one frame on a small ground grid (cell ``res`` m)."""

    x0: float
    z0: float
    res: float
    sun: Array  # (n, n) float32, 1 in sunlight
    ao: Array  # (n, n) float32, contact darkening, 1 in the open


@dataclass(frozen=True)
class Traffic:
    """The moving agents of one world; ``primitives_at(t)`` places them at time ``t`` (seconds)."""

    lanes: Lanes
    lane: Array  # (A,) lane of each agent
    entry_s: Array  # (A,) when it enters its lane
    size: Array  # (A, 4) car: length, width, cabin length / length, cabin height; pedestrian: scale
    colour: Array  # (A, 3, 3) tints: car body (all three); pedestrian trousers, jacket, skin
    ground: GroundField
    ids: dict[str, int]

    @property
    def kind(self) -> Array:
        return self.lanes.kind[self.lane]

    def positions_at(
        self, time_s: float, near_xz: Array | None = None, reach_m: float = np.inf
    ) -> tuple[Array, Array, Array, Array, Array]:
        """(agents on the road at ``time_s``, their x, z, heading x, heading z); only those within
        ``reach_m`` of ``near_xz`` when it is given."""
        d = self.lanes.speed[self.lane] * (float(time_s) - self.entry_s)
        alive = np.flatnonzero((d >= 0.0) & (d <= self.lanes.length[self.lane]))
        x, z, tx, tz = self.lanes.at(self.lanes.start[self.lane[alive]] + d[alive])
        if near_xz is not None:
            keep = np.hypot(x - near_xz[0], z - near_xz[1]) < reach_m
            alive, x, z, tx, tz = alive[keep], x[keep], z[keep], tx[keep], tz[keep]
        return alive, x, z, tx, tz

    def primitives_at(self, time_s: float, near_xz: Array | None = None, reach_m: float = np.inf) -> Primitives:
        """The primitives of the agents on the road at ``time_s`` (within ``reach_m`` of ``near_xz``
        if given): cars (2 each), then pedestrians (3 each)."""
        alive, x, z, tx, tz = self.positions_at(time_s, near_xz, reach_m)
        car = self.kind[alive] == _CAR
        cars = _car_primitives(self, alive[car], x[car], z[car], tx[car], tz[car])
        peds = _pedestrian_primitives(self, alive[~car], x[~car], z[~car])
        return cars.concatenate(peds)

    def shadows(self, prims: Primitives, sun: Array, centre_xz: Array) -> ShadowPatch:
        """Cast shadows (along ``sun``) and contact darkening of ``prims`` on a grid around ``centre_xz``."""
        n, res = _SHADOW_CELLS, _SHADOW_RES_M
        x0, z0 = float(centre_xz[0]) - 0.5 * n * res, float(centre_xz[1]) - 0.5 * n * res
        shadow = np.zeros((n, n), np.uint8)
        contact = np.zeros((n, n), np.uint8)
        # what can cast onto the patch: a car's shadow is 10 m long with the sun 8 degrees up
        prims = prims.take(np.max(np.abs(prims.centre[:, [0, 2]] - centre_xz), axis=1) < 0.5 * n * res + 15.0)
        if len(prims):
            corners = prims.corners()  # boxes around cylinders and heads too: close enough at 0.5 m
            base_y = self.ground.ground_y(prims.centre[:, 0], prims.centre[:, 2])
            feet = corners[:, [2, 3, 7, 6]][..., [0, 2]]  # the bottom (+y) face, in order around it
            feet_grid = np.round((feet - [x0, z0]) / res * 8).astype(np.int32)
            if sun[1] < -0.05:  # a sun at the horizon casts no shadow worth drawing
                lam = (corners[..., 1] - base_y[:, None]) / sun[1]
                cast = corners[..., [0, 2]] - lam[..., None] * sun[[0, 2]]
                grid = np.round((cast - [x0, z0]) / res * 8).astype(np.int32)
                for k in range(len(prims)):
                    cv2.fillConvexPoly(shadow, cv2.convexHull(grid[k]), 255, lineType=cv2.LINE_AA, shift=3)
            for k in range(len(prims)):
                cv2.fillConvexPoly(contact, feet_grid[k], 255, lineType=cv2.LINE_AA, shift=3)
        sun_plane = 1.0 - cv2.GaussianBlur(shadow.astype(np.float32) / 255.0, (0, 0), 0.7)
        dist_m = cv2.distanceTransform((contact < 128).astype(np.uint8), cv2.DIST_L2, 5) * res
        ao = (1.0 - 0.45 * np.exp(-dist_m / 1.2)).astype(np.float32)
        for plane in (sun_plane, ao):  # sampling clamps to the edge: keep the edge clear
            plane[:2], plane[-2:], plane[:, :2], plane[:, -2:] = 1.0, 1.0, 1.0, 1.0
        return ShadowPatch(x0=x0, z0=z0, res=res, sun=sun_plane, ao=ao)


def build_traffic(
    rng: np.random.Generator,
    line: Centreline,
    ground: GroundField,
    ids: dict[str, int],
    camera_xz: Array,
    frame_dt_s: float,
) -> Traffic:
    """Agents entering every lane from before the drive starts until it ends (``len(camera_xz)``
    frames ``frame_dt_s`` apart), minus those that would meet the camera."""
    lanes = _lanes(rng, line)
    horizon = len(camera_xz) * frame_dt_s
    lane_of, entry = [], []
    for k in range(len(lanes.start)):
        gaps = (4.0, 14.0) if lanes.kind[k] == _CAR else (25.0, 90.0)
        t = -lanes.length[k] / lanes.speed[k] + rng.uniform(0.0, gaps[1])
        while t < horizon:
            lane_of.append(k)
            entry.append(t)
            t += rng.uniform(*gaps)
    lane, entry_s = np.array(lane_of, int), np.array(entry)
    keep = ~_meets_camera(lanes, lane, entry_s, camera_xz, frame_dt_s)
    lane, entry_s = lane[keep], entry_s[keep]
    n = len(lane)
    size = np.zeros((n, 4))
    colour = np.zeros((n, 3, 3), np.float32)
    for i in range(n):  # one agent at a time, so that an agent's look does not depend on the others
        if lanes.kind[lane[i]] == _CAR:
            size[i] = rng.uniform(3.9, 4.7), rng.uniform(1.68, 1.82), rng.uniform(0.46, 0.58), rng.uniform(0.42, 0.55)
            colour[i] = CAR_COLOURS[rng.choice(len(CAR_COLOURS), p=CAR_WEIGHTS)] * rng.uniform(0.92, 1.05)
        else:
            size[i, 0] = rng.uniform(0.9, 1.08)
            colour[i] = (
                _TROUSERS[rng.integers(len(_TROUSERS))],
                _JACKETS[rng.integers(len(_JACKETS))] * rng.uniform(0.85, 1.15),
                _SKIN[rng.integers(len(_SKIN))],
            )
    return Traffic(lanes=lanes, lane=lane, entry_s=entry_s, size=size, colour=colour, ground=ground, ids=dict(ids))


def _meets_camera(lanes: Lanes, lane: Array, entry_s: Array, camera_xz: Array, frame_dt_s: float) -> Array:
    """Per agent: would it be within its clearance of the camera at some frame?"""
    out = np.zeros(len(lane), bool)
    if len(lane) == 0 or len(camera_xz) == 0:
        return out
    tree = cKDTree(camera_xz)
    times = np.arange(len(camera_xz)) * frame_dt_s
    for k in range(len(lanes.start)):
        sel = np.flatnonzero(lane == k)
        on = (lanes.dist >= lanes.start[k]) & (lanes.dist <= lanes.start[k] + lanes.length[k])
        pts = np.stack([lanes.x[on], lanes.z[on]], 1)
        reach = _CLEARANCE_M[int(lanes.kind[k])]
        hits = tree.query_ball_point(pts, reach)
        j = np.repeat(np.arange(len(pts)), [len(h) for h in hits])
        if len(sel) == 0 or len(j) == 0:
            continue
        frame = np.concatenate([np.asarray(h, int) for h in hits])
        d_sample = lanes.dist[on][j] - lanes.start[k]
        for chunk in np.array_split(sel, max(1, len(sel) * len(j) // 2_000_000 + 1)):
            d_agent = lanes.speed[k] * (times[frame][None, :] - entry_s[chunk][:, None])
            out[chunk] = (np.abs(d_agent - d_sample[None, :]) < reach).any(1)
    return out


def _boxes(
    kind: int, material: int, centre: Array, half: Array, yaw: Array, tex: Array, scale: Array, tint: Array
) -> Primitives:
    n = len(centre)
    return Primitives(
        kind=np.full(n, kind, np.int8),
        centre=centre,
        half=half,
        yaw=yaw,
        material=np.full(n, material, np.uint8),
        face_tex=np.asarray(tex, np.int32).reshape(n, 6),
        face_scale=np.asarray(scale, np.float32).reshape(n, 6, 2),
        tint=np.asarray(tint, np.float32).reshape(n, 3),
        ground_floor_tex=np.full(n, -1, np.int32),
        ground_floor_m=np.zeros(n, np.float32),
        ground_line_m=np.zeros(n, np.float32),
        object_id=np.full(n, -1, np.int32),
    )


def _car_primitives(traffic: Traffic, i: Array, x: Array, z: Array, tx: Array, tz: Array) -> Primitives:
    """Body and cabin of each car, as ``objects._add_car`` builds a parked one."""
    ids = traffic.ids
    length, width, cab_frac, ch = (traffic.size[i, c] for c in range(4))
    rx, rz = tz, -tx  # right of the heading
    corners_x = (
        x[:, None]
        + 0.5 * (length[:, None] * tx[:, None] * [1, 1, -1, -1, 0])
        + 0.5 * (width[:, None] * rx[:, None] * [1, -1, 1, -1, 0])
    )
    corners_z = (
        z[:, None]
        + 0.5 * (length[:, None] * tz[:, None] * [1, 1, -1, -1, 0])
        + 0.5 * (width[:, None] * rz[:, None] * [1, -1, 1, -1, 0])
    )
    gy = traffic.ground.ground_y(corners_x, corners_z)
    bottom, top = gy.max(1) + 0.05, gy.min(1) - CAR_BODY_TOP_M
    hb = 0.5 * (bottom - top)
    yaw = np.arctan2(-tz, tx)
    n = len(i)
    one = np.ones(n)
    body = _boxes(
        Kind.BOX,
        Material.CAR,
        np.stack([x, 0.5 * (bottom + top), z], 1),
        np.stack([0.5 * length, hb, 0.5 * width], 1),
        yaw,
        np.tile([ids["car_back"], ids["car_front"], ids["paint"], ids["paint"], ids["car_side"], ids["car_side"]], n),
        np.stack(
            [TILE / width, TILE / (2 * hb)] * 2 + [TILE / 2.0 * one] * 4 + [TILE / length, TILE / (2 * hb)] * 2, 1
        ),
        traffic.colour[i, 0],
    )
    cl, cw = length * cab_frac, width - 0.14
    back = -0.06 * length
    cabin = _boxes(
        Kind.BOX,
        Material.CAR,
        np.stack([x + back * tx, top - 0.5 * ch, z + back * tz], 1),
        np.stack([0.5 * cl, 0.5 * ch, 0.5 * cw], 1),
        yaw,
        np.tile(
            [ids["cabin_end"], ids["cabin_end"], ids["paint"], ids["paint"], ids["cabin_side"], ids["cabin_side"]], n
        ),
        np.stack([TILE / cw, TILE / ch] * 2 + [TILE / 2.0 * one] * 4 + [TILE / cl, TILE / ch] * 2, 1),
        traffic.colour[i, 0],
    )
    return body.concatenate(cabin)


def _pedestrian_primitives(traffic: Traffic, i: Array, x: Array, z: Array) -> Primitives:
    """Legs and torso (vertical cylinders) and head (an ellipsoid) of each pedestrian."""
    n = len(i)
    s = traffic.size[i, 0]
    gy = traffic.ground.ground_y(x, z)
    hip, shoulder = 0.86 * s, 1.48 * s
    paint = np.full(n * 6, traffic.ids["paint"])
    scale = np.tile([TILE / (2 * np.pi), TILE / 2.0], n * 6)  # u per radian, v per metre
    zero = np.zeros(n)
    tint = traffic.colour[i] / 0.8  # the paint tile is 0.8 grey
    parts = []
    for kind, bottom, top, radius, k in (
        (Kind.CYLINDER, gy + 0.05, gy - hip, 0.13 * s, 0),
        (Kind.CYLINDER, gy - hip, gy - shoulder, 0.2 * s, 1),
        (Kind.ELLIPSOID, gy - shoulder - 0.01, gy - shoulder - 0.25 * s, 0.1 * s, 2),
    ):
        centre = np.stack([x, 0.5 * (bottom + top), z], 1)
        half = np.stack([radius, 0.5 * (bottom - top), radius], 1)
        parts.append(_boxes(kind, Material.PERSON, centre, half, zero, paint, scale, tint[:, k]))
    return parts[0].concatenate(parts[1]).concatenate(parts[2])


def rearrange_parked(
    rng: np.random.Generator, prims: Primitives, objects: list[SceneObject], ground: GroundField, camera_xz: Array
) -> tuple[Primitives, list[SceneObject]]:
    """Another day's parking: each parked car is gone (35 %), moved along the curb by 0.8-3 m
    (35 %, where it fits) or where it was. Returns new primitives and objects (others kept in order)."""
    cars = [i for i, o in enumerate(objects) if o.kind == "car"]
    draw = rng.random(len(cars))
    shift = rng.choice([-1.0, 1.0], len(cars)) * rng.uniform(0.8, 3.0, len(cars))
    centre = {i: objects[i].footprint.mean(0) for i in cars}
    length = {i: 2.0 * prims.half[objects[i].primitives[0], 0] for i in cars}
    tree = cKDTree(camera_xz)
    gone: set[int] = set()
    moved: dict[int, Array] = {}
    for n, i in enumerate(cars):
        if draw[n] < 0.35:
            gone.add(i)
            continue
        if draw[n] >= 0.7:
            continue
        yaw = prims.yaw[objects[i].primitives[0]]
        step = shift[n] * np.array([np.cos(yaw), -np.sin(yaw)])  # the box's local x in world (x, z)
        new_centre = centre[i] + step
        others = (j for j in cars if j != i and j not in gone)
        fits = all(np.linalg.norm(new_centre - centre[j]) >= 0.5 * (length[i] + length[j]) + 0.4 for j in others)
        poly = objects[i].footprint + step
        near = tree.query_ball_point(new_centre, length[i] + MIN_OBJECT_CLEARANCE_M)
        if near:
            fits = fits and polygon_distance(poly, camera_xz[near]).min() >= MIN_OBJECT_CLEARANCE_M
        if fits:
            moved[i] = step
            centre[i] = new_centre
    new_centre_arr = prims.centre.copy()
    new_objects: list[SceneObject] = []
    keep = np.ones(len(prims), bool)
    for i in gone:
        keep[list(objects[i].primitives)] = False
    new_index = np.cumsum(keep) - 1
    object_index = np.full(len(objects) + 1, -1, np.int32)
    for i, obj in enumerate(objects):
        if i in gone:
            continue
        poly = obj.footprint
        if i in moved:
            poly = poly + moved[i]
            pts = np.concatenate([poly, poly.mean(0, keepdims=True)])
            old = np.concatenate([obj.footprint, obj.footprint.mean(0, keepdims=True)])
            rise = ground.ground_y(pts[:, 0], pts[:, 1]).max() - ground.ground_y(old[:, 0], old[:, 1]).max()
            for k in obj.primitives:
                new_centre_arr[k] += [moved[i][0], rise, moved[i][1]]
        object_index[i] = len(new_objects)
        new_objects.append(SceneObject(obj.kind, poly, tuple(int(new_index[k]) for k in obj.primitives)))
    out = Primitives(**{**prims.__dict__, "centre": new_centre_arr}).take(keep)
    out.object_id = object_index[out.object_id]
    return out, new_objects
