"""The street cross-section and the material ids of a rendered pixel.

A ground point is classified by its distance ``d`` (metres) to the nearest road centreline and
by the arc length ``s`` of that centreline. The car drives on the centreline, in the middle
lane of a three-lane road::

    |d|:  0 ....... 1.8 (dashed lane line) ....... 5.15 (solid edge line) .. 5.5 | curb | 5.75
          sidewalk (paving) ......................................... 8.35 | edging | 8.5  grass

The coverage functions box-filter every stripe over the pixel's footprint, so thin lines fade
smoothly with distance instead of flickering (flicker would corrupt the optical flow).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

Array = np.ndarray


class Material(IntEnum):
    """What a pixel shows; ``RenderResult.material`` holds these ids as uint8."""

    SKY = 0
    ROAD = 1
    MARKING = 2
    SIDEWALK = 3
    CURB = 4
    GRASS = 5
    BUILDING = 6
    CAR = 7
    POLE = 8
    TREE = 9
    PERSON = 10  # pedestrians of the ``traffic`` condition


ROAD_HALF_WIDTH_M = 5.5
LANE_LINE_OFFSET_M = 1.8
LANE_LINE_HALF_WIDTH_M = 0.06
EDGE_LINE_OFFSET_M = 5.15
EDGE_LINE_HALF_WIDTH_M = 0.075
CURB_OUTER_M = 5.75
SIDEWALK_OUTER_M = 8.5
EDGING_INNER_M = 8.35
DASH_LENGTH_M = 3.0
DASH_PERIOD_M = 9.0

# Where the ground texture switches class; each switch hides under an opaque stripe (curb, edging).
ROAD_TEXTURE_LIMIT_M = 0.5 * (ROAD_HALF_WIDTH_M + CURB_OUTER_M)
GRASS_TEXTURE_LIMIT_M = 0.5 * (EDGING_INNER_M + SIDEWALK_OUTER_M)

# Clearances used by object placement (and checked by the tests).
MIN_OBJECT_CLEARANCE_M = 3.5
BUILDING_CLEARANCE_M = SIDEWALK_OUTER_M + 0.5


def band_coverage(x: Array, lo: float, hi: float, footprint: Array) -> Array:
    """Fraction of the box [x - fp/2, x + fp/2] that lies in the band [lo, hi] (all in metres)."""
    half = 0.5 * footprint
    overlap = np.minimum(x + half, hi) - np.maximum(x - half, lo)
    return np.clip(overlap / footprint, 0.0, 1.0)


def _dash_integral(s: Array) -> Array:
    """Integral of the periodic dash indicator (1 on [0, DASH_LENGTH) of each period) from 0 to s."""
    period = np.floor(s / DASH_PERIOD_M)
    return period * DASH_LENGTH_M + np.minimum(s - period * DASH_PERIOD_M, DASH_LENGTH_M)


def dash_coverage(s: Array, footprint: Array) -> Array:
    """Box-filtered dash pattern along the arc length ``s`` (exact for a box footprint)."""
    half = 0.5 * footprint
    return np.clip((_dash_integral(s + half) - _dash_integral(s - half)) / footprint, 0.0, 1.0)


def paint_coverage(d: Array, s: Array, junction: Array, fp_d: Array, fp_s: Array) -> Array:
    """Coverage in [0, 1] of white road paint at ground points.

    ``d`` is the unsigned distance to the centreline, ``s`` its arc length, ``junction`` in [0, 1]
    fades the paint out inside junctions, ``fp_d``/``fp_s`` are the footprint extents (metres)
    across and along the road. All arrays share one shape.
    """
    fp_d = np.maximum(fp_d, 1e-3)
    lane = band_coverage(
        d, LANE_LINE_OFFSET_M - LANE_LINE_HALF_WIDTH_M, LANE_LINE_OFFSET_M + LANE_LINE_HALF_WIDTH_M, fp_d
    )
    lane *= dash_coverage(s, np.maximum(fp_s, 1e-3))
    edge = band_coverage(
        d, EDGE_LINE_OFFSET_M - EDGE_LINE_HALF_WIDTH_M, EDGE_LINE_OFFSET_M + EDGE_LINE_HALF_WIDTH_M, fp_d
    )
    return (lane + edge) * (1.0 - junction)


def curb_coverage(d: Array, fp_d: Array) -> Array:
    return band_coverage(d, ROAD_HALF_WIDTH_M, CURB_OUTER_M, np.maximum(fp_d, 1e-3))


def edging_coverage(d: Array, fp_d: Array) -> Array:
    return band_coverage(d, EDGING_INNER_M, SIDEWALK_OUTER_M, np.maximum(fp_d, 1e-3))


def ground_material(d: Array, s: Array, junction: Array) -> Array:
    """Point-sampled ground material (uint8 ``Material`` ids) at distance ``d`` and arc length ``s``."""
    tiny = np.full(np.shape(d), 1e-3)
    out = np.full(np.shape(d), Material.GRASS, dtype=np.uint8)
    out[d < SIDEWALK_OUTER_M] = Material.SIDEWALK
    out[d < CURB_OUTER_M] = Material.CURB
    out[d < ROAD_HALF_WIDTH_M] = Material.ROAD
    out[paint_coverage(d, s, junction, tiny, tiny) > 0.5] = Material.MARKING
    return out
