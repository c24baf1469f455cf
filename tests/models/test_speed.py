import dataclasses

import numpy as np
import pytest

from models.errors import ConfigError, ShapeError
from models.speed import SpeedSmoother, SpeedTrack

HZ = 10.0


def _drive(seconds: float = 20.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Frame times and true step lengths of a drive that speeds up, cruises and brakes hard."""
    t = np.arange(int(seconds * HZ) + 1) / HZ
    mid = t[:-1] + 0.5 / HZ
    speed = np.interp(mid, [0, 5, 12, 16, 20], [4.0, 12.0, 12.0, 3.0, 3.0])
    return t, speed / HZ


def _smooth_in_batches(smoother: SpeedSmoother, t: np.ndarray, lengths: np.ndarray, measured: np.ndarray, batch: int):
    out, track = np.empty_like(lengths), SpeedTrack.empty()
    for s in range(0, len(lengths), batch):
        e = min(len(lengths), s + batch)
        out[s:e], track = smoother.smooth(track, t[s : e + 1], lengths[s:e], measured[s:e])
    return out, track


def test_smoothing_removes_noise_without_bias_on_ramps_and_weighs_the_net_down():
    t, true = _drive()
    rng = np.random.default_rng(1)
    measured = rng.random(len(true)) > 0.05  # 5 % of the steps saw no road
    noisy = true * np.exp(rng.normal(0.0, 0.06, len(true)))
    noisy[~measured] = true[~measured] * 1.15  # the net's fallback runs long
    noisy[rng.choice(len(true), 6, replace=False)] *= 1.8  # a few gross errors
    out, _ = _smooth_in_batches(SpeedSmoother(), t, noisy, measured, batch=32)
    raw_err = np.abs(np.log(noisy / true))
    err = np.log(out / true)
    assert np.median(np.abs(err)) < 0.4 * np.median(raw_err)
    assert abs(err.mean()) < 0.01  # no lag on the ramps: the fit is a line, not a mean
    # the gross errors and the net's long steps are voted down; only where the acceleration
    # jumps (the kinks of the profile) does the line cut the corner, by up to a fifth
    mid = t[:-1] + 0.5 / HZ
    near_kink = np.min(np.abs(mid[:, None] - np.array([5.0, 12.0, 16.0])[None]), axis=1) < 1.0
    assert np.abs(err[~near_kink]).max() < 0.08
    assert np.abs(err[near_kink]).max() < 0.25


def test_batches_continue_through_the_track_like_one_batch():
    t, true = _drive(seed=2)
    rng = np.random.default_rng(2)
    noisy = true * np.exp(rng.normal(0.0, 0.06, len(true)))
    measured = np.ones(len(true), bool)
    whole, _ = _smooth_in_batches(SpeedSmoother(), t, noisy, measured, batch=len(true))
    pieces, track = _smooth_in_batches(SpeedSmoother(), t, noisy, measured, batch=8)
    # only the look-ahead at each batch's end is lost
    assert np.median(np.abs(np.log(pieces / whole))) < 0.02
    # the track keeps the last second, with the last frame's time
    assert track.last_time == pytest.approx(t[-1])
    assert 0 < track.steps <= HZ + 1 and track.times.min() >= t[-1] - 1.0
    # a fresh start (no track) looks back on nothing: its first steps differ from the continued ones
    cut = 100
    alone, _ = SpeedSmoother().smooth(SpeedTrack.empty(), t[cut : cut + 9], noisy[cut : cut + 8], measured[:8])
    assert not np.allclose(alone, pieces[cut : cut + 8])


def test_track_round_trips_and_rejects_bad_bytes():
    track = SpeedTrack(12.5, np.array([11.6, 11.7]), np.array([9.0, 9.5]), np.array([1.0, 0.05]))
    back = SpeedTrack.from_bytes(track.to_bytes())
    assert back.last_time == 12.5
    np.testing.assert_array_equal(back.speeds, track.speeds)
    np.testing.assert_array_equal(back.weights, track.weights)
    assert SpeedTrack.from_bytes(None).last_time is None and SpeedTrack.from_bytes(None).steps == 0
    assert SpeedTrack.from_bytes(SpeedTrack.empty().to_bytes()).last_time is None
    with pytest.raises(ShapeError, match="1 \\+ 3k float64"):
        SpeedTrack.from_bytes(track.to_bytes()[:-8])
    # a drive's net gain travels with it; a track without one is written as before
    assert track.net_gain is None and back.net_gain is None
    gained = dataclasses.replace(track, net_gain=0.53)
    again = SpeedTrack.from_bytes(gained.to_bytes())
    assert again.net_gain == 0.53 and again.last_time == 12.5 and len(again.road) == 0
    np.testing.assert_array_equal(again.speeds, track.speeds)
    with pytest.raises(ShapeError, match="net gain must be positive"):
        SpeedTrack.from_bytes(dataclasses.replace(track, net_gain=-1.0).to_bytes())
    with pytest.raises(ShapeError, match="cut short"):
        SpeedTrack.from_bytes(gained.to_bytes()[:12])


def test_gaps_and_unknown_times_are_left_as_measured():
    smoother = SpeedSmoother()
    t = np.array([np.nan, 0.1, 0.2, 0.3, 0.4, 5.0, 5.1, 5.1, 5.2])
    lengths = np.array([3.0, 1.0, 1.1, 0.9, 40.0, 1.0, 7.0, 1.0])
    out, track = smoother.smooth(SpeedTrack.empty(), t, lengths, np.ones(8, bool))
    assert out[0] == 3.0  # no time for the first step (the drive's start)
    assert out[4] == 40.0  # a 4.6 s gap is not a step
    assert out[6] == 7.0  # a repeated timestamp
    assert out[2] == pytest.approx(1.0, abs=0.1)  # a normal step is smoothed
    assert track.last_time == pytest.approx(5.2)


def test_a_vehicle_that_stops_stays_stopped():
    """At a stop the road plane measures nothing; the net's near-zero steps must win."""
    t = np.arange(41) / HZ
    lengths = np.r_[np.full(20, 1.0), np.full(20, 0.002)]
    measured = np.r_[np.ones(20, bool), np.zeros(20, bool)]
    out, _ = _smooth_in_batches(SpeedSmoother(), t, lengths, measured, batch=32)
    assert np.all(out[30:] < 0.01)
    assert np.all(out >= 0)


def test_shapes_and_config_are_checked():
    with pytest.raises(ShapeError, match="3 steps need 4 times"):
        SpeedSmoother().smooth(SpeedTrack.empty(), np.arange(3.0), np.ones(3), np.ones(3, bool))
    with pytest.raises(ConfigError, match="fallback_weight"):
        SpeedSmoother(fallback_weight=0.0)
    with pytest.raises(ConfigError, match="positive"):
        SpeedSmoother(half_window_s=0.0)


def test_refused_road_planes_are_admitted_where_the_drive_s_own_speed_agrees():
    """Slowing into a turn, the net runs twice long and its gate refuses the road plane's right
    length; the drive's recent measured speeds admit it. A length that jumps is still refused."""
    t, true = _drive()
    slow = slice(150, 170)  # braking to 3 m/s
    net = true * 2.0
    lengths, measured = true.copy(), np.ones(len(true), bool)
    lengths[slow], measured[slow] = net[slow], False
    refused = np.full(len(true), np.nan)
    refused[slow] = true[slow] * 1.02
    refused[160] = true[160] * 3.0  # a wall at road height, three times the speed
    sm = SpeedSmoother()
    track = SpeedTrack(float(t[150]), t[140:150] + 0.05, true[140:150] * HZ, np.ones(10))
    out, ok = sm.admit(track, t[150:171], lengths[slow], measured[slow], refused[slow], max_ratio=1.6)
    keep = np.arange(20) != 10
    np.testing.assert_allclose(out[keep], true[slow][keep] * 1.02)
    assert ok[keep].all() and not ok[10] and out[10] == net[160]
    # without a measured speed to agree with, nothing is admitted; nor when switched off
    out, ok = sm.admit(SpeedTrack.empty(), t[150:171], lengths[slow], measured[slow], refused[slow], 1.6)
    assert not ok.any() and np.array_equal(out, lengths[slow])
    off = SpeedSmoother(admit_refused=False).admit(track, t[150:171], lengths[slow], measured[slow], refused[slow], 1.6)
    assert not off[1].any()
