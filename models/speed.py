"""A drive's speed, smoothed over about a second: the metric scale of geometric VO.

Geometric VO measures each step's metric length from the road plane (``models.epipolar.
ground_scale``). One pair's measurement is noisy: on the held-out route its error has a robust
spread of about 6 % and is almost uncorrelated from one step to the next (BENCHMARKS §8a),
and about one step in a hundred has no road to measure at all and falls back on the net's
length, which runs about 15 % long. A vehicle's speed, though, changes little within a second.
So each step's length is taken from a robust (Cauchy-reweighted) straight-line fit of the
measured speeds within ``half_window_s`` of it, before and after, with the net's fallback
lengths weighted down. That is the classic constant-acceleration prior of a driving odometry,
in its simplest form. Its price: where the acceleration changes abruptly (braking that ends at
once) the line cuts the corner, by up to a fifth of a slow speed for about a second. Measured on
the held-out route in batches of 32 (BENCHMARKS §3 and §8a, with the other windows tried): t_err
1.95 -> 1.47 %, and the map's error after loop closure 3.4 -> 1.8 m.

Batches arrive one at a time, so the fit looks back into the drive's :class:`SpeedTrack` (the
measurements of the last second, which the service keeps with the session) and forward only
as far as the batch reaches. Timestamps give the time axis; a step whose time difference is
not in (0, ``max_step_s``] is left as measured and kept out of the fit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from models.errors import ConfigError, ShapeError
from models.road import RoadMemory

_TRACK_MAGIC = b"ATDNTRK2"  # a track that carries a road memory; an older track is bare floats
_GAIN_MAGIC = b"ATDNTRK3"  # ... and the drive's net gain


@dataclass(frozen=True)
class SpeedTrack:
    """The recent speed measurements of one drive: what the next batch's fit looks back on.

    ``last_time`` is the timestamp of the drive's last frame (None before the first); ``times``
    (K,) the mid-times of its recent steps, ``speeds`` (K,) their measured speeds in m/s and
    ``weights`` (K,) their weights in the fit; ``road`` the drive's recent steps for the road
    under the car (``models.road``); ``net_gain`` the factor that brings the net's speeds to the
    road's on this drive's camera, where it is far from 1 (``models.vo.VisualOdometry._net_gain``;
    None: the net's speeds are taken as they come).
    """

    last_time: float | None
    times: np.ndarray
    speeds: np.ndarray
    weights: np.ndarray
    road: RoadMemory = field(default_factory=RoadMemory.empty)
    net_gain: float | None = None

    @classmethod
    def empty(cls, last_time: float | None = None) -> SpeedTrack:
        z = np.zeros(0)
        return cls(last_time, z, z.copy(), z.copy())

    @property
    def steps(self) -> int:
        """How many steps it holds (not ``len``: a track with a time and no step is still a track)."""
        return len(self.times)

    def to_bytes(self) -> bytes:
        """little-endian float64: last_time (NaN for none), then (time, speed, weight) per entry.

        With a road memory: ``_TRACK_MAGIC``, the length of those floats' bytes (int64), the
        floats, then the memory's own bytes. With a net gain: ``_GAIN_MAGIC``, the gain (float64),
        then the rest as with a road memory (the memory may be empty).
        """
        head = np.array([np.nan if self.last_time is None else self.last_time])
        body = np.stack([self.times, self.speeds, self.weights], 1).ravel()
        floats = np.concatenate([head, body]).astype("<f8").tobytes()
        if self.net_gain is not None:
            gain = np.array([self.net_gain], dtype="<f8").tobytes()
            rest = np.array([len(floats)], dtype="<i8").tobytes() + floats + self.road.to_bytes()
            return _GAIN_MAGIC + gain + rest
        if not len(self.road):
            return floats
        return _TRACK_MAGIC + np.array([len(floats)], dtype="<i8").tobytes() + floats + self.road.to_bytes()

    @classmethod
    def from_bytes(cls, data: bytes | None) -> SpeedTrack:
        """The track :meth:`to_bytes` wrote; an empty track for None (a session before any)."""
        if not data:
            return cls.empty()
        if data.startswith(_GAIN_MAGIC):
            cut = len(_GAIN_MAGIC) + 8
            if len(data) < cut:
                raise ShapeError(f"a speed track with a net gain is cut short ({len(data)} bytes)")
            gain = float(np.frombuffer(data[len(_GAIN_MAGIC) : cut], dtype="<f8")[0])
            if not (np.isfinite(gain) and gain > 0):
                raise ShapeError(f"a speed track's net gain must be positive, got {gain}")
            rest = cls.from_bytes(_TRACK_MAGIC + data[cut:])
            return dataclasses.replace(rest, net_gain=gain)
        if data.startswith(_TRACK_MAGIC):
            cut = len(_TRACK_MAGIC) + 8
            n = int(np.frombuffer(data[len(_TRACK_MAGIC) : cut], dtype="<i8")[0]) if len(data) >= cut else -1
            if n < 8 or cut + n > len(data):
                raise ShapeError(f"a speed track with a road memory is cut short ({len(data)} bytes)")
            bare = cls.from_bytes(data[cut : cut + n])
            return dataclasses.replace(bare, road=RoadMemory.from_bytes(data[cut + n :]))
        if len(data) % 8 or (len(data) // 8 - 1) % 3:
            raise ShapeError(f"a speed track is 1 + 3k float64 values, got {len(data)} bytes")
        v = np.frombuffer(data, dtype="<f8").astype(np.float64)
        last = None if np.isnan(v[0]) else float(v[0])
        rows = v[1:].reshape(-1, 3)
        return cls(last, rows[:, 0].copy(), rows[:, 1].copy(), rows[:, 2].copy())


@dataclass(frozen=True)
class SpeedSmoother:
    """How step lengths are smoothed (see the module doc)."""

    half_window_s: float = 1.0
    # a step the net measured (no road seen): it runs about 15 % long, so it only decides where
    # the road plane measured nothing nearby, as when the vehicle stands still
    fallback_weight: float = 0.05
    max_step_s: float = 1.0  # a longer time difference is a gap in the drive, not a step
    iterations: int = 5
    # a road-plane length the net's gate refused is taken where the drive's own speed agrees (:meth:`admit`)
    admit_refused: bool = True

    def __post_init__(self) -> None:
        if not self.half_window_s > 0 or not self.max_step_s > 0:
            raise ConfigError("half_window_s and max_step_s must be positive")
        if not 0 < self.fallback_weight <= 1:
            raise ConfigError(f"fallback_weight must be in (0, 1], got {self.fallback_weight}")

    def smooth(
        self,
        track: SpeedTrack,
        times: np.ndarray,
        lengths: np.ndarray,
        measured: np.ndarray,
    ) -> tuple[np.ndarray, SpeedTrack]:
        """Smoothed step lengths (B,) and the track to keep for the next batch.

        ``times`` (B + 1,): the timestamps of the batch's frames with the frame before its first
        step first (NaN when unknown, as at a drive's start); ``lengths`` (B,) each step's
        measured metric length; ``measured`` (B,) bool: whether it came from the road plane
        (else the net, weighted down).
        """
        times = np.asarray(times, dtype=np.float64)
        lengths = np.asarray(lengths, dtype=np.float64)
        measured = np.asarray(measured, dtype=bool)
        if times.shape != (len(lengths) + 1,) or measured.shape != lengths.shape:
            raise ShapeError(
                f"SpeedSmoother: {len(lengths)} steps need {len(lengths) + 1} times and {len(lengths)} flags, "
                f"got {times.shape} and {measured.shape}"
            )
        dt = np.diff(times)
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(dt) & (dt > 0) & (dt <= self.max_step_s) & np.isfinite(lengths)
        mid = times[:-1] + 0.5 * dt
        speed = np.where(valid, lengths / np.where(valid, dt, 1.0), np.nan)
        weight = np.where(measured, 1.0, self.fallback_weight)

        t_all = np.concatenate([track.times, mid[valid]])
        v_all = np.concatenate([track.speeds, speed[valid]])
        w_all = np.concatenate([track.weights, weight[valid]])
        out = lengths.copy()
        for i in np.flatnonzero(valid):
            near = np.abs(t_all - mid[i]) <= self.half_window_s
            if int(near.sum()) >= 3:
                out[i] = max(0.0, self._fit(t_all[near] - mid[i], v_all[near], w_all[near])) * dt[i]

        last = float(times[-1]) if np.isfinite(times[-1]) else None
        keep = np.isfinite(t_all)
        if last is not None:
            keep &= t_all >= last - self.half_window_s
        new = SpeedTrack(last, t_all[keep], v_all[keep], w_all[keep])
        return out, new

    def admit(
        self,
        track: SpeedTrack,
        times: np.ndarray,
        lengths: np.ndarray,
        measured: np.ndarray,
        refused: np.ndarray,
        max_ratio: float,
        recent: int = 5,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Road-plane lengths the net's gate refused, admitted where the drive's own speed agrees.

        Geometric VO believes a road-plane length only within ``max_ratio`` of the net's
        (``models.vo.EssentialGate``), which guards against a wall taken for the road. But the
        net runs long, twice the true length when the car slows into a turn, and there it
        refuses the right length for its own. A vehicle's speed does not jump, so a refused
        length (``refused`` (B,), NaN where none) within ``max_ratio`` of the median of the
        drive's last ``recent`` measured speeds is taken as measured. Returns the lengths and
        ``measured`` flags; ``times`` (B + 1,) as for :meth:`smooth`.
        """
        lengths, measured = lengths.copy(), measured.copy()
        if not self.admit_refused:
            return lengths, measured
        dt = np.diff(np.asarray(times, dtype=np.float64))
        speeds = list(track.speeds[track.weights >= 1.0][-recent:])
        for i in range(len(lengths)):
            ok_dt = bool(np.isfinite(dt[i]) and 0 < dt[i] <= self.max_step_s)
            if not measured[i] and ok_dt and np.isfinite(refused[i]) and refused[i] > 0 and speeds:
                expected = float(np.median(speeds[-recent:])) * dt[i]
                if expected > 0 and 1 / max_ratio < refused[i] / expected < max_ratio:
                    lengths[i], measured[i] = refused[i], True
            if measured[i] and ok_dt:
                speeds.append(lengths[i] / dt[i])
        return lengths, measured

    def _fit(self, x: np.ndarray, y: np.ndarray, prior: np.ndarray) -> float:
        """The intercept at x = 0 of a Cauchy-reweighted weighted straight-line fit of y on x."""
        floor = 0.01 * float(np.median(np.abs(y))) + 1e-3  # a robust spread of 1 % at the least
        w = prior
        value = float(np.average(y, weights=w))
        for _ in range(self.iterations):
            s0, s1, s2 = w.sum(), (w * x).sum(), (w * x * x).sum()
            t0, t1 = (w * y).sum(), (w * x * y).sum()
            det = s0 * s2 - s1 * s1
            if det > 1e-12 * max(s0 * s2, 1e-300):
                value = (s2 * t0 - s1 * t1) / det
                slope = (s0 * t1 - s1 * t0) / det
            else:  # all at one time: a weighted mean
                value, slope = t0 / s0, 0.0
            r = y - value - slope * x
            s = max(1.4826 * float(np.median(np.abs(r))), floor)
            w = prior / (1.0 + (r / (2.0 * s)) ** 2)
        return float(value)


__all__ = ["SpeedSmoother", "SpeedTrack"]
