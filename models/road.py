"""The road under the car: each step's metric length from the road it has since driven over.

Geometric VO takes a step's metric length from the camera's height above the road
(``models.epipolar.ground_scale``): the road 3-25 m ahead is fitted with a plane, and the
plane's distance from the camera, in baseline units, against the mounting height gives the
scale. But the road ahead is not a plane through the point under the car. Where the grade or
the camber changes, that plane passes above or below the wheels, and even a perfect fit of the
rendered road's true plane is off by a robust spread of 4.3 % (p90 17.8 %), in errors
correlated over about ten frames that the speed smoother cannot average away (BENCHMARKS §8a).

The mounting height holds exactly in one place: under the car. The road a step sees 6-12 m
ahead is under the car a second or so later. So this module keeps the recent steps of a drive
(:class:`RoadMemory`: each step's rotation, direction, length and its road points in baseline
units) and, once a later camera ``k`` stands over road points that step ``i`` triangulated,
measures step ``i``'s length from them (:meth:`UnderCar.refine`):

    L_i * a_ik - dy_ik = h,

with ``a_ik`` the median height of those points below camera ``k``, along its down axis, in
step ``i``'s baseline units, and ``dy_ik`` how far camera ``k`` sits below camera ``i`` along the
same axis, from the chain of steps between them. The chain's rotations and directions come
from the essential matrix, which measures them well; its lengths are the best known so far,
and two passes settle them. ``dy`` is not small: the camera's axis is pitched against the
road, so over 10 m it moves it by about 0.16 m, and leaving it out makes every step 10 % long.

Measured on the held-out route in batches of 32 as the service gets them (BENCHMARKS §3), with
refused road planes admitted (``models.speed.SpeedSmoother.admit``): on frames 0-1499 the step
length's robust spread 3.9 -> 2.6 % and ATE 1.86 -> 1.00 m; over the whole route t_err
0.99 -> 0.74 %, and one drive's map after loop closure 1.89 -> 1.15 m (§8). A step is refined
only once the car has driven over its road, so the last steps of a batch keep the road plane's
length; the speed smoother then fits its line through the refined steps before them, which is
where the batch's tail gains. It costs about 5 % of VO's time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from models.errors import ConfigError, ShapeError

_MAGIC = b"ATDNROAD"


@dataclass(frozen=True)
class RoadMemory:
    """The recent steps of one drive, oldest first (K steps, P road points in all).

    ``rotations`` (K, 3, 3) and ``directions`` (K, 3) of each step's T_1_2; ``lengths`` (K,) its
    best-known metric length; ``refined`` (K,) whether that length came from the road under the
    car; ``times`` (K,) the step's mid-time and ``dts`` (K,) its duration (NaN when unknown);
    ``counts`` (K,) how many of ``points`` (P, 3) float32 are each step's road points, in its
    first camera, in baseline units.
    """

    rotations: np.ndarray
    directions: np.ndarray
    lengths: np.ndarray
    refined: np.ndarray
    times: np.ndarray
    dts: np.ndarray
    counts: np.ndarray
    points: np.ndarray

    @classmethod
    def empty(cls) -> RoadMemory:
        z = np.zeros(0)
        return cls(
            np.zeros((0, 3, 3)),
            np.zeros((0, 3)),
            z,
            np.zeros(0, dtype=bool),
            z.copy(),
            z.copy(),
            np.zeros(0, dtype=np.int64),
            np.zeros((0, 3), dtype=np.float32),
        )

    def __len__(self) -> int:
        return len(self.lengths)

    def step_points(self, i: int) -> np.ndarray:
        start = int(self.counts[:i].sum())
        return self.points[start : start + int(self.counts[i])]

    def extend(
        self,
        rotations: np.ndarray,
        directions: np.ndarray,
        lengths: np.ndarray,
        times: np.ndarray,
        dts: np.ndarray,
        points: Sequence[np.ndarray | None],
        gaps: np.ndarray,
    ) -> RoadMemory:
        """The memory with B more steps; a step in ``gaps`` (B,) bool starts it afresh.

        ``points`` holds each step's road points (3, M) in baseline units, or None where its
        motion is not the essential matrix's (the net's guess: its points would not fit it).
        """
        pts = [np.zeros((0, 3), np.float32) if p is None else np.asarray(p, np.float32).T for p in points]
        if not len(pts) == len(lengths) == len(gaps) == len(rotations):
            raise ShapeError(f"RoadMemory.extend: {len(lengths)} steps need as many rotations, points and gap flags")
        new = RoadMemory(
            np.asarray(rotations, np.float64),
            np.asarray(directions, np.float64),
            np.asarray(lengths, np.float64),
            np.zeros(len(lengths), dtype=bool),
            np.asarray(times, np.float64),
            np.asarray(dts, np.float64),
            np.array([len(p) for p in pts], dtype=np.int64),
            np.concatenate(pts) if pts else np.zeros((0, 3), np.float32),
        )
        gap = np.flatnonzero(gaps)
        if len(gap):  # the chain breaks at a gap: nothing before it (nor the gap's step) carries on
            return new.drop_first(int(gap[-1]) + 1)
        return RoadMemory._of([np.concatenate([a, b]) for a, b in zip(self._arrays(), new._arrays(), strict=True)])

    def drop_first(self, n: int) -> RoadMemory:
        n = min(max(n, 0), len(self))
        start = int(self.counts[:n].sum())
        *steps, points = self._arrays()
        return RoadMemory._of([x[n:] for x in steps] + [points[start:]])

    @staticmethod
    def _of(a: Sequence[np.ndarray]) -> RoadMemory:
        """A memory from its arrays in :meth:`_arrays`'s order."""
        return RoadMemory(a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7])

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return (
            self.rotations,
            self.directions,
            self.lengths,
            self.refined,
            self.times,
            self.dts,
            self.counts,
            self.points,
        )

    def to_bytes(self) -> bytes:
        """``_MAGIC``, K as little-endian int64, the step fields as float64, then the points as float32."""
        k = len(self)
        head = _MAGIC + np.array([k], dtype="<i8").tobytes()
        fields = np.concatenate(
            [
                self.rotations.reshape(-1),
                self.directions.reshape(-1),
                self.lengths,
                self.refined.astype(np.float64),
                self.times,
                self.dts,
                self.counts.astype(np.float64),
            ]
        )
        return head + fields.astype("<f8").tobytes() + self.points.astype("<f4").tobytes()

    @classmethod
    def from_bytes(cls, data: bytes) -> RoadMemory:
        if not data.startswith(_MAGIC) or len(data) < len(_MAGIC) + 8:
            raise ShapeError("a road memory starts with its magic and its step count")
        k = int(np.frombuffer(data[len(_MAGIC) : len(_MAGIC) + 8], dtype="<i8")[0])
        body = data[len(_MAGIC) + 8 :]
        n_fields = 17 * k * 8
        if k < 0 or len(body) < n_fields:
            raise ShapeError(f"a road memory of {k} steps needs {n_fields} bytes of fields, got {len(body)}")
        f = np.frombuffer(body[:n_fields], dtype="<f8").astype(np.float64)
        counts = f[16 * k :].astype(np.int64)
        points = body[n_fields:]
        if np.any(counts < 0) or len(points) != int(counts.sum()) * 12:
            raise ShapeError(f"a road memory's points do not match its counts ({len(points)} bytes)")
        return cls(
            f[: 9 * k].reshape(k, 3, 3),
            f[9 * k : 12 * k].reshape(k, 3),
            f[12 * k : 13 * k],
            f[13 * k : 14 * k] > 0.5,
            f[14 * k : 15 * k],
            f[15 * k : 16 * k],
            counts,
            np.frombuffer(points, dtype="<f4").reshape(-1, 3).copy(),
        )


