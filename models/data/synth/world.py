"""A synthetic street world built around a route: ground, street, objects, textures, sun and sky.

The world is defined in world coordinates (KITTI convention: the camera frame of pose 0, y
down), not per frame, so a revisited place looks the same on every pass, and a query rendered
at any pose (relocalization) sees the same scene. Everything is drawn from ``seed``: the same
seed and route give a bit-identical world.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from models.data.synth.ground import (
    ST_AO,
    ST_ARC,
    ST_DIST,
    ST_JUNCTION,
    ST_SUN,
    Centreline,
    GroundField,
    build_ground,
    route_centreline,
)
from models.data.synth.objects import Kind, Primitives, SceneObject, place_objects
from models.data.synth.street import ground_material
from models.data.synth.textures import TextureAtlas
from models.data.synth.tiles import build_tiles, periodic_noise
from models.errors import ShapeError

Array = np.ndarray

# Independent random streams of one world seed, so that e.g. a new tile does not move buildings.
_STREAM_TILES, _STREAM_OBJECTS, _STREAM_SKY = 1, 2, 3


@dataclass(frozen=True)
class Sky:
    """Sun, sky gradient and faint clouds; all colours linear RGB in [0, 1]."""

    sun: Array  # (3,) unit vector towards the sun (world; y down, so sun[1] < 0)
    sun_colour: Array  # (3,)
    ambient: Array  # (3,)
    zenith: Array  # (3,)
    horizon: Array  # (3,)
    clouds: Array  # (256, 256) float32 periodic noise, unit variance
    cloud_cover: float

    @classmethod
    def random(cls, rng: np.random.Generator) -> Sky:
        az = rng.uniform(0.0, 2.0 * np.pi)
        el = np.radians(rng.uniform(25.0, 60.0))
        sun = np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)])
        overcast = rng.random() < 0.2
        if overcast:
            zenith = np.array([0.62, 0.66, 0.72]) * rng.uniform(0.9, 1.05)
            horizon = np.array([0.8, 0.82, 0.85]) * rng.uniform(0.92, 1.05)
            sun_colour = np.array([0.45, 0.45, 0.45])
            ambient = np.array([0.62, 0.63, 0.66])
        else:
            zenith = np.array([0.28, 0.48, 0.82]) * rng.uniform(0.85, 1.1, 3)
            horizon = np.array([0.76, 0.83, 0.9]) * rng.uniform(0.95, 1.05, 3)
            sun_colour = np.array([0.78, 0.74, 0.66]) * rng.uniform(0.9, 1.1)
            ambient = np.array([0.42, 0.45, 0.52]) * rng.uniform(0.9, 1.1)
        return cls(
            sun=sun,
            sun_colour=sun_colour,
            ambient=ambient,
            zenith=np.clip(zenith, 0, 1),
            horizon=np.clip(horizon, 0, 1),
            clouds=periodic_noise(rng, 10.0, 256),
            cloud_cover=float(rng.uniform(0.1, 0.6)),
        )


@dataclass(frozen=True)
class World:
    """Everything the renderer needs; build it with ``World.build(route_poses, seed)``."""

    seed: int
    route_poses: Array  # (N, 4, 4) T_world_camera
    centreline: Centreline
    ground: GroundField
    primitives: Primitives
    objects: list[SceneObject]
    atlas: TextureAtlas
    texture_ids: dict[str, int]
    sky: Sky

    @classmethod
    def build(cls, route_poses: Array, seed: int, *, streets: Sequence[Array] = ()) -> World:
        """The world around ``route_poses`` (N, 4, 4): the road follows the (deduplicated) path,
        the ground lies 1.65 m below every camera, objects keep clear of the route.

        ``streets``: optional centrelines (M, 2) in world (x, z) of streets the route does not
        drive (side streets of its junctions); they get road, sidewalks and buildings too, and
        buildings keep clear of them as of the route.
        """
        route_poses = np.asarray(route_poses, dtype=np.float64)
        if route_poses.ndim != 3 or route_poses.shape[1:] != (4, 4) or len(route_poses) == 0:
            raise ShapeError(f"World.build: expected route poses (N, 4, 4), got {route_poses.shape}")
        streams = [np.random.default_rng(np.random.SeedSequence([int(seed), k])) for k in range(4)]
        line = route_centreline(route_poses, streets=streets)
        ground = build_ground(route_poses, line)
        tiles = build_tiles(streams[_STREAM_TILES])
        prims, objects = place_objects(streams[_STREAM_OBJECTS], line, route_poses, ground, tiles)
        sky = Sky.random(streams[_STREAM_SKY])
        _shade_ground(ground, prims, objects, sky.sun)
        return cls(
            seed=int(seed),
            route_poses=route_poses,
            centreline=line,
            ground=ground,
            primitives=prims,
            objects=objects,
            atlas=TextureAtlas.from_tiles(tiles.tiles),
            texture_ids=dict(tiles.ids),
            sky=sky,
        )

    def ground_y(self, x: Array, z: Array) -> Array:
        """Ground height (world y, pointing down) at world (x, z); vectorised over any shape."""
        return self.ground.ground_y(x, z)

    def ground_normal(self, x: Array, z: Array) -> Array:
        """Unit upward ground normal (..., 3) at world (x, z)."""
        return self.ground.ground_normal(x, z)

    def ground_material(self, x: Array, z: Array) -> Array:
        """``Material`` ids (uint8) of the ground at world (x, z): road, marking, curb, sidewalk, grass."""
        st = self.ground.street_at(x, z)
        return ground_material(st[..., ST_DIST], st[..., ST_ARC], st[..., ST_JUNCTION])


def _shadow_points(prims: Primitives, k: int) -> Array:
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


def _shade_ground(ground: GroundField, prims: Primitives, objects: list[SceneObject], sun: Array) -> None:
    """Rasterise cast shadows (projected along the sun) and contact darkening into the street grid."""
    rows, cols = ground.street.shape[:2]
    shadow = np.zeros((rows, cols), np.uint8)
    contact = np.zeros((rows, cols), np.uint8)
    sub = 8  # cv2 fixed-point shift of 3 bits
    corners = prims.corners() if len(prims) else np.zeros((0, 8, 3))
    for k in range(len(prims)):
        pts = corners[k] if prims.kind[k] == Kind.BOX else _shadow_points(prims, k)
        base_y = float(ground.ground_y(prims.centre[k, 0], prims.centre[k, 2]))
        lam = (pts[:, 1] - base_y) / sun[1]
        xz = pts[:, [0, 2]] - lam[:, None] * sun[[0, 2]]
        g = ground.polygon_to_grid(xz)
        hull = cv2.convexHull(np.round(g * sub).astype(np.int32))
        cv2.fillConvexPoly(shadow, hull, 255, lineType=cv2.LINE_AA, shift=3)
    for obj in objects:
        if obj.kind in ("building", "car"):
            g = np.round(ground.polygon_to_grid(obj.footprint) * sub).astype(np.int32)
            cv2.fillConvexPoly(contact, g, 255, lineType=cv2.LINE_AA, shift=3)
    soft = cv2.GaussianBlur(shadow.astype(np.float32) / 255.0, (0, 0), 0.7)
    ground.street[..., ST_SUN] = 1.0 - soft
    dist_m = cv2.distanceTransform((contact < 128).astype(np.uint8), cv2.DIST_L2, 5) * ground.res
    ground.street[..., ST_AO] = 1.0 - 0.45 * np.exp(-dist_m / 1.2)
