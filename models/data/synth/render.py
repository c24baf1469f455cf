"""Vectorised CPU ray casting of a ``World`` from any camera pose.

One frame is rendered in passes over whole images (numpy, with ``cv2.remap`` for every grid
and texture lookup):

1. rays ``D = R @ ((u - cx) / fx, (v - cy) / fy, 1)``: with z = 1 in the camera frame, the ray
   parameter of a hit *is* its depth;
2. ground: Newton iterations on ``ground_y(o + t D) - (o + t D)_y``, started from the local
   ground plane 1.65 m below the camera; the few grazing rays that do not settle are bracketed
   by marching out along the ray and refined by regula falsi;
3. objects: culled to the view frustum and ``max_distance``, sorted front to back, and each one
   ray-intersected only inside its screen rectangle (slab test for oriented boxes, analytic for
   vertical cylinders and ellipsoids), with a z-buffer; a rectangle already covered by nearer
   depth is skipped;
4. shading, deferred to the visible hit of each pixel: texture coordinates, their screen-space
   derivatives, anisotropic trilinear texture sampling, box-filtered road paint, Lambert +
   ambient light with precomputed ground shadows, distance haze, and the sky.

A world under a condition (``World.with_condition``) adds to this: moving traffic placed at the
frame's time (``render(..., time_s=)``) with shadows of its own, bare crowns hit only on their
twigs, and in the shading the per-pixel effects of ``effects`` (snow, wet streets, headlights,
street lights, lit windows, rain, fog, lower contrast). The base world runs none of it.

Speed notes, measured on the 2-core target: numpy masked operations (``np.where``, boolean
indexing, ``np.copyto(where=)``, ``np.mod``) cost 10-20 times an arithmetic pass, and
broadcasting over a trailing axis of 3 about 4 times three 2-D passes. So masks are applied as
0/1 factors, "no hit" is a large finite depth, subsets go through index lists, and colour is
kept as separate planes until the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from models.data.kitti import Intrinsics
from models.data.synth import effects
from models.data.synth import street as st
from models.data.synth.conditions import CameraRig, condition_rng
from models.data.synth.ground import ST_AO, ST_ARC, ST_DIST, ST_JUNCTION, ST_SUN, bilinear
from models.data.synth.objects import Kind, Primitives
from models.data.synth.street import Material
from models.data.synth.textures import TILE, remap_grid, screen_derivatives
from models.data.synth.tiles import ASPHALT_TILE_M, GRASS_TILE_M, PAVING_TILE_M
from models.data.synth.traffic import ShadowPatch
from models.data.synth.world import World
from models.errors import ShapeError

Array = np.ndarray
_F = np.float32
_NEAR = 0.05
# 'no hit' depth inside the renderer: finite, so that masks can be arithmetic (inf * 0 is NaN)
_BIG = np.float32(1e30)
# rays climbing more steeply than this (y of the unit ray, -0.15 is 8.6 degrees up) meet no ground
_GROUND_UP_LIMIT = -0.15
# Newton steps of the ground intersection, three grid lookups each. Measured: secant steps (one
# lookup) leave about twice as many rays to the slow fallback and cost as much in the end.
_GROUND_NEWTON = 3
_MARCH_STEPS = 24  # geometric samples from 1 m to max_distance, then regula falsi in the bracket


@dataclass(frozen=True)
class RenderResult:
    """One rendered view.

    Shape: ``image`` (H, W, 3) uint8 RGB; ``depth`` (H, W) float32 metres along the camera z axis
    (inf for sky); ``material`` (H, W) uint8 ``Material`` ids; ``radiance`` (H, W, 3) float32,
    the image before quantisation (the photometric model works on it); ``moving`` (H, W) bool,
    the pixels of a condition's moving cars and pedestrians (the truth a moving-object test is
    measured against; all False in a world without traffic).
    """

    image: Array
    depth: Array
    material: Array
    radiance: Array
    moving: Array


def _smoothstep(e0: float, e1: float, x: Array) -> Array:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class _PrimTable:
    """float32 copies of the primitive arrays, laid out for per-pixel gathers (faces flattened)."""

    kind: Array
    centre: tuple[Array, Array, Array]
    half: tuple[Array, Array, Array]
    cos: Array
    sin: Array
    scale_u: Array  # (P * 6,)
    scale_v: Array
    face_tex: Array  # (P * 6,)
    ground_line: Array
    gf_m: Array
    gf_tex: Array
    material: Array
    tint: tuple[Array, Array, Array]

    @classmethod
    def of(cls, p: Primitives) -> _PrimTable:
        def f32(a: Array) -> Array:
            return np.ascontiguousarray(a, dtype=_F)

        return cls(
            kind=p.kind.copy(),
            centre=(f32(p.centre[:, 0]), f32(p.centre[:, 1]), f32(p.centre[:, 2])),
            half=(f32(p.half[:, 0]), f32(p.half[:, 1]), f32(p.half[:, 2])),
            cos=f32(np.cos(p.yaw)),
            sin=f32(np.sin(p.yaw)),
            scale_u=f32(p.face_scale[:, :, 0].ravel()),
            scale_v=f32(p.face_scale[:, :, 1].ravel()),
            face_tex=np.ascontiguousarray(p.face_tex.ravel(), dtype=np.int32),
            ground_line=f32(p.ground_line_m),
            gf_m=f32(p.ground_floor_m),
            gf_tex=np.ascontiguousarray(p.ground_floor_tex, dtype=np.int32),
            material=p.material.copy(),
            tint=(f32(p.tint[:, 0]), f32(p.tint[:, 1]), f32(p.tint[:, 2])),
        )


@dataclass(frozen=True)
class _Scene:
    """The primitives of one frame and what the renderer derives from them once."""

    prims: Primitives
    corners: Array  # (P, 8, 3)
    radius: Array  # (P,)
    cos_yaw: Array
    sin_yaw: Array
    table: _PrimTable

    @classmethod
    def of(cls, p: Primitives) -> _Scene:
        return cls(
            prims=p,
            corners=p.corners() if len(p) else np.zeros((0, 8, 3)),
            radius=np.linalg.norm(p.half, axis=1) if len(p) else np.zeros(0),
            cos_yaw=np.cos(p.yaw).astype(_F),
            sin_yaw=np.sin(p.yaw).astype(_F),
            table=_PrimTable.of(p),
        )


@dataclass(frozen=True)
class _Frame:
    """One view being rendered: the camera, the time, the scene at that time."""

    R: Array  # (3, 3) world from camera
    o: Array  # (3,) camera centre
    time_s: float
    scene: _Scene
    shadows: ShadowPatch | None  # of the moving objects


class Renderer:
    """Renders ``world`` through a pinhole camera with ``intrinsics`` (any pose, any size).

    ``max_distance`` (m): nothing is drawn beyond it; objects and ground fade fully into the haze
    before it, so nothing pops in. ``haze_distance`` (m): the 1/e distance of the haze.
    ``taps``: anisotropic texture taps per pixel. ``textures=False`` gives a flat-shaded render
    (every texture replaced by its mean colour), used to check that texture really is there.
    ``rig``: how the camera sits on its car; the car's headlights (a condition's) follow the car.
    A world's fog (``condition.fog_distance_m``) replaces ``haze_distance``.
    """

    def __init__(
        self,
        world: World,
        intrinsics: Intrinsics,
        *,
        max_distance: float = 300.0,
        haze_distance: float = 260.0,
        taps: int = 3,
        textures: bool = True,
        rig: CameraRig | None = None,
    ) -> None:
        self.world = world
        self.intr = intrinsics
        self.rig = CameraRig() if rig is None else rig
        cond = world.condition
        self.max_distance = float(max_distance)
        self.haze_distance = float(haze_distance if cond.fog_distance_m is None else cond.fog_distance_m)
        self.taps = int(taps)
        self.textures = bool(textures)
        W, H = intrinsics.width, intrinsics.height
        self.ru = ((np.arange(W) - intrinsics.cx) / intrinsics.fx).astype(_F)
        self.rv = ((np.arange(H) - intrinsics.cy) / intrinsics.fy).astype(_F)
        self.ray_len = np.sqrt(self.ru[None, :] ** 2 + self.rv[:, None] ** 2 + 1.0).astype(_F)
        # inward normals of the four side planes of the frustum, camera frame
        u0, u1 = (-0.5 - intrinsics.cx) / intrinsics.fx, (W - 0.5 - intrinsics.cx) / intrinsics.fx
        v0, v1 = (-0.5 - intrinsics.cy) / intrinsics.fy, (H - 0.5 - intrinsics.cy) / intrinsics.fy
        planes = np.array([[1.0, 0.0, -u0], [-1.0, 0.0, u1], [0.0, 1.0, -v0], [0.0, -1.0, v1]])
        self.planes = planes / np.linalg.norm(planes, axis=1, keepdims=True)
        self.scene = _Scene.of(world.primitives)
        # the base world (nothing of a condition) takes exactly the code path it always has
        self.plain = cond.is_base
        self.lamp_heads = effects.lamp_heads(world.objects, len(world.primitives)) if cond.street_lights else None
        # one wind for the whole drive: the rain's slant (x per unit of y)
        self.rain_slant = (
            float(condition_rng(world.seed, cond.name, 2).uniform(-0.35, -0.05)) if cond.rain_streaks else 0.0
        )
        g = world.ground
        # one contiguous plane per channel: cv2.remap of a 3- or 5-channel float grid costs 4-10
        # times one of a single plane (measured), so each channel is looked up on its own
        self.height_grid = np.ascontiguousarray(g.height, dtype=_F)
        self.height_planes = [np.ascontiguousarray(g.height[..., c], dtype=_F) for c in range(g.height.shape[2])]
        self.street_planes = [np.ascontiguousarray(g.street[..., c], dtype=_F) for c in range(g.street.shape[2])]
        ids = world.texture_ids
        self.tex_asphalt, self.tex_paving, self.tex_grass = ids["asphalt"], ids["paving"], ids["grass"]

    # ------------------------------------------------------------------ public

    def render(self, T_world_camera: Array, *, time_s: float = 0.0) -> RenderResult:
        """Render the view of camera pose ``T_world_camera`` (4, 4) at ``time_s`` seconds into
        the drive (it places a condition's moving traffic and rain; the base world is static)."""
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise ShapeError(f"render: expected a (4, 4) pose, got {T.shape}")
        R, o = T[:3, :3], T[:3, 3]
        frame = self._frame(R, o, float(time_s))
        D = [_F(R[k, 0]) * self.ru[None, :] + _F(R[k, 1]) * self.rv[:, None] + _F(R[k, 2]) for k in range(3)]
        # objects first: the ground is then solved only where no object is hit, or where the
        # hit lies below the ground (the sunk foot of a building), which is about half the image
        depth = np.full(D[0].shape, _BIG, _F)
        pid = np.full(depth.shape, -1, np.int32)
        self._objects(frame, D, depth, pid)
        hsamp = self._ground(o, D, depth, pid)
        return self._shade(frame, D, depth, pid, hsamp)

    def _frame(self, R: Array, o: Array, time_s: float) -> _Frame:
        """The scene at ``time_s``: the world's primitives, then its traffic's there and then."""
        traffic = self.world.traffic
        if traffic is None:
            return _Frame(R=R, o=o, time_s=time_s, scene=self.scene, shadows=None)
        moving = traffic.primitives_at(time_s, o[[0, 2]], self.max_distance + 10.0)
        ahead = R[[0, 2], 2] / max(float(np.hypot(R[0, 2], R[2, 2])), 1e-9)
        shadows = traffic.shadows(moving, self.world.sky.sun, o[[0, 2]] + 40.0 * ahead)
        scene = _Scene.of(self.world.primitives.concatenate(moving))
        return _Frame(R=R, o=o, time_s=time_s, scene=scene, shadows=shadows)

    # ------------------------------------------------------------------ ground

    def _ground(self, o: Array, D: list[Array], depth: Array, pid: Array) -> list[Array]:
        """Intersect the ground where it can be visible; updates ``depth`` and ``pid`` in place
        (ground pixels get pid -1) and returns the height planes at the ground hits.

        Rows that look up too steeply to meet any ground are skipped, and so are pixels whose
        object hit is above the ground there (the ray met no ground before it, on ground with
        no hill between camera and object).
        """
        g = self.world.ground
        inv = _F(1.0 / g.res)
        t = depth * (pid >= 0)
        hit_y = _F(o[1]) + t * D[1]
        ground_y = remap_grid(
            self.height_planes[0], (_F(o[0] - g.x0) + t * D[0]) * inv, (_F(o[2] - g.z0) + t * D[2]) * inv
        )
        need = (pid < 0) | (hit_y > ground_y - _F(0.02))
        need &= D[1] > _GROUND_UP_LIMIT * self.ray_len
        sel = np.flatnonzero(need)
        planes = [np.zeros(depth.shape, _F) for _ in range(3)]
        if len(sel) == 0:
            return planes
        tg, s = self._ground_rays(o, [d.ravel()[sel] for d in D], self.ray_len.ravel()[sel])
        flat_depth = depth.ravel()
        front = tg < flat_depth[sel]
        idx = sel[front]
        flat_depth[idx] = tg[front]
        pid.ravel()[idx] = -1
        for c in range(3):
            planes[c].ravel()[sel] = s[c]
        return planes

    def _ground_rays(self, o: Array, D: list[Array], ray_len: Array) -> tuple[Array, list[Array]]:
        """The ground intersection of a bundle of rays (1-D ``D`` and ``ray_len``); (t, planes).

        f(t) = ground_y(o + t D) - (o + t D)_y is positive above the ground. Newton steps from
        the local-plane guess settle road-like ground in one or two. (Secant steps need fewer
        grid lookups but, measured, leave about twice as many rays to the slow fallback.)
        """
        g = self.world.ground
        col0, row0 = g.to_grid(o[0], o[2])
        y0, gx0, gz0 = bilinear(self.height_grid, col0, row0)
        Dx, Dy, Dz = D
        tmax = _F(self.max_distance)
        rate = np.maximum(Dy - _F(gx0) * Dx - _F(gz0) * Dz, _F(1e-4))  # approach rate to the local plane
        t = np.minimum(_F(y0 - o[1]) / rate, tmax)
        above_horizon = t >= tmax  # the ray does not meet the local ground plane at all
        for _ in range(_GROUND_NEWTON):
            s, f = self._ground_residual(o, D, t)
            df = s[1] * Dx + s[2] * Dz - Dy
            t_new = np.clip(t - f / np.minimum(df, _F(-1e-6)), _F(0.1), tmax)
            t, step = t_new, t_new - t
        # The last step is not evaluated again: a ray whose previous point was on the ground
        # (and so is its small last step) has converged; its slopes are those of that point.
        tol = 0.01 + 1e-4 * t
        hit = (np.abs(f) < tol) & (np.abs(step) < 10.0 * tol) & (t < tmax)
        # What is left: grazing rays over uneven ground. Bracket the first crossing by marching
        # out geometrically. A ray above the local ground plane's horizon that is still above
        # the ground at max_distance is a clean miss (sky): gentle terrain has no hill that it
        # could enter and leave again. (A ray below that horizon may have met the ground and
        # left it, where the road falls away further on: it is marched.)
        clean_miss = above_horizon & (t >= tmax) & (f > 0)
        retry = np.flatnonzero(~hit & ~clean_miss & (Dy > _GROUND_UP_LIMIT * ray_len))
        if len(retry):
            tr, ok, sr = self._march(o, [d.ravel()[retry] for d in D])
            t.ravel()[retry] = tr
            hit.ravel()[retry] = ok
            for c in range(3):
                s[c].ravel()[retry] = sr[c]
        return t + (~hit) * _BIG, s

    def _ground_residual(self, o: Array, D: list[Array], t: Array, slopes: bool = True) -> tuple[list[Array], Array]:
        """Height planes [ground y, dy/dx, dy/dz] (only the first without ``slopes``) at o + t D,
        and f = ground_y - ray_y (> 0 above the ground)."""
        g = self.world.ground
        inv = _F(1.0 / g.res)
        col = (_F(o[0] - g.x0) + t * D[0]) * inv
        row = (_F(o[2] - g.z0) + t * D[2]) * inv
        s = [remap_grid(plane, col, row) for plane in self.height_planes[: 3 if slopes else 1]]
        return s, s[0] - (_F(o[1]) + t * D[1])

    def _march(self, o: Array, D: list[Array]) -> tuple[Array, Array, list[Array]]:
        """First ground crossing of 1-D ray bundles by geometric marching; (t, hit, samples)."""
        ts = np.geomspace(1.0, self.max_distance, _MARCH_STEPS).astype(_F)
        n = len(D[0])
        lo: Array = np.zeros(n, _F)
        hi: Array = np.full(n, ts[-1], _F)
        f_lo: Array = np.zeros(n, _F)
        f_hi: Array = np.zeros(n, _F)
        found = np.zeros(n, bool)
        prev_t, prev_f = None, None
        for tk in ts:
            tt = np.full(n, tk, _F)
            _, f = self._ground_residual(o, D, tt, slopes=False)
            if prev_f is not None:
                new = np.flatnonzero(~found & (prev_f > 0) & (f <= 0))
                lo[new], hi[new], f_lo[new], f_hi[new] = prev_t, tk, prev_f[new], f[new]
                found[new] = True
            prev_t, prev_f = tk, f
        # Illinois regula falsi inside the bracket: superlinear, and it cannot leave the bracket
        t: Array = hi.copy()
        side = np.zeros(n, np.int8)
        for _ in range(7):
            t = lo + f_lo / np.maximum(f_lo - f_hi, _F(1e-9)) * (hi - lo)
            _, f = self._ground_residual(o, D, t, slopes=False)
            above = f > 0
            af = above.astype(_F)
            lo, f_lo = lo + af * (t - lo), f_lo + af * (f - f_lo)
            hi, f_hi = t + af * (hi - t), f + af * (f_hi - f)
            # an end kept twice in a row has its value halved, so the other end moves in too
            keep_hi = above & (side == 1)
            keep_lo = ~above & (side == -1)
            f_hi = f_hi * (1.0 - 0.5 * keep_hi)
            f_lo = f_lo * (1.0 - 0.5 * keep_lo)
            side = np.where(above, 1, -1).astype(np.int8)
        s, f = self._ground_residual(o, D, t)
        return t, found & (np.abs(f) < 0.05 + 1e-3 * t), s

    # ------------------------------------------------------------------ objects

    def _visible(self, scene: _Scene, R: Array, o: Array) -> tuple[Array, Array, Array]:
        """Indices of primitives in view, their screen rectangles (K, 4) r0 r1 c0 c1, nearest depth."""
        p = scene.prims
        if len(p) == 0:
            return np.zeros(0, int), np.zeros((0, 4), int), np.zeros(0)
        cc = (p.centre - o) @ R  # camera frame, (P, 3)
        rho = scene.radius
        ok = (cc[:, 2] > -rho) & (np.linalg.norm(cc, axis=1) < self.max_distance + rho)
        ok &= np.all(cc @ self.planes.T > -rho[:, None], axis=1)
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            return idx, np.zeros((0, 4), int), np.zeros(0)
        cam = (scene.corners[idx] - o) @ R  # (K, 8, 3)
        # clip the box edges against the near plane so that rectangles of boxes beside or
        # behind the camera stay tight and correct
        edges = np.array([(a, b) for a in range(8) for b in range(8) if a < b and bin(a ^ b).count("1") == 1])
        pa, pb = cam[:, edges[:, 0]], cam[:, edges[:, 1]]
        za, zb = pa[..., 2], pb[..., 2]
        straddle = (za - _NEAR) * (zb - _NEAR) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(straddle, (_NEAR - za) / (zb - za), 0.0)
        cut = pa + w[..., None] * (pb - pa)
        pts = np.concatenate([cam, cut], axis=1)
        valid = np.concatenate([cam[..., 2] > _NEAR - 1e-9, straddle], axis=1)
        z = np.where(valid, np.maximum(pts[..., 2], _NEAR), 1.0)
        u = self.intr.fx * pts[..., 0] / z + self.intr.cx
        v = self.intr.fy * pts[..., 1] / z + self.intr.cy
        big = 1e9
        umin = np.where(valid, u, big).min(1)
        umax = np.where(valid, u, -big).max(1)
        vmin = np.where(valid, v, big).min(1)
        vmax = np.where(valid, v, -big).max(1)
        W, H = self.intr.width, self.intr.height
        c0 = np.clip(np.floor(umin), 0, W).astype(int)
        c1 = np.clip(np.ceil(umax) + 1, 0, W).astype(int)
        r0 = np.clip(np.floor(vmin), 0, H).astype(int)
        r1 = np.clip(np.ceil(vmax) + 1, 0, H).astype(int)
        znear = np.where(valid, pts[..., 2], big).min(1)
        keep = (c1 > c0) & (r1 > r0) & valid.any(1)
        order = np.argsort(znear[keep], kind="stable")
        rects = np.stack([r0, r1, c0, c1], 1)[keep][order]
        return idx[keep][order], rects, znear[keep][order]

    def _objects(self, frame: _Frame, D: list[Array], depth: Array, pid: Array) -> None:
        scene, o = frame.scene, frame.o
        p = scene.prims
        idx, rects, znear = self._visible(scene, frame.R, o)
        twigs = self.world.pattern if self.world.condition.bare_trees else None
        Dx, Dy, Dz = D
        for k, (r0, r1, c0, c1), zn in zip(idx, rects, znear, strict=True):
            zbuf = depth[r0:r1, c0:c1]
            if zbuf.max() < zn:
                continue  # everything in the rectangle is already nearer
            dx, dy, dz = Dx[r0:r1, c0:c1], Dy[r0:r1, c0:c1], Dz[r0:r1, c0:c1]
            rel = o - p.centre[k]
            h = p.half[k]
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                if p.kind[k] == Kind.BOX:
                    t = _box_hit(rel, h, scene.cos_yaw[k], scene.sin_yaw[k], dx, dy, dz)
                elif p.kind[k] == Kind.CYLINDER:
                    t = _cylinder_hit(rel, h, dx, dy, dz)
                elif twigs is not None and p.material[k] == Material.TREE:
                    t = effects.twig_crown_hit(rel, h, dx, dy, dz, twigs, _NEAR)
                else:
                    t = _ellipsoid_hit(rel, h, dx, dy, dz)
                closer = t < zbuf
            # masked numpy writes are slow; min and integer arithmetic are not (NaN loses in fmin)
            np.fmin(zbuf, t, out=zbuf)
            pv = pid[r0:r1, c0:c1]
            pv += (np.int32(k) - pv) * closer

    # ------------------------------------------------------------------ shading

    def _shade(self, frame: _Frame, D: list[Array], depth: Array, pid: Array, hsamp: list[Array]) -> RenderResult:
        world, o = self.world, frame.o
        sky = depth >= _F(0.5) * _BIG
        sky_idx = np.flatnonzero(sky)
        t = depth * ~sky
        P = [_F(o[k]) + t * D[k] for k in range(3)]

        # ground attributes everywhere first; object pixels are overwritten below
        g = world.ground
        inv = _F(1.0 / g.res)
        col, row = (P[0] - _F(g.x0)) * inv, (P[2] - _F(g.z0)) * inv
        streets = [remap_grid(plane, col, row) for plane in self.street_planes]
        dist, arc = streets[ST_DIST], streets[ST_ARC]
        gnx, gnz = hsamp[1], hsamp[2]
        gnorm = 1.0 / np.sqrt(gnx * gnx + gnz * gnz + 1.0)
        normal = [gnx * gnorm, -gnorm, gnz * gnorm]
        road = dist < st.ROAD_TEXTURE_LIMIT_M
        grassy = dist >= st.GRASS_TEXTURE_LIMIT_M
        rf, gf = road.astype(_F), grassy.astype(_F)
        sa, sp, sg = _F(TILE / ASPHALT_TILE_M), _F(TILE / PAVING_TILE_M), _F(TILE / GRASS_TILE_M)
        # asphalt and grass are mapped by world (x, z); paving by (arc, distance), so that the
        # slabs line up with the street
        world_scale = rf * sa + gf * sg
        paving = (1.0 - rf - gf) * sp
        u = P[0] * world_scale + arc * paving
        v = P[2] * world_scale + dist * paving
        ri, gi = road.astype(np.int32), grassy.astype(np.int32)
        tex = self.tex_paving + ri * (self.tex_asphalt - self.tex_paving) + gi * (self.tex_grass - self.tex_paving)
        material = (
            Material.SIDEWALK + ri * (Material.ROAD - Material.SIDEWALK) + gi * (Material.GRASS - Material.SIDEWALK)
        ).astype(np.uint8)
        sun_vis, ao = streets[ST_SUN], streets[ST_AO]
        if frame.shadows is not None:
            sun_vis, ao = _moving_shadows(frame.shadows, P, sun_vis, ao)

        objs = np.flatnonzero(pid >= 0)
        tint = None
        if len(objs):
            tint = self._object_attributes(frame.scene.table, objs, pid, P, material, tex, u, v, normal)
            sun_vis.ravel()[objs] = 1.0
            ao.ravel()[objs] = 1.0
        material.ravel()[sky_idx] = Material.SKY

        du = screen_derivatives(u)
        dv = screen_derivatives(v)
        if self.textures:
            albedo = world.atlas.sample(tex, u, v, du, dv, taps=self.taps)
        else:
            albedo = [world.atlas.mean_rgb[:, c][tex] for c in range(4)]
        if tint is not None:
            # an object's colour applies where its tile's mask says so (paint, walls), not to glass
            mask = albedo[3].ravel()[objs]
            for c in range(3):
                albedo[c].ravel()[objs] *= 1.0 + mask * (tint[c] - 1.0)

        on_street = (pid < 0) & ~sky & (dist < st.SIDEWALK_OUTER_M + 1.0)
        self._paint(albedo, material, on_street, dist, arc, streets[ST_JUNCTION])
        wet = None if self.plain else self._condition_albedo(albedo, pid, material, sky, dist, gf, normal, P)

        sky_def = world.sky
        sun = sky_def.sun.astype(_F)
        lambert = np.maximum(normal[0] * sun[0] + normal[1] * sun[1] + normal[2] * sun[2], _F(0.0)) * sun_vis
        # sky light comes from above: faces that look up get more of it than walls do
        sky_light = ao * (_F(0.72) - _F(0.28) * normal[1])
        dist_m = t * self.ray_len
        haze = np.maximum(
            1.0 - np.exp(-dist_m / _F(self.haze_distance)),
            _smoothstep(0.55 * self.max_distance, self.max_distance, dist_m),
        ).astype(_F)
        clear = 1.0 - haze
        ambient = sky_light * clear
        direct = lambert * clear
        # the haze takes the colour of the sky behind it, so far objects fade into the sky seamlessly
        grad = self._sky_grad(D[1] / self.ray_len)
        horizon, zenith = sky_def.horizon.astype(_F), sky_def.zenith.astype(_F)
        amb, sun_col = sky_def.ambient.astype(_F), sky_def.sun_colour.astype(_F)
        rad = []
        for c in range(3):
            plane = albedo[c] * (ambient * amb[c] + direct * sun_col[c])
            plane += haze * (horizon[c] + grad * (zenith[c] - horizon[c]))
            rad.append(plane)
        if not self.plain:
            if wet is not None:
                effects.sky_reflection(rad, wet, D, self.ray_len, normal, horizon, zenith, clear)
            self._condition_lights(rad, albedo, frame, P, normal, pid, sky, clear, material, (u, v), (col, row))
        if len(sky_idx):
            sky_rgb = self._sky([d.ravel()[sky_idx] for d in D], self.ray_len.ravel()[sky_idx])
            for c in range(3):
                rad[c].ravel()[sky_idx] = sky_rgb[c]
        if not self.plain:
            self._condition_finish(rad, frame)
        radiance = cv2.merge(rad)
        image = cv2.convertScaleAbs(radiance, alpha=255.0)
        out_depth = depth.copy()
        out_depth.ravel()[sky_idx] = np.inf
        moving = pid >= len(world.primitives)  # the traffic's primitives come after the world's
        return RenderResult(image=image, depth=out_depth, material=material, radiance=radiance, moving=moving)

    def _condition_albedo(
        self,
        albedo: list[Array],
        pid: Array,
        material: Array,
        sky: Array,
        dist: Array,
        grassy: Array,
        normal: list[Array],
        P: list[Array],
    ) -> Array | None:
        """Snow, fallen leaves and autumn grass on the albedo planes, and wet surfaces darkened;
        returns how wet each pixel is (None when dry)."""
        cond, pattern = self.world.condition, self.world.pattern
        ground = ((pid < 0) & ~sky).astype(_F)
        noise = None if pattern is None else effects.world_noise(pattern, P[0], P[2])
        if cond.snow or cond.fallen_leaves or cond.grass_tint is not None:
            # roofs, car roofs and bonnets; not the twigs of bare trees, which hold little snow
            facing = np.clip((-normal[1] - _F(0.5)) / _F(0.35), _F(0.0), _F(1.0))
            up = facing * ((pid >= 0) & (material != Material.TREE))
            effects.cover(
                albedo,
                snow=cond.snow,
                leaves=cond.fallen_leaves,
                grass_tint=cond.grass_tint,
                dist=dist,
                ground=ground,
                grassy=grassy,
                up=up,
                noise=noise,
            )
        if not cond.wet:
            return None
        wet = effects.wetness(cond.wet, dist, ground, noise)
        for c in range(3):
            albedo[c] *= _F(1.0) - _F(0.55) * wet
        return wet

    def _condition_lights(
        self,
        rad: list[Array],
        albedo: list[Array],
        frame: _Frame,
        P: list[Array],
        normal: list[Array],
        pid: Array,
        sky: Array,
        clear: Array,
        material: Array,
        uv: tuple[Array, Array],
        grid: tuple[Array, Array],
    ) -> None:
        """Light after dark, added to the radiance planes: what the headlights and street lights
        light up, and what glows itself (lamp heads, lit windows, the lamps of moving cars)."""
        cond, world = self.world.condition, self.world
        if not (cond.headlights or cond.street_lights or cond.lit_windows):
            return
        solid = (~sky).astype(_F)
        lit = [np.zeros_like(solid) for _ in range(3)]
        glow = [np.zeros_like(solid) for _ in range(3)]
        if cond.headlights:
            R_car = frame.R @ self.rig.rotation().T
            e = effects.headlight(P, normal, R_car, frame.o, self.rig.height_m) * (_F(cond.headlights) * solid)
            for c in range(3):
                lit[c] += e * _F(effects.HEADLIGHT[c])
            moving = (pid >= len(world.primitives)) & (material == Material.CAR) & (albedo[3] < 0.5)
            lamp = moving & (np.maximum(np.maximum(albedo[0], albedo[1]), albedo[2]) > 0.6)
            for c in range(3):
                glow[c] += lamp * albedo[c] * _F(1.6)
        if cond.street_lights and world.street_light is not None and self.lamp_heads is not None:
            facing = _F(0.25) + _F(0.75) * np.clip(-normal[1], _F(0.0), _F(1.0))
            e = remap_grid(world.street_light, *grid) * facing * (_F(cond.street_lights) * solid)
            heads = np.zeros(len(frame.scene.prims) + 1, bool)  # the last entry is pid -1 (no object)
            heads[: len(self.lamp_heads)] = self.lamp_heads
            head = heads[pid] & (normal[1] > 0.3)  # the bottom face of a lamp head
            for c in range(3):
                lit[c] += e * _F(effects.STREET_LIGHT[c])
                glow[c] += head * _F(3.0 * effects.STREET_LIGHT[c])
        if cond.lit_windows:
            windows = effects.window_glow(*uv, pid, cond.lit_windows) * (material == Material.BUILDING)
            # the panes, not the wall; curtains and blinds (the glass's own brightness) show
            lum = (albedo[0] + albedo[1] + albedo[2]) * _F(1.0 / 3.0)
            windows *= (_F(1.0) - albedo[3]) * np.clip(_F(0.15) + _F(1.6) * lum, _F(0.0), _F(1.0))
            for c in range(3):
                glow[c] += windows * _F(0.55 * effects.WINDOW_LIGHT[c])
        # a little bloom, as a camera lens gives bright lights at night
        sigma = 0.006 * self.intr.width
        for c in range(3):
            g = glow[c] * clear
            rad[c] += albedo[c] * lit[c] * clear + g + _F(0.6) * cv2.GaussianBlur(g, (0, 0), sigma)

    def _condition_finish(self, rad: list[Array], frame: _Frame) -> None:
        """Rain streaks over the whole image, then the condition's contrast."""
        cond = self.world.condition
        if cond.rain_streaks:
            rng = condition_rng(self.world.seed, cond.name, 1, round(frame.time_s * 1000.0))
            streaks = effects.rain_streaks(
                self.intr.height, self.intr.width, rng, cond.rain_streaks, self.rain_slant
            ) * _F(0.1)
            for c in range(3):
                rad[c] += streaks
        if cond.contrast != 1.0:
            k, pivot = _F(cond.contrast), _F(0.4)
            for c in range(3):
                rad[c] = pivot + k * (rad[c] - pivot)

    def _paint(
        self, albedo: list[Array], material: Array, mask: Array, dist: Array, arc: Array, junction: Array
    ) -> None:
        """Blend road paint, curb and edging stones into the albedo planes where ``mask``.

        Each stripe is box-filtered over the pixel's footprint, measured from the screen-space
        derivatives of the distance and arc-length fields. Only pixels whose footprint reaches a
        stripe are touched.
        """
        dd = screen_derivatives(dist * mask)
        fp_d = np.abs(dd[0]) + np.abs(dd[1])
        lane = np.abs(dist - _F(st.LANE_LINE_OFFSET_M)) < _F(st.LANE_LINE_HALF_WIDTH_M) + fp_d
        edge = (dist > _F(st.EDGE_LINE_OFFSET_M - st.EDGE_LINE_HALF_WIDTH_M) - fp_d) & (
            dist < _F(st.CURB_OUTER_M) + fp_d
        )
        edging = (dist > _F(st.EDGING_INNER_M) - fp_d) & (dist < _F(st.SIDEWALK_OUTER_M) + fp_d)
        sel = np.flatnonzero(mask & (lane | edge | edging))
        if len(sel) == 0:
            return
        H, W = dist.shape
        d, j, fd = dist.ravel()[sel], junction.ravel()[sel], fp_d.ravel()[sel]
        # the arc-length footprint only where it is needed, from the four neighbours
        a = arc.ravel()
        s_ = a[sel]
        col = sel % W
        fs = np.zeros(len(sel), _F)
        for step, lo_ok, hi_ok in ((1, col > 0, col < W - 1), (W, sel >= W, sel < (H - 1) * W)):
            back = np.abs(s_ - a[np.where(lo_ok, sel - step, sel)])
            fwd = np.abs(a[np.where(hi_ok, sel + step, sel)] - s_)
            fs = fs + np.minimum(np.where(lo_ok, back, fwd), np.where(hi_ok, fwd, back))
        paint = st.paint_coverage(d, s_, j, fd, fs)
        curb = st.curb_coverage(d, fd)
        stone = st.edging_coverage(d, fd)
        planes = [a.ravel() for a in albedo]
        alb = [p[sel] for p in planes]
        lum = (alb[0] + alb[1] + alb[2]) * _F(1.0 / 3.0)
        paint_col = _F(0.86) + _F(0.5) * (lum - _F(0.31))
        curb_lum = _F(0.85) + _F(0.5) * lum
        for c, curb_c in enumerate((0.62, 0.61, 0.58)):
            a = alb[c] * (1.0 - paint) + paint * paint_col
            a = a * (1.0 - curb) + curb * (_F(curb_c) * curb_lum)
            planes[c][sel] = a * (1.0 - stone) + stone * _F(0.3)
        m = material.ravel()
        m[sel[paint > 0.5]] = Material.MARKING
        m[sel[curb > 0.5]] = Material.CURB

    def _object_attributes(
        self,
        pt: _PrimTable,
        objs: Array,
        pid: Array,
        P: list[Array],
        material: Array,
        tex: Array,
        u: Array,
        v: Array,
        normal: list[Array],
    ) -> list[Array]:
        """Write texture coordinates, normals and materials of the object pixels ``objs`` (flat
        indices) into the full-image arrays; return their tint planes [R, G, B], each (len(objs),)."""
        k = pid.ravel()[objs]
        rx, ry, rz = (P[j].ravel()[objs] - pt.centre[j][k] for j in range(3))
        hx, hy, hz = (pt.half[j][k] for j in range(3))
        kind = pt.kind[k]

        # Boxes are nearly all of it, so the box formulas run over every object pixel (no
        # gather of a box subset); cylinder and ellipsoid pixels are overwritten below.
        c, s = pt.cos[k], pt.sin[k]
        xl, zl = c * rx - s * rz, s * rx + c * rz
        yl = ry
        qx, qy, qz = np.abs(xl) / hx, np.abs(yl) / hy, np.abs(zl) / hz
        ax_x = (qx >= qy) & (qx >= qz)
        ax_y = ~ax_x & (qy >= qz)
        ax_z = ~ax_x & ~ax_y
        fx, fy, fz = ax_x.astype(_F), ax_y.astype(_F), ax_z.astype(_F)
        pos = (fx * xl + fy * yl + fz * zl) > 0
        sgn = pos * _F(2.0) - _F(1.0)
        face = 2 * (ax_y.astype(np.int32) + 2 * ax_z.astype(np.int32)) + pos
        fk = k * 6 + face
        su, sv = pt.scale_u[fk], pt.scale_v[fk]
        up = hy - yl  # height above the box bottom
        # u runs left to right seen from outside the face, v is height (rows grow downwards)
        um = fx * (sgn * zl + hz) + fz * (hx - sgn * xl) + fy * (xl + hx)
        # facades: a shop ground floor (its own tile, stretched over its height) below the
        # upper floors, both counted from the facade's ground line
        rel_up = up - pt.ground_line[k]
        gf_m = pt.gf_m[k]
        gf_tex = pt.gf_tex[k]
        shop = ~ax_y & (gf_tex >= 0) & (rel_up < gf_m)
        upper = (gf_m - rel_up) * sv
        shop_v = -np.maximum(rel_up, _F(0.0)) * (_F(TILE) / np.maximum(gf_m, _F(0.1)))
        side_v = upper + shop * (shop_v - upper)
        uu = um * su
        vv = side_v + fy * ((zl + hz) * sv - side_v)
        ftex = pt.face_tex[fk]
        tx = ftex + shop * (gf_tex - ftex)
        nx = sgn * (fx * c + fz * s)
        ny = sgn * fy
        nz = sgn * (fz * c - fx * s)

        cyl = np.flatnonzero(kind == Kind.CYLINDER)
        if len(cyl):
            kc = k[cyl]
            cx, cz = rx[cyl], rz[cyl]
            uu[cyl] = np.arctan2(cz, cx) * pt.scale_u[kc * 6]
            vv[cyl] = (ry[cyl] - hy[cyl]) * pt.scale_v[kc * 6]
            r = np.maximum(np.sqrt(cx * cx + cz * cz), _F(1e-6))
            nx[cyl], ny[cyl], nz[cyl] = cx / r, 0.0, cz / r
            tx[cyl] = pt.face_tex[kc * 6]

        ell = np.flatnonzero(kind == Kind.ELLIPSOID)
        if len(ell):
            ke = k[ell]
            qx, qy, qz = rx[ell] / hx[ell], ry[ell] / hy[ell], rz[ell] / hz[ell]
            uu[ell] = np.arctan2(qz, qx) * pt.scale_u[ke * 6]
            vv[ell] = (ry[ell] - hy[ell]) * pt.scale_v[ke * 6]
            gx, gy, gz = qx / hx[ell], qy / hy[ell], qz / hz[ell]
            gn = 1.0 / np.maximum(np.sqrt(gx * gx + gy * gy + gz * gz), _F(1e-9))
            nx[ell], ny[ell], nz[ell] = gx * gn, gy * gn, gz * gn
            tx[ell] = pt.face_tex[ke * 6]

        material.ravel()[objs] = pt.material[k]
        tex.ravel()[objs] = tx
        u.ravel()[objs] = uu
        v.ravel()[objs] = vv
        normal[0].ravel()[objs] = nx
        normal[1].ravel()[objs] = ny
        normal[2].ravel()[objs] = nz
        return [t[k] for t in pt.tint]

    @staticmethod
    def _sky_grad(dy: Array) -> Array:
        """Blend factor horizon -> zenith by elevation; ``dy`` is the y of the unit ray (up is -y)."""
        return np.sqrt(np.clip(-dy, _F(0.0), _F(1.0)))

    def _sky(self, D: list[Array], ray_len: Array) -> list[Array]:
        """Sky colour planes [R, G, B] (N,) of 1-D ray bundles ``D`` (unnormalised, lengths ``ray_len``)."""
        s = self.world.sky
        dx, dy, dz = (d / ray_len for d in D)
        up = np.clip(-dy, _F(0.0), _F(1.0))
        grad = self._sky_grad(dy)
        # clouds on a far plane: a function of the direction only, like everything at infinity
        scale = _F(40.0) / (up + _F(0.08))
        n = _F(s.clouds.shape[0])
        cu, cv = dx * scale, dz * scale
        noise = remap_grid(s.clouds, cu - np.floor(cu / n) * n, cv - np.floor(cv / n) * n)
        cover = _smoothstep(1.2 - 2.0 * s.cloud_cover, 2.2 - 2.0 * s.cloud_cover, noise) * np.clip(up * 6.0, 0.0, 1.0)
        cover = (0.8 * cover).astype(_F)
        glow = np.maximum(dx * _F(s.sun[0]) + dy * _F(s.sun[1]) + dz * _F(s.sun[2]), _F(0.0)) ** 64 * _F(0.6)
        out = []
        for c in range(3):
            col = _F(s.horizon[c]) + grad * _F(s.zenith[c] - s.horizon[c])
            out.append((col + cover * (_F(s.cloud_colour[c]) - col) + glow * _F(s.sun_colour[c])).astype(_F))
        if s.horizon_glow is not None:
            # sunrise and sunset: the sky near the horizon warms towards the sun's side
            sx, sz = float(s.sun[0]), float(s.sun[2])
            norm = max(float(np.hypot(sx, sz)), 1e-9)
            towards = (
                _F(0.5)
                + _F(0.5) * (dx * _F(sx / norm) + dz * _F(sz / norm)) / np.maximum(np.sqrt(dx * dx + dz * dz), _F(1e-6))
            ) ** 3
            low = (_F(1.0) - up) ** 4
            for c in range(3):
                out[c] += towards * low * _F(s.horizon_glow[c])
        return out


def _moving_shadows(patch: ShadowPatch, P: list[Array], sun_vis: Array, ao: Array) -> tuple[Array, Array]:
    """``sun_vis`` and ``ao`` darkened by the moving objects' shadows at the hit points ``P``."""
    inv = _F(1.0 / patch.res)
    col, row = (P[0] - _F(patch.x0)) * inv, (P[2] - _F(patch.z0)) * inv
    return sun_vis * remap_grid(patch.sun, col, row), ao * remap_grid(patch.ao, col, row)


def _box_hit(rel: Array, h: Array, c: float, s: float, dx: Array, dy: Array, dz: Array) -> Array:
    """Ray parameter of the first hit of an oriented box (``_BIG`` where missed); ``rel`` = origin - centre."""
    ox, oy, oz = c * rel[0] - s * rel[2], rel[1], s * rel[0] + c * rel[2]
    lx = c * dx - s * dz
    lz = s * dx + c * dz
    tn: Array | None = None
    tf: Array | None = None
    for o_k, l_k, h_k in ((ox, lx, h[0]), (oy, dy, h[1]), (oz, lz, h[2])):
        inv = 1.0 / l_k
        t1 = _F(-h_k - o_k) * inv
        t2 = _F(h_k - o_k) * inv
        lo, hi = np.fmin(t1, t2), np.fmax(t1, t2)
        tn = lo if tn is None else np.fmax(tn, lo)
        tf = hi if tf is None else np.fmin(tf, hi)
    assert tn is not None and tf is not None
    miss = ~((tn <= tf) & (tf > _NEAR))
    return np.fmax(tn, _F(_NEAR)) + miss * _BIG


def _cylinder_hit(rel: Array, h: Array, dx: Array, dy: Array, dz: Array) -> Array:
    """First hit of a vertical cylinder's side (``_BIG`` where missed)."""
    a = dx * dx + dz * dz
    b = _F(rel[0]) * dx + _F(rel[2]) * dz
    c = _F(rel[0] ** 2 + rel[2] ** 2 - h[0] ** 2)
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, _F(0.0)))) / a
    y = _F(rel[1]) + t * dy
    miss = ~((disc >= 0) & (np.abs(y) <= h[1]) & (t > _NEAR))
    return t + miss * _BIG


def _ellipsoid_hit(rel: Array, h: Array, dx: Array, dy: Array, dz: Array) -> Array:
    """First hit of an axis-aligned ellipsoid (``_BIG`` where missed)."""
    _, _, a, b, disc = effects.ellipsoid_quadratic(rel, h, dx, dy, dz)
    t = (-b - np.sqrt(np.maximum(disc, _F(0.0)))) / a
    miss = ~((disc >= 0) & (t > _NEAR))
    return t + miss * _BIG


__all__ = ["RenderResult", "Renderer"]
