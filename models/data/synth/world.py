"""A synthetic street world built around a route: ground, street, objects, textures, sun and sky.

The world is defined in world coordinates (KITTI convention: the camera frame of pose 0, y
down), not per frame, so a revisited place looks the same on every pass, and a query rendered
at any pose (relocalization) sees the same scene. Everything is drawn from ``seed``: the same
seed and route give a bit-identical world.

A condition (``conditions.Condition``: another time of day, weather, season, traffic) is
applied to the built world by ``World.with_condition``: it changes the sky, the trees, the
parked cars and the baked ground shadows, and adds what only it has (moving traffic, the
street lights' light), drawing from a random stream of its own.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from models.data.kitti import KITTI_FRAME_S
from models.data.synth import effects
from models.data.synth.conditions import BASE, Condition, condition_rng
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
from models.data.synth.objects import Kind, Primitives, SceneObject, place_objects, shadow_points
from models.data.synth.street import ground_material
from models.data.synth.textures import TextureAtlas
from models.data.synth.tiles import build_tiles, periodic_noise
from models.data.synth.traffic import Traffic, build_traffic, rearrange_parked
from models.errors import ConfigError, ShapeError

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
    cloud_colour: Array = field(default_factory=lambda: np.array([0.93, 0.93, 0.95]))
    horizon_glow: Array | None = None  # (3,) added near the horizon towards the sun (sunrise, sunset)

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
    condition: Condition = BASE
    traffic: Traffic | None = None  # the condition's moving cars and pedestrians
    street_light: Array | None = None  # (rows, cols) float32 light of the street lights on the ground grid
    pattern: Array | None = None  # (256, 256) float32 periodic noise of the condition (snow, puddles, twigs)

    @classmethod
    def build(
        cls,
        route_poses: Array,
        seed: int,
        *,
        streets: Sequence[Array] = (),
        condition: Condition = BASE,
        camera_xz: Array | None = None,
    ) -> World:
        """The world around ``route_poses`` (N, 4, 4): the road follows the (deduplicated) path,
        the ground lies 1.65 m below every camera, objects keep clear of the route.

        ``streets``: optional centrelines (M, 2) in world (x, z) of streets the route does not
        drive (side streets of its junctions); they get road, sidewalks and buildings too, and
        buildings keep clear of them as of the route. ``condition``: see :meth:`with_condition`,
        where ``camera_xz`` is explained.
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
        ).with_condition(condition, camera_xz=camera_xz)

    def with_condition(self, condition: Condition, *, camera_xz: Array | None = None) -> World:
        """This world under ``condition``: itself for the base condition, else a new world.

        Its own draws (parked cars, traffic, tree colours, noise) come from
        ``condition_rng(seed, condition.name)``, in a fixed order. Moving traffic keeps clear of
        the camera at ``camera_xz`` (N, 2), one row per frame (default: the route's cameras);
        pass it when the camera drives another lane.
        """
        if condition.is_base:
            return self
        if not self.condition.is_base:
            raise ConfigError(f"with_condition: this world already has condition {self.condition.name!r}")
        rng = condition_rng(self.seed, condition.name)
        cams = self.route_poses[:, [0, 2], 3] if camera_xz is None else np.asarray(camera_xz, np.float64)
        if cams.ndim != 2 or cams.shape[1] != 2:
            raise ShapeError(f"with_condition: expected camera_xz (N, 2), got {cams.shape}")
        ground = dataclasses.replace(self.ground, street=self.ground.street.copy())
        prims, objects = self.primitives, self.objects
        if condition.traffic:
            prims, objects = rearrange_parked(rng, prims, objects, ground, cams)
        prims = _seasonal_trees(rng, prims, objects, condition, self.texture_ids)
        sky = _condition_sky(self.sky, condition)
        if condition.moves_sun or condition.traffic or condition.bare_trees:
            casts = None
            if condition.bare_trees:  # a bare crown's twigs cast no shadow worth baking
                casts = np.ones(len(prims), bool)
                casts[[o.primitives[1] for o in objects if o.kind == "tree"]] = False
            _shade_ground(ground, prims, objects, sky.sun, casts=casts)
        traffic = None
        if condition.traffic:
            traffic = build_traffic(rng, self.centreline, ground, self.texture_ids, cams, KITTI_FRAME_S)
        lights = effects.street_light_grid(ground, prims, objects) if condition.street_lights else None
        needs_noise = condition.snow or condition.fallen_leaves or condition.wet or condition.bare_trees
        return dataclasses.replace(
            self,
            ground=ground,
            primitives=prims,
            objects=objects,
            sky=sky,
            condition=condition,
            traffic=traffic,
            street_light=lights,
            pattern=periodic_noise(rng, 6.0, 256) if needs_noise else None,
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


def _condition_sky(sky: Sky, c: Condition) -> Sky:
    """The world's sky with the condition's sun and colours (its own where the condition has none)."""

    def pick(value: object, own: Array) -> Array:
        return own if value is None else np.asarray(value, np.float64)

    sun = sky.sun
    if c.moves_sun:
        az = np.arctan2(sun[0], sun[2]) + np.radians(c.sun_azimuth_offset_deg)
        el = np.arcsin(-sun[1]) if c.sun_elevation_deg is None else np.radians(c.sun_elevation_deg)
        sun = np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)])
    return dataclasses.replace(
        sky,
        sun=sun,
        sun_colour=pick(c.sun_colour, sky.sun_colour),
        ambient=pick(c.ambient, sky.ambient),
        zenith=pick(c.zenith, sky.zenith),
        horizon=pick(c.horizon, sky.horizon),
        cloud_cover=sky.cloud_cover if c.cloud_cover is None else float(c.cloud_cover),
        cloud_colour=pick(c.cloud_colour, sky.cloud_colour),
        horizon_glow=None if c.horizon_glow is None else np.asarray(c.horizon_glow, np.float64),
    )


