"""The texture tiles of one world: scikit-image photographs, tinted, and baked facade panels.

scikit-image bundles real photographs that load offline (``brick``, ``grass``, ``gravel``, all
512x512 grey, and colour ones). They are made tileable, tinted per world, and combined with
drawn structure (window grids, paving joints, car panels) into 512x512 RGB tiles.

Every tile is periodic: a texture coordinate that wraps lands on a seamless copy.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from models.data.synth.textures import TILE

Array = np.ndarray

# Physical size of one repeat of the ground tiles, metres.
ASPHALT_TILE_M = 5.12
PAVING_TILE_M = 5.12
GRASS_TILE_M = 4.0
ROOF_TILE_M = 6.0
BARK_TILE_M = 1.2
FOLIAGE_TILE_M = 3.0
METAL_TILE_M = 2.0

# Facade tiles hold FACADE_BAYS x FACADE_FLOORS window bays.
FACADE_BAYS = 4
FACADE_FLOORS = 4


@dataclass(frozen=True)
class FacadeStyle:
    """One upper-floor facade tile and the bay/floor size it was drawn for (metres)."""

    tex: int
    bay_m: float
    floor_m: float


@dataclass
class TileSet:
    """The tiles of a world and the ids that the scene refers to."""

    tiles: list[Array] = field(default_factory=list)
    ids: dict[str, int] = field(default_factory=dict)
    facades: list[FacadeStyle] = field(default_factory=list)
    shopfronts: list[int] = field(default_factory=list)

    def add(self, name: str, tile: Array | tuple[Array, Array]) -> int:
        """Add an RGB tile, or an (RGB, tint mask) pair; without a mask the whole tile takes tint."""
        rgb, mask = tile if isinstance(tile, tuple) else (tile, np.ones((TILE, TILE), np.float32))
        self.tiles.append(_to_uint8(np.concatenate([np.asarray(rgb, np.float32), mask[..., None]], axis=2)))
        self.ids[name] = len(self.tiles) - 1
        return self.ids[name]


Tinted = tuple[Array, Array]  # (RGB tile, tint mask): the mask is 1 where an object's colour applies


def _to_uint8(img: Array) -> Array:
    return np.clip(np.asarray(img, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def make_tileable(img: Array, band: int = 64) -> Array:
    """Make a photo periodic: cross-fade each border band with the half-rolled copy.

    The rolled copy is continuous across the wrap; the original is used in the middle, where the
    copy has its seam. The blend lowers contrast, so it is restored from the blend weights.
    """
    out = np.asarray(img, np.float32)
    for axis in (0, 1):
        n = out.shape[axis]
        idx = np.arange(n, dtype=np.float32)
        a = np.clip(np.minimum(idx, n - 1 - idx) / band, 0.0, 1.0)
        shape = [1] * out.ndim
        shape[axis] = n
        a = a.reshape(shape)
        rolled = np.roll(out, n // 2, axis=axis)
        mean = out.mean()
        blend = a * out + (1.0 - a) * rolled
        out = mean + (blend - mean) / np.sqrt(a * a + (1.0 - a) ** 2)
    return out


def periodic_noise(rng: np.random.Generator, sigma_px: float, size: int = TILE) -> Array:
    """Smooth, periodic, zero-mean unit-variance noise (Gaussian-filtered white noise via FFT)."""
    from scipy import fft

    white = rng.standard_normal((size, size), dtype=np.float32)
    fy = np.fft.fftfreq(size).astype(np.float32)
    fx = np.fft.rfftfreq(size).astype(np.float32)
    g = np.exp(np.float32(-2.0 * (np.pi * sigma_px) ** 2) * (fy[:, None] ** 2 + fx[None, :] ** 2))
    out = fft.irfft2(fft.rfft2(white) * g, s=(size, size))
    return ((out - out.mean()) / (out.std() + 1e-9)).astype(np.float32)


def _normalise(img: Array) -> Array:
    img = np.asarray(img, np.float32)
    return (img - img.mean()) / (img.std() + 1e-6)


@functools.lru_cache(maxsize=1)
def _photos() -> dict[str, Array]:
    """The bundled photographs as float32: grey ones tileable and normalised, colour ones in [0, 1]."""
    from skimage import data

    out: dict[str, Array] = {}
    out["brick"] = _normalise(make_tileable(np.rot90(data.brick()).astype(np.float32)))
    out["grass"] = _normalise(make_tileable(data.grass().astype(np.float32)))
    out["gravel"] = _normalise(make_tileable(data.gravel().astype(np.float32)))
    for name in ("coffee", "chelsea", "astronaut", "rocket"):
        out[name] = getattr(data, name)().astype(np.float32) / 255.0
    return out


def _tiled(img: Array, k: int) -> Array:
    """The periodic tile repeated k x k and shrunk back to TILE: k times finer, still periodic."""
    big = np.tile(img, (k, k) + (1,) * (img.ndim - 2))
    return cv2.resize(big, (TILE, TILE), interpolation=cv2.INTER_AREA)


def _rgb(lum: Array, colour: tuple[float, float, float] | Array) -> Array:
    return lum[..., None] * np.asarray(colour, np.float32)[None, None, :]


# --------------------------------------------------------------------------- ground and nature


def asphalt(rng: np.random.Generator) -> Array:
    g = _photos()["gravel"]
    lum = 0.31 + 0.03 * g + 0.05 * _tiled(g, 4) + 0.025 * periodic_noise(rng, 50)
    tar = np.clip(periodic_noise(rng, 12) - 1.6, 0, None)  # a few dark patches
    lum -= 0.06 * tar
    return _rgb(lum, (1.0, 1.0, 1.04))


def paving(rng: np.random.Generator) -> Array:
    g = _photos()["gravel"]
    slabs = 8
    px = TILE // slabs
    shade = rng.uniform(0.5, 0.62, (slabs, slabs)).astype(np.float32)
    lum = np.kron(shade, np.ones((px, px), np.float32))
    lum = lum + 0.035 * _tiled(g, 4) + 0.015 * periodic_noise(rng, 30)
    joint = np.zeros(TILE, bool)
    for k in range(slabs):
        joint[k * px : k * px + 3] = True
    lum[joint, :] *= 0.62
    lum[:, joint] *= 0.62
    return _rgb(lum, (1.0, 0.98, 0.94))


def grass(rng: np.random.Generator) -> Array:
    g = _photos()["grass"]
    t = np.clip(0.5 + 0.22 * g, 0, 1)[..., None]
    dark = np.array([0.12, 0.22, 0.06], np.float32)
    light = np.array([0.42, 0.55, 0.22], np.float32)
    col = dark + (light - dark) * t
    dry = np.clip(0.5 + 0.5 * periodic_noise(rng, 40), 0, 1)[..., None] * 0.35
    return col * (1 - dry) + dry * np.array([0.48, 0.44, 0.26], np.float32) * (0.7 + 0.6 * t)


def roof(rng: np.random.Generator) -> Array:
    g = _photos()["gravel"]
    lum = 0.26 + 0.03 * _tiled(g, 2) + 0.02 * periodic_noise(rng, 40)
    return _rgb(lum, (1.0, 0.96, 0.92))


def bark(rng: np.random.Generator) -> Array:
    g = _photos()["gravel"]
    streak = cv2.resize(g, (TILE // 8, TILE), interpolation=cv2.INTER_AREA)
    streak = np.tile(streak, (1, 8))
    lum = 0.30 + 0.08 * streak + 0.03 * periodic_noise(rng, 20)
    return _rgb(lum, (1.0, 0.78, 0.58))


def foliage(rng: np.random.Generator) -> Array:
    g = cv2.GaussianBlur(_photos()["grass"], (0, 0), 1.2)
    t = np.clip(0.5 + 0.28 * g + 0.12 * periodic_noise(rng, 18), 0, 1)[..., None] ** 1.3
    dark = np.array([0.04, 0.10, 0.03], np.float32)
    light = np.array([0.30, 0.46, 0.13], np.float32)
    return dark + (light - dark) * t


def metal(rng: np.random.Generator) -> Array:
    lum = 0.42 + 0.02 * periodic_noise(rng, 3) + 0.02 * periodic_noise(rng, 30)
    return _rgb(lum, (1.0, 1.0, 1.02))


def paint(rng: np.random.Generator) -> Array:
    lum = 0.8 + 0.012 * periodic_noise(rng, 4) + 0.015 * periodic_noise(rng, 60)
    return _rgb(lum, (1.0, 1.0, 1.0))


# --------------------------------------------------------------------------- cars
# Car tiles are stretched over one face each (texture coordinates span the face exactly once):
# column = along the face, row 0 = top edge. The body box reaches the ground, so its lower rows
# hold the wheels and the dark gap under the car.

CAR_BODY_TOP_M = 0.95


def _rows_for_height(h0: float, h1: float, face_h: float) -> slice:
    """Rows of a face tile between heights h0 < h1 above the face bottom."""
    r0 = round((1.0 - h1 / face_h) * TILE)
    r1 = round((1.0 - h0 / face_h) * TILE)
    return slice(max(r0, 0), min(r1, TILE))


def car_side(rng: np.random.Generator, length_m: float = 4.3) -> Tinted:
    H = CAR_BODY_TOP_M
    img = np.full((TILE, TILE, 3), 0.8, np.float32)
    mask = np.ones((TILE, TILE), np.float32)
    img *= np.linspace(1.02, 0.86, TILE, dtype=np.float32)[:, None, None]
    img[_rows_for_height(0.0, 0.2, H)] = 0.06
    mask[_rows_for_height(0.0, 0.2, H)] = 0.0
    img[_rows_for_height(0.30, 0.33, H)] *= 0.7
    yy, xx = np.mgrid[0:TILE, 0:TILE].astype(np.float32)
    r = 0.31
    cy = (1.0 - r / H) * TILE
    for cu in (0.18, 0.81):
        cx = cu * TILE
        e = ((xx - cx) / (r / length_m * TILE)) ** 2 + ((yy - cy) / (r / H * TILE)) ** 2
        img[e < 1.25**2] = 0.1
        mask[e < 1.25**2] = 0.0
        img[e < 1.0] = 0.05
        img[e < 0.36] = 0.42
        img[e < 0.04] = 0.25
    for du in (0.37, 0.63):
        img[_rows_for_height(0.33, 0.93, H), int(du * TILE) : int(du * TILE) + 2] *= 0.45
    for du in (0.43, 0.69):
        img[_rows_for_height(0.72, 0.76, H), int(du * TILE) : int(du * TILE) + 12] *= 0.4
    return img, mask


def car_end(rng: np.random.Generator, rear: bool, width_m: float = 1.8) -> Tinted:
    H = CAR_BODY_TOP_M
    img = np.full((TILE, TILE, 3), 0.8, np.float32)
    mask = np.ones((TILE, TILE), np.float32)

    def put(rows: slice, cols: slice, colour: float | tuple[float, float, float] | Array) -> None:
        img[rows, cols] = colour
        mask[rows, cols] = 0.0

    every = slice(0, TILE)
    put(_rows_for_height(0.0, 0.18, H), every, 0.06)
    put(_rows_for_height(0.18, 0.32, H), every, 0.25)
    lamp = np.array([0.75, 0.08, 0.06] if rear else [0.95, 0.95, 0.88], np.float32)
    rows = _rows_for_height(0.62, 0.78, H)
    put(rows, slice(int(0.06 * TILE), int(0.26 * TILE)), lamp)
    put(rows, slice(int(0.74 * TILE), int(0.94 * TILE)), lamp)
    if not rear:
        put(_rows_for_height(0.42, 0.62, H), slice(int(0.33 * TILE), int(0.67 * TILE)), 0.12)
    put(_rows_for_height(0.34, 0.46, H), slice(int(0.40 * TILE), int(0.60 * TILE)), 0.92)
    put(_rows_for_height(0.36, 0.44, H), slice(int(0.42 * TILE), int(0.58 * TILE)), (0.2, 0.2, 0.3))
    return img, mask


def _glass(rows: int, cols: int) -> Array:
    grad = np.linspace(0.2, 0.06, rows, dtype=np.float32)[:, None, None]
    return np.broadcast_to(grad * np.array([0.85, 0.95, 1.1], np.float32), (rows, cols, 3)).copy()


def cabin_side(rng: np.random.Generator) -> Tinted:
    img = np.full((TILE, TILE, 3), 0.8, np.float32)
    mask = np.ones((TILE, TILE), np.float32)
    rows = slice(int(0.12 * TILE), int(0.9 * TILE))
    img[rows] = _glass(rows.stop - rows.start, TILE)
    mask[rows] = 0.0
    for a, b in ((0.0, 0.08), (0.47, 0.53), (0.93, 1.0)):
        img[:, int(a * TILE) : int(b * TILE)] = 0.8
        mask[:, int(a * TILE) : int(b * TILE)] = 1.0
    return img, mask


def cabin_end(rng: np.random.Generator) -> Tinted:
    img = np.full((TILE, TILE, 3), 0.8, np.float32)
    mask = np.ones((TILE, TILE), np.float32)
    rows, cols = slice(int(0.1 * TILE), int(0.92 * TILE)), slice(int(0.08 * TILE), int(0.92 * TILE))
    img[rows, cols] = _glass(rows.stop - rows.start, cols.stop - cols.start)
    mask[rows, cols] = 0.0
    return img, mask


# --------------------------------------------------------------------------- facades

_BRICK_COLOURS = [(0.58, 0.30, 0.22), (0.66, 0.52, 0.36), (0.48, 0.26, 0.20), (0.55, 0.50, 0.46), (0.70, 0.42, 0.30)]
_PLASTER_COLOURS = [
    (0.86, 0.82, 0.72),
    (0.80, 0.74, 0.62),
    (0.74, 0.74, 0.72),
    (0.88, 0.80, 0.60),
    (0.82, 0.64, 0.54),
    (0.66, 0.72, 0.76),
    (0.90, 0.88, 0.84),
    (0.62, 0.58, 0.52),
    (0.76, 0.80, 0.66),
]
_FRAME_COLOURS = [(0.92, 0.92, 0.9), (0.3, 0.22, 0.16), (0.22, 0.22, 0.24), (0.75, 0.72, 0.66)]


def _wall(rng: np.random.Generator, brick: bool) -> Array:
    if brick:
        colour = np.array(_BRICK_COLOURS[rng.integers(len(_BRICK_COLOURS))], np.float32)
        colour *= rng.uniform(0.9, 1.1, 3).astype(np.float32)
        lum = np.clip(0.85 + 0.22 * _tiled(_photos()["brick"], 3), 0.3, 1.3)
    else:
        colour = np.array(_PLASTER_COLOURS[rng.integers(len(_PLASTER_COLOURS))], np.float32)
        colour *= rng.uniform(0.95, 1.05, 3).astype(np.float32)
        g = cv2.GaussianBlur(_photos()["gravel"], (0, 0), 2.0)
        lum = 0.95 + 0.04 * _normalise(g) + 0.03 * periodic_noise(rng, 40)
    return _rgb(lum, colour)


def _window_glass(rng: np.random.Generator, rows: int, cols: int) -> Array:
    glass = _glass(rows, cols)
    kind = rng.random()
    if kind < 0.15:  # curtains or a lit room
        glass = glass * 0.4 + np.array(rng.uniform(0.35, 0.7, 3), np.float32) * 0.6
    elif kind < 0.3:  # blinds
        stripes = (np.arange(rows) // max(rows // 10, 2)) % 2 == 0
        glass[stripes] = glass[stripes] * 0.5 + 0.3
    glass *= rng.uniform(0.8, 1.25)
    return glass


def facade(rng: np.random.Generator, bay_m: float, floor_m: float) -> Tinted:
    """An upper-floor facade tile: FACADE_BAYS x FACADE_FLOORS bays, brick or plaster, with windows."""
    img = _wall(rng, brick=rng.random() < 0.4)
    mask = np.ones((TILE, TILE), np.float32)
    bay_px, floor_px = TILE // FACADE_BAYS, TILE // FACADE_FLOORS
    win_w = rng.uniform(0.38, 0.6) * bay_m
    sill = rng.uniform(0.75, 0.95)
    win_h = min(rng.uniform(0.42, 0.6) * floor_m, floor_m - sill - 0.35)
    frame_m = rng.uniform(0.06, 0.12)
    frame = np.array(_FRAME_COLOURS[rng.integers(len(_FRAME_COLOURS))], np.float32)
    mullion = win_w > 1.1
    px_u, px_v = bay_px / bay_m, floor_px / floor_m
    ww, wh, fu, fv = int(win_w * px_u), int(win_h * px_v), max(int(frame_m * px_u), 2), max(int(frame_m * px_v), 2)
    if rng.random() < 0.6:  # a cornice line at every floor
        band = max(int(0.18 * px_v), 2)
        for f in range(FACADE_FLOORS):
            img[f * floor_px + floor_px - band : (f + 1) * floor_px] *= 0.85
    for f in range(FACADE_FLOORS):
        top = f * floor_px + floor_px - int(sill * px_v) - wh
        for b in range(FACADE_BAYS):
            left = b * bay_px + (bay_px - ww) // 2
            img[top - fv : top + wh + fv, left - fu : left + ww + fu] = frame
            mask[top - fv : top + wh + 2 * fv + 2, left - 2 * fu : left + ww + 2 * fu] = 0.0
            img[top : top + wh, left : left + ww] = _window_glass(rng, wh, ww)
            if mullion:
                mid = left + ww // 2
                img[top : top + wh, mid - fu // 2 : mid + fu - fu // 2] = frame
            img[top + wh + fv : top + wh + 2 * fv + 2, left - 2 * fu : left + ww + 2 * fu] = frame * 0.9 + 0.05
    return img, mask


def shopfront(rng: np.random.Generator) -> Tinted:
    """A ground-floor tile: FACADE_BAYS shop windows (some with a poster behind the glass), doors, a sign band."""
    photos = _photos()
    img = _wall(rng, brick=rng.random() < 0.3) * rng.uniform(0.6, 0.9)
    mask = np.ones((TILE, TILE), np.float32)
    bay_px = TILE // FACADE_BAYS
    sign = np.array(rng.uniform(0.1, 0.8, 3), np.float32)
    img[int(0.06 * TILE) : int(0.2 * TILE)] = sign
    mask[int(0.06 * TILE) : int(0.2 * TILE)] = 0.0
    for b in range(FACADE_BAYS):
        # blocky "lettering" on the sign band
        for _ in range(rng.integers(2, 6)):
            x0 = b * bay_px + int(rng.uniform(0.05, 0.8) * bay_px)
            img[int(0.09 * TILE) : int(0.17 * TILE), x0 : x0 + int(rng.uniform(0.04, 0.12) * bay_px)] = 1.0 - sign
        left, right = b * bay_px + int(0.08 * bay_px), (b + 1) * bay_px - int(0.08 * bay_px)
        top, bottom = int(0.27 * TILE), int(0.86 * TILE)
        img[top - 4 : bottom + 4, left - 4 : right + 4] = 0.18
        mask[top - 4 : bottom + 4, left - 4 : right + 4] = 0.0
        glass = _glass(bottom - top, right - left) * 1.3
        if rng.random() < 0.55:
            # a random crop of one of the colour photographs, as a display behind the glass
            name = ("coffee", "chelsea", "astronaut", "rocket")[rng.integers(4)]
            src = photos[name]
            ch, cw = int(src.shape[0] * rng.uniform(0.4, 0.9)), int(src.shape[1] * rng.uniform(0.3, 0.6))
            y0, x0 = rng.integers(0, src.shape[0] - ch + 1), rng.integers(0, src.shape[1] - cw + 1)
            photo = cv2.resize(
                src[y0 : y0 + ch, x0 : x0 + cw], (right - left, bottom - top), interpolation=cv2.INTER_AREA
            )
            glass = 0.3 * glass + 0.55 * photo
        img[top:bottom, left:right] = glass
        if rng.random() < 0.35:  # a door
            d0 = left + int(rng.uniform(0.1, 0.6) * (right - left))
            img[top:TILE, d0 : d0 + int(0.28 * bay_px)] = (0.25, 0.18, 0.12)
            mask[top:TILE, d0 : d0 + int(0.28 * bay_px)] = 0.0
    img[int(0.95 * TILE) :] *= 0.7
    return img, mask


# --------------------------------------------------------------------------- the set


def build_tiles(rng: np.random.Generator, facade_styles: int = 12, shopfront_styles: int = 8) -> TileSet:
    """Every tile a world needs, drawn from ``rng`` (so a world seed fixes its look)."""
    ts = TileSet()
    ts.add("asphalt", asphalt(rng))
    ts.add("paving", paving(rng))
    ts.add("grass", grass(rng))
    ts.add("roof", roof(rng))
    ts.add("bark", bark(rng))
    ts.add("foliage", foliage(rng))
    ts.add("metal", metal(rng))
    ts.add("paint", paint(rng))
    ts.add("car_side", car_side(rng))
    ts.add("car_front", car_end(rng, rear=False))
    ts.add("car_back", car_end(rng, rear=True))
    ts.add("cabin_side", cabin_side(rng))
    ts.add("cabin_end", cabin_end(rng))
    for k in range(facade_styles):
        bay_m, floor_m = float(rng.uniform(2.6, 3.8)), float(rng.uniform(2.9, 3.5))
        tex = ts.add(f"facade{k}", facade(rng, bay_m, floor_m))
        ts.facades.append(FacadeStyle(tex=tex, bay_m=bay_m, floor_m=floor_m))
    for k in range(shopfront_styles):
        ts.shopfronts.append(ts.add(f"shopfront{k}", shopfront(rng)))
    return ts
