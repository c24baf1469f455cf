"""Conditions of a drive: the same world under other light, weather, season and traffic, and the
camera rig that drives it (another lane, another vehicle).

``atdn synth --condition NAME`` renders the world of ``--seed`` along the same route: buildings,
route and textures come from the world's own random streams, untouched. Whatever a condition
draws itself (which parked cars leave, the traffic, the snow drifts) comes from a stream of its
own, derived from the seed and the condition's name (:func:`condition_rng`), so the base world
is bit-identical whatever conditions exist.

    Condition      the knobs, a frozen dataclass; every default is the base world's own
    CONDITIONS     the named conditions (base, morning, evening, dusk, overcast, fog, rain,
                   autumn, winter, traffic)
    get_condition  a name -> its Condition (``dusk+traffic``: several at once), or a ConfigError
                   that lists the known names
    CameraRig      lane offset, yaw, pitch, mount height and horizontal field of view

Colours are linear RGB. Where a knob is None the world keeps its own value (its random sun,
sky and haze); the world applies the knobs in ``World.with_condition``, the renderer the
per-pixel ones (``effects``).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from models.data.kitti import Intrinsics
from models.data.synth.ground import CAMERA_HEIGHT_M
from models.errors import ConfigError
from models.views import mount_rotation

Array = np.ndarray
Colour = tuple[float, float, float]

_STREAM_CONDITION = 7  # beside the world's own streams (world._STREAM_*), never drawn by the base world
FOV_LIMITS_DEG = (20.0, 150.0)  # exclusive


class HasGround(Protocol):
    def ground_y(self, x: Array, z: Array) -> Array: ...


@dataclass(frozen=True)
class Condition:
    """What a condition changes; the defaults change nothing (the base world).

    Time of day: the sun's elevation and azimuth (turned from the world's own), its colour, the
    sky's ambient light and colours, the clouds, a warm glow on the horizon towards the sun.
    After dark: the camera car's headlights, lit street lights and windows (0 is off, 1 full).
    Weather: ``fog_distance_m`` replaces the renderer's haze distance (1/e, metres), ``contrast``
    scales the radiance about a fixed grey, ``wet`` darkens the street and makes it reflect the
    sky, ``rain_streaks`` is the number of streaks per frame at 416x128 (scaled with the area).
    Season: crowns take one of ``foliage_tints`` per tree (multiplying their own), the grass is
    multiplied by ``grass_tint``; ``bare_trees`` leaves only twigs; ``snow`` and ``fallen_leaves``
    (0-1) cover the verge, the sidewalk edges and, for snow, whatever faces up.
    Objects: ``traffic`` moves or removes parked cars and adds moving cars and pedestrians.
    """

    name: str = "base"
    sun_elevation_deg: float | None = None
    sun_azimuth_offset_deg: float = 0.0
    sun_colour: Colour | None = None
    ambient: Colour | None = None
    zenith: Colour | None = None
    horizon: Colour | None = None
    cloud_cover: float | None = None
    cloud_colour: Colour | None = None
    horizon_glow: Colour | None = None
    headlights: float = 0.0
    street_lights: float = 0.0
    lit_windows: float = 0.0
    fog_distance_m: float | None = None
    contrast: float = 1.0
    wet: float = 0.0
    rain_streaks: int = 0
    foliage_tints: tuple[Colour, ...] = ()
    grass_tint: Colour | None = None
    bare_trees: bool = False
    snow: float = 0.0
    fallen_leaves: float = 0.0
    traffic: bool = False

    @property
    def moves_sun(self) -> bool:
        return self.sun_elevation_deg is not None or self.sun_azimuth_offset_deg != 0.0

    @property
    def is_base(self) -> bool:
        """True when nothing but the name differs from the base world."""
        return _knobs(self) == _knobs(BASE)


def _knobs(c: Condition) -> tuple[object, ...]:
    return tuple(getattr(c, f) for f in c.__dataclass_fields__ if f != "name")


BASE = Condition()

_CONDITIONS = (
    BASE,
    Condition(
        "morning",
        sun_elevation_deg=14.0,
        sun_azimuth_offset_deg=90.0,
        sun_colour=(0.98, 0.82, 0.62),
        ambient=(0.34, 0.38, 0.50),
        zenith=(0.32, 0.50, 0.80),
        horizon=(0.90, 0.82, 0.74),
        cloud_colour=(0.97, 0.88, 0.80),
        horizon_glow=(0.22, 0.12, 0.04),
    ),
    Condition(
        "evening",
        sun_elevation_deg=8.0,
        sun_azimuth_offset_deg=-90.0,
        sun_colour=(1.0, 0.60, 0.32),
        ambient=(0.30, 0.27, 0.34),
        zenith=(0.20, 0.28, 0.52),
        horizon=(0.88, 0.58, 0.42),
        cloud_colour=(0.95, 0.62, 0.46),
        horizon_glow=(0.45, 0.20, 0.04),
    ),
    Condition(
        "dusk",
        sun_elevation_deg=1.0,
        sun_azimuth_offset_deg=-90.0,
        sun_colour=(0.0, 0.0, 0.0),
        ambient=(0.06, 0.065, 0.095),
        zenith=(0.04, 0.06, 0.15),
        horizon=(0.26, 0.19, 0.21),
        cloud_colour=(0.12, 0.11, 0.14),
        horizon_glow=(0.25, 0.10, 0.03),
        headlights=1.0,
        street_lights=1.0,
        lit_windows=0.2,
    ),
    Condition(
        "overcast",
        sun_elevation_deg=75.0,
        sun_colour=(0.10, 0.10, 0.10),
        ambient=(0.80, 0.81, 0.84),
        zenith=(0.64, 0.66, 0.69),
        horizon=(0.80, 0.81, 0.83),
        cloud_cover=0.85,
        cloud_colour=(0.72, 0.73, 0.75),
        contrast=0.9,
    ),
    Condition(
        "fog",
        sun_elevation_deg=60.0,
        sun_colour=(0.12, 0.12, 0.12),
        ambient=(0.74, 0.75, 0.78),
        zenith=(0.76, 0.77, 0.79),
        horizon=(0.77, 0.78, 0.80),
        cloud_cover=0.0,
        cloud_colour=(0.77, 0.78, 0.80),
        fog_distance_m=55.0,
    ),
    Condition(
        "rain",
        sun_elevation_deg=70.0,
        sun_colour=(0.05, 0.05, 0.05),
        ambient=(0.56, 0.58, 0.62),
        zenith=(0.40, 0.42, 0.45),
        horizon=(0.60, 0.62, 0.64),
        cloud_cover=0.9,
        cloud_colour=(0.50, 0.52, 0.55),
        fog_distance_m=150.0,
        contrast=0.85,
        wet=1.0,
        rain_streaks=160,
    ),
    Condition(
        "autumn",
        sun_elevation_deg=24.0,
        sun_colour=(0.86, 0.74, 0.58),
        foliage_tints=((2.6, 0.75, 0.4), (2.4, 0.42, 0.35), (2.6, 1.3, 0.5), (2.0, 0.65, 0.4)),
        grass_tint=(1.25, 0.92, 0.62),
        fallen_leaves=0.6,
    ),
    Condition(
        "winter",
        sun_elevation_deg=18.0,
        sun_colour=(0.95, 0.93, 0.88),
        ambient=(0.60, 0.64, 0.72),
        zenith=(0.46, 0.58, 0.78),
        horizon=(0.84, 0.86, 0.90),
        bare_trees=True,
        snow=1.0,
    ),
    Condition("traffic", traffic=True),
)
CONDITIONS: dict[str, Condition] = {c.name: c for c in _CONDITIONS}


def get_condition(name: str) -> Condition:
    """The named condition, or several joined by ``+`` (``rain+traffic``: where two set the same
    knob, the later one's value holds); a ConfigError naming the known ones for an unknown name."""
    parts = [p.strip() for p in name.split("+")]
    unknown = [p for p in parts if p not in CONDITIONS]
    if unknown:
        raise ConfigError(f"unknown condition {unknown[0]!r}; known: {', '.join(CONDITIONS)} (or several joined by +)")
    if len(parts) == 1:
        return CONDITIONS[parts[0]]
    knobs: dict[str, object] = {}
    for part in parts:
        c = CONDITIONS[part]
        knobs.update(
            {f: getattr(c, f) for f in c.__dataclass_fields__ if f != "name" and getattr(c, f) != getattr(BASE, f)}
        )
    return Condition(name="+".join(parts), **knobs)  # type: ignore[arg-type]


def condition_rng(seed: int, name: str, *keys: int) -> np.random.Generator:
    """The random stream of one condition of one world, apart from the world's own streams;
    ``keys`` pick sub-streams (the renderer's per-frame rain)."""
    entropy = [int(seed), _STREAM_CONDITION, zlib.crc32(name.encode()), *(int(k) for k in keys)]
    return np.random.default_rng(np.random.SeedSequence(entropy))


# --------------------------------------------------------------------------- the camera rig


@dataclass(frozen=True)
class CameraRig:
    """Where the camera rides on (and with) its car.

    ``lateral_offset_m`` moves the whole car sideways, to the right of its heading (horizontal,
    perpendicular to it), so it drives the same route in another lane; the camera keeps its
    height above the road there. The route drives the middle of a three-lane street (lane lines
    at 1.8 m each side); the moving traffic of ``traffic`` keeps to 2.6 m, and parked cars begin
    at 3.5 m, so that further out the camera grazes them. ``yaw_deg`` turns the camera right and
    ``pitch_deg`` tilts it up on the car: ``R_world_camera = R_world_car @ Ry(yaw) @ Rx(pitch)``
    in the camera axes (x right, y down, z forward). ``height_m`` is the camera's height above
    the road (the route's own 1.65 m by default). ``fov_deg`` is the horizontal field of view:
    ``fx = width / (2 tan(fov / 2))``, ``fy`` scaled alike (pixels keep their aspect), the
    principal point kept; None keeps the KITTI intrinsics.
    """

    lateral_offset_m: float = 0.0
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    height_m: float = CAMERA_HEIGHT_M
    fov_deg: float | None = None

    def __post_init__(self) -> None:
        for name in ("lateral_offset_m", "yaw_deg", "pitch_deg", "height_m"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{name} must be a finite number, got {getattr(self, name)}")
        if self.height_m <= 0.0:
            raise ConfigError(f"mount height must be above the road (positive), got {self.height_m} m")
        lo, hi = FOV_LIMITS_DEG
        if self.fov_deg is not None and not lo < self.fov_deg < hi:
            raise ConfigError(f"fov must lie between {lo:g} and {hi:g} degrees, got {self.fov_deg}")

    @property
    def is_default(self) -> bool:
        return self == CameraRig()

    def rotation(self) -> Array:
        """(3, 3) R_car_camera: yaw about the car's down axis, then pitch about the camera's x
        (``models.views.mount_rotation``, the turn a session declares)."""
        turned = mount_rotation(self.yaw_deg, self.pitch_deg)
        return np.eye(3) if turned is None else turned

    def camera_xz(self, car_poses: Array) -> Array:
        """(N, 2) world (x, z) of the camera on cars at ``car_poses`` (N, 4, 4): offset sideways."""
        fwd = car_poses[:, :3, 2]
        right = np.stack([fwd[:, 2], -fwd[:, 0]], 1)
        right /= np.maximum(np.linalg.norm(right, axis=1, keepdims=True), 1e-12)
        return car_poses[:, [0, 2], 3] + self.lateral_offset_m * right

    def apply(self, car_poses: Array, world: HasGround) -> Array:
        """The camera poses (N, 4, 4) of cars driving ``car_poses`` (the route's camera at 1.65 m).

        ``world`` has ``ground_y(x, z)`` (a World or GroundField): the offset camera rides as high
        above the road where it is as the route's camera did where that was, plus the change
        of mount height. The default rig returns ``car_poses`` itself.
        """
        if self.is_default:
            return car_poses
        ground_y = world.ground_y
        out = np.array(car_poses, dtype=np.float64)
        old = car_poses[:, :3, 3]
        xz = self.camera_xz(car_poses)
        rise = ground_y(xz[:, 0], xz[:, 1]) - ground_y(old[:, 0], old[:, 2]) if self.lateral_offset_m else 0.0
        out[:, 0, 3] = xz[:, 0]
        out[:, 2, 3] = xz[:, 1]
        out[:, 1, 3] = old[:, 1] + rise - (self.height_m - CAMERA_HEIGHT_M)  # y points down
        out[:, :3, :3] = car_poses[:, :3, :3] @ self.rotation()
        return out

    def intrinsics(self, base: Intrinsics) -> Intrinsics:
        """``base`` with the focal lengths of ``fov_deg`` (unchanged without one)."""
        if self.fov_deg is None:
            return base
        fx = base.width / (2.0 * math.tan(math.radians(self.fov_deg) / 2.0))
        return Intrinsics(
            fx=fx, fy=base.fy * fx / base.fx, cx=base.cx, cy=base.cy, width=base.width, height=base.height
        )