def _seasonal_trees(
    rng: np.random.Generator, prims: Primitives, objects: list[SceneObject], c: Condition, ids: dict[str, int]
) -> Primitives:
    """Crowns in autumn colours (one of the condition's tints per tree), or bare (bark-coloured twigs)."""
    if not c.foliage_tints and not c.bare_trees:
        return prims
    crowns = np.array([o.primitives[1] for o in objects if o.kind == "tree"], int)
    tint, face_tex = prims.tint.copy(), prims.face_tex.copy()
    if c.foliage_tints:
        pick = rng.integers(len(c.foliage_tints), size=len(crowns))
        tint[crowns] *= np.asarray(c.foliage_tints, np.float32)[pick]
    if c.bare_trees:
        face_tex[crowns] = ids["bark"]
        tint[crowns] = np.array([1.25, 1.2, 1.15], np.float32) * rng.uniform(0.85, 1.1, (len(crowns), 1)).astype(
            np.float32
        )
    return dataclasses.replace(prims, tint=tint, face_tex=face_tex)


def _shade_ground(
    ground: GroundField,
    prims: Primitives,
    objects: list[SceneObject],
    sun: Array,
    casts: Array | None = None,
) -> None:
    """Rasterise cast shadows (projected along the sun) and contact darkening into the street grid;
    ``casts`` (P,) bool picks the primitives that cast shadows (default: all)."""
    rows, cols = ground.street.shape[:2]
    shadow = np.zeros((rows, cols), np.uint8)
    contact = np.zeros((rows, cols), np.uint8)
    sub = 8  # cv2 fixed-point shift of 3 bits
    corners = prims.corners() if len(prims) else np.zeros((0, 8, 3))
    for k in range(len(prims)):
        if casts is not None and not casts[k]:
            continue
        pts = corners[k] if prims.kind[k] == Kind.BOX else shadow_points(prims, k)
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
