"""Texture atlas: tileable 512x512 tiles, their mip pyramids, and anisotropic trilinear sampling.

Every tile of the world (photographic ground and facades, baked windows, car panels) lives in one
uint8 atlas together with all its mip levels, each level padded by wrapped texels. A sample is
then a few ``cv2.remap`` calls over the whole image, whatever the mix of tiles and levels.

Mip-mapping matters here: without it distant photo texture aliases and shimmers from frame to
frame, which ruins optical flow (measured with OpenCV DIS at 416x128 on KITTI-00 frames: median
endpoint error 0.46 px without mip-mapping, 0.30 px with it). Street scenes are seen at grazing
angles, so the footprint is an ellipse: the sampler takes ``taps`` samples along its major axis
at the level of the minor axis (the GPU anisotropic filter), with trilinear blending between
levels. The footprint comes from screen-space derivatives of the texture coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from models.errors import ShapeError

TILE = 512
PAD = 4  # wrapped texels around every level: room for the anisotropic taps
LEVELS = 10  # 512 ... 1

Array = np.ndarray


def _level_offsets() -> np.ndarray:
    sizes = [TILE >> lvl for lvl in range(LEVELS)]
    return np.concatenate([[0], np.cumsum([s + 2 * PAD for s in sizes])])[:LEVELS]


@dataclass(frozen=True)
class TextureAtlas:
    """All tiles and their mip levels in one (rows, cols, 4) uint8 image.

    Tile ``k`` occupies columns ``[k * (TILE + 2 PAD), ...)``; level ``l`` starts at row
    ``level_y[l]``. Texture coordinates are in texels of level 0 and wrap (tiles repeat).
    Channels are R, G, B and a tint mask: how much an object's tint colours that texel (1 on
    paint and walls, 0 on glass, lamps and tyres). Four channels also remap faster than three.
    """

    image: Array
    count: int
    level_y: Array  # (LEVELS,) float32, top row of each level
    mean_rgb: Array  # (count, 4) float32 in [0, 1], the 1x1 level (used when textures are off)

    @classmethod
    def from_tiles(cls, tiles: list[Array]) -> TextureAtlas:
        """``tiles``: (TILE, TILE, 4) uint8 RGB + tint mask images that tile seamlessly."""
        stride = TILE + 2 * PAD
        offsets = _level_offsets()
        height = int(offsets[-1] + (TILE >> (LEVELS - 1)) + 2 * PAD)
        atlas = np.zeros((height, stride * len(tiles), 4), np.uint8)
        means = np.zeros((len(tiles), 4), np.float32)
        for k, tile in enumerate(tiles):
            if tile.shape != (TILE, TILE, 4) or tile.dtype != np.uint8:
                raise ShapeError(f"texture tile {k}: expected ({TILE}, {TILE}, 4) uint8, got {tile.shape} {tile.dtype}")
            level = tile
            for lvl in range(LEVELS):
                size = TILE >> lvl
                if lvl:
                    level = cv2.resize(level, (size, size), interpolation=cv2.INTER_AREA)
                padded = cv2.copyMakeBorder(level, PAD, PAD, PAD, PAD, cv2.BORDER_WRAP)
                y0 = int(offsets[lvl])
                atlas[y0 : y0 + size + 2 * PAD, k * stride : k * stride + size + 2 * PAD] = padded
            means[k] = level.reshape(-1, 4).mean(0) / 255.0
        return cls(image=atlas, count=len(tiles), level_y=offsets.astype(np.float32), mean_rgb=means)

    def sample(
        self,
        tex: Array,
        u: Array,
        v: Array,
        du: tuple[Array, Array],
        dv: tuple[Array, Array],
        taps: int = 4,
    ) -> list[Array]:
        """Filtered planes [R, G, B, tint mask] in [0, 1], each of ``tex.shape``.

        ``tex`` (int) picks the tile, ``u``/``v`` are texel coordinates of level 0 (column, row),
        ``du = (du/dx, du/dy)`` and ``dv = (dv/dx, dv/dy)`` their screen-space derivatives in
        texels per pixel, which size the footprint. All inputs share one 2-D shape.
        """
        ux, uy = du
        vx, vy = dv
        lx = np.sqrt(ux * ux + vx * vx)
        ly = np.sqrt(uy * uy + vy * vy)
        along_x = lx >= ly
        major = np.maximum(lx, ly)
        minor = np.minimum(lx, ly)
        # A footprint wider than a few tiles is all one colour anyway; capping it keeps the taps sane.
        shrink = np.minimum(1.0, np.float32(4 * TILE) / np.maximum(major, 1e-6)).astype(np.float32)
        ax = along_x.astype(np.float32)
        au = (uy + ax * (ux - uy)) * shrink
        av = (vy + ax * (vx - vy)) * shrink
        major *= shrink
        lod = np.log2(np.maximum(np.maximum(major * np.float32(1.0 / taps), minor), np.float32(1.0)))
        np.minimum(lod, np.float32(LEVELS - 1.0001), out=lod)
        l0 = lod.astype(np.int32)
        frac = lod - l0.astype(np.float32)
        x_off = tex.astype(np.float32) * np.float32(TILE + 2 * PAD) + np.float32(PAD - 0.5)
        # Wrapped once at level 0, a coordinate stays inside [0, size) at every coarser level.
        # Per level only the major axis and the level's place in the atlas are left; the taps
        # add offsets that stay within PAD of the tile, because the level is chosen so that the
        # major axis spans at most ``taps`` texels of it.
        tile, inv_tile = np.float32(TILE), np.float32(1.0 / TILE)
        u0 = _wrap(u, tile, inv_tile)
        v0 = _wrap(v, tile, inv_tile)
        levels = []
        for k in (0, 1):
            lvl = l0 + k
            inv = np.ldexp(np.float32(1.0), -lvl)
            # row of the level inside the atlas, closed form of level_y: sum of the larger levels
            y_off = np.float32(2 * TILE) * (np.float32(1.0) - inv) + np.float32(2 * PAD) * lvl.astype(np.float32)
            levels.append((u0 * inv + x_off, v0 * inv + (y_off + np.float32(PAD - 0.5)), au * inv, av * inv))
        acc = [np.zeros((*tex.shape, 4), np.uint16), np.zeros((*tex.shape, 4), np.uint16)]
        count = [0, 0]
        for t, k in _tap_levels(taps):
            w = np.float32((t + 0.5) / taps - 0.5)
            cu, cv, ai, bi = levels[k]
            if taps > 1:
                acc[k] += _remap(self.image, cu + w * ai, cv + w * bi)
            else:
                acc[k] += _remap(self.image, cu, cv)
            count[k] += 1
        # planar from here on: numpy broadcasting over a trailing axis of 3 is several times
        # slower than three plain 2-D operations
        w0 = (np.float32(1.0) - frac) * np.float32(1.0 / (255.0 * count[0]))
        w1 = frac * np.float32(1.0 / (255.0 * count[1]))
        c0, c1 = cv2.split(acc[0]), cv2.split(acc[1])
        return [c0[c] * w0 + c1[c] * w1 for c in range(4)]


def _tap_levels(taps: int) -> list[tuple[int, int]]:
    """(tap, level) pairs: which of the two mip levels each anisotropic tap reads.

    With 3 or more taps, symmetric pairs of taps alternate between the finer and the coarser
    level (an odd middle tap reads the coarser one), so trilinear blending costs no extra
    samples and both levels stay centred on the footprint: the texture does not drift as the
    level changes. With 1 or 2 taps, every tap reads both levels.
    """
    if taps >= 3:
        return [(t, 1 if 2 * t == taps - 1 else min(t, taps - 1 - t) % 2) for t in range(taps)]
    return [(t, k) for t in range(taps) for k in (0, 1)]


def _wrap(x: Array, size: Array | np.floating, inv_size: Array | np.floating) -> Array:
    """x mod size, for positive sizes (np.mod is several times slower)."""
    return x - np.floor(x * inv_size) * size


def _remap(src: Array, mx: Array, my: Array) -> Array:
    """Bilinear ``cv2.remap`` for maps of any 2-D shape (cv2 limits map sides to < 32767)."""
    mx = np.ascontiguousarray(mx, dtype=np.float32)
    my = np.ascontiguousarray(my, dtype=np.float32)
    if mx.ndim == 2 and mx.shape[0] < 32767 and mx.shape[1] < 32767:
        return cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    flat_x, flat_y = mx.ravel(), my.ravel()
    n = flat_x.size
    width = 1024
    rows = max(1, -(-n // width))
    px = np.zeros(rows * width, np.float32)
    py = np.zeros(rows * width, np.float32)
    px[:n], py[:n] = flat_x, flat_y
    out = cv2.remap(
        src, px.reshape(rows, width), py.reshape(rows, width), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    out = out.reshape(rows * width, *src.shape[2:])[:n]
    return out.reshape(*mx.shape, *src.shape[2:])


def remap_grid(grid: Array, col: Array, row: Array) -> Array:
    """Bilinear samples of a (rows, cols, C) float grid at fractional (col, row), edges clamped."""
    return _remap(grid, col, row)


def screen_derivatives(a: Array) -> tuple[Array, Array]:
    """(d/dx, d/dy) of an (H, W) per-pixel quantity, one-sided, taking the smaller difference.

    Of the forward and backward differences the one of smaller magnitude is kept, so a pixel on
    a silhouette takes its derivative from its own surface rather than across the edge.
    """
    fx = np.diff(a, axis=1)
    fy = np.diff(a, axis=0)
    dx = np.empty_like(a)
    dy = np.empty_like(a)
    # (masked numpy selects are slow; the blend by a 0/1 factor is not)
    if a.shape[1] > 2:
        back, fwd = fx[:, :-1], fx[:, 1:]
        dx[:, 1:-1] = back + (np.abs(fwd) < np.abs(back)) * (fwd - back)
    dx[:, 0], dx[:, -1] = fx[:, 0], fx[:, -1]
    if a.shape[0] > 2:
        back, fwd = fy[:-1], fy[1:]
        dy[1:-1] = back + (np.abs(fwd) < np.abs(back)) * (fwd - back)
    dy[0], dy[-1] = fy[0], fy[-1]
    return dx, dy