@dataclass(frozen=True)
class UnderCar:
    """How a step's length is measured from the road under a later camera (see the module doc)."""

    along_m: float = 1.0  # road points within this far ahead of or behind the camera ...
    across_m: float = 1.5  # ... and this far to either side are under it
    # a step's road points farther ahead than this are not kept. A camera sees the road from
    # where its lower field of view meets it: KITTI's 81-degree camera 1.65 m up from about 6 m,
    # a 60-degree lens 2.3 m up from 12 m. At 12 m the van's steps kept no road and none was
    # measured under the car; at 25 m its drive came out 5.4 -> 4.1 % long (frames 0-1199 of
    # the held-out route, BENCHMARKS §3), KITTI's camera the same
    reach_m: float = 25.0
    min_points: int = 5  # under one camera, for it to measure
    max_points: int = 200  # kept per step (evenly along its road)
    min_length_m: float = 0.1  # a shorter step has no baseline to triangulate its road with
    max_ratio: float = 1.6  # a refined length is believed within this factor of the road plane's
    keep_s: float = 2.0  # steps are kept this long after their time (``max_steps`` without times)
    max_steps: int = 64
    passes: int = 3  # each pass about halves what the chain's lengths still owe a pitched mount

    def __post_init__(self) -> None:
        if min(self.along_m, self.across_m, self.reach_m, self.keep_s) <= 0 or self.min_points < 1:
            raise ConfigError("UnderCar: the bands, the reach, keep_s and min_points must be positive")
        if self.max_ratio <= 1 or self.passes < 1 or self.max_steps < 2 or self.max_points < self.min_points:
            raise ConfigError("UnderCar: max_ratio > 1, passes >= 1, max_steps >= 2, max_points >= min_points")

    def keep_points(self, road: np.ndarray | None, length_m: float) -> np.ndarray | None:
        """What of a step's road points (3, M) is kept: within ``reach_m``, at most ``max_points``."""
        if road is None or not length_m >= self.min_length_m:
            return None
        # a later camera stands over a point only if the car drives there: on a bend of 50 m
        # radius the path is 1.4 m to the side 12 m ahead, so 2 m beyond the band is kept (on
        # such a bend the road farther ahead leaves the band, and is not kept)
        near = road[:, (road[2] * length_m < self.reach_m) & (np.abs(road[0]) * length_m < self.across_m + 2.0)]
        if near.shape[1] > self.max_points:
            order = np.argsort(near[2], kind="stable")
            near = near[:, order[np.linspace(0, len(order) - 1, self.max_points).astype(int)]]
        return near

    def refine(self, memory: RoadMemory, camera_height_m: float) -> RoadMemory:
        """The memory with each step's length measured under the later cameras that stand over its road.

        A step no later camera stands over yet keeps its length (the road plane's, or an earlier
        refinement's). The chain's camera positions use the best-known lengths, so the passes
        settle them together.
        """
        k = len(memory)
        if k < 2:
            return memory
        Rw = np.empty((k + 1, 3, 3))
        Rw[0] = np.eye(3)
        for j in range(k):
            Rw[j + 1] = Rw[j] @ memory.rotations[j]
        starts = np.concatenate([[0], np.cumsum(memory.counts)])
        lengths = memory.lengths.copy()
        refined = memory.refined.copy()
        first = lengths.copy()  # a refinement is believed within max_ratio of what came in
        for _ in range(self.passes):
            steps = lengths[:, None] * np.einsum("kij,kj->ki", Rw[:-1], memory.directions)
            c = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
            new = lengths.copy()
            for i in range(k):
                X = memory.points[starts[i] : starts[i + 1]].astype(np.float64)
                if len(X) < self.min_points:
                    continue
                est = self._measure(X @ Rw[i].T, lengths[i], c[i], c[i + 1 :], Rw[i + 1 :], camera_height_m)
                if est is not None and 1 / self.max_ratio < est / first[i] < self.max_ratio:
                    new[i] = est
                    refined[i] = True
            lengths = new
        return RoadMemory(
            memory.rotations,
            memory.directions,
            lengths,
            refined,
            memory.times,
            memory.dts,
            memory.counts,
            memory.points,
        )

    def _measure(
        self,
        W: np.ndarray,
        length: float,
        c_i: np.ndarray,
        c_later: np.ndarray,
        R_later: np.ndarray,
        height: float,
    ) -> float | None:
        """Step i's length from its road points ``W`` (M, 3, world-rotated, baseline units) under later cameras."""
        rel = (c_i + length * W)[None, :, :] - c_later[:, None, :]  # (n, M, 3) metres, world axes
        Q = np.einsum("nji,nmj->nmi", R_later, rel)  # in each later camera
        under = (np.abs(Q[..., 2]) < self.along_m) & (np.abs(Q[..., 0]) < self.across_m)
        counts = under.sum(1)
        cams = np.flatnonzero(counts >= self.min_points)
        if len(cams) == 0:
            return None
        down = R_later[cams, :, 1]  # each camera's down axis, in world axes
        est, weight = [], []
        for n, d in zip(cams, down, strict=True):
            a = _median(W[under[n]] @ d)  # the road under camera n, below it, in step units
            dy = float(d @ (c_later[n] - c_i))  # how far camera n sits below camera i
            if a > 0:
                est.append((height + dy) / a)
                weight.append(counts[n])
        if not est:
            return None
        x, w = np.asarray(est), np.asarray(weight, dtype=np.float64)
        order = np.argsort(x)
        cw = np.cumsum(w[order])
        return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])  # the weighted median

    def prune(self, memory: RoadMemory, last_time: float | None) -> RoadMemory:
        """Drop the steps older than ``keep_s`` before ``last_time``, and all but ``max_steps``."""
        n = max(0, len(memory) - self.max_steps)
        if last_time is not None:
            with np.errstate(invalid="ignore"):
                old = memory.times < last_time - self.keep_s
            n = max(n, int(np.flatnonzero(old)[-1]) + 1 if old.any() else 0)
        return memory.drop_first(n)


def _median(a: np.ndarray) -> float:
    """``np.median`` of a finite 1-d array, without the overhead of its generality: 5 against
    27 microseconds, and a drive's batch asks for thousands (BENCHMARKS §11g)."""
    k = len(a) // 2
    if len(a) % 2:
        return float(np.partition(a, k)[k])
    middle = np.partition(a, (k - 1, k))
    return float((middle[k - 1] + middle[k]) / 2)


__all__ = ["RoadMemory", "UnderCar"]
