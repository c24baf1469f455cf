"""Synthetic driving sequences: a street world around a route, rendered on the CPU.

This stands in for KITTI images (there are none here): the VO and mapping networks train and
the tests and demo run on what it renders. Layout, one step per module:

    street.py       Material ids and the road cross-section (lanes, curb, sidewalk, verge)
    ground.py       the deduplicated centreline, the height field and the street fields
    tiles.py        texture tiles: scikit-image photographs, tinted; baked facades, car panels
    textures.py     the mip-mapped atlas and its anisotropic trilinear sampler
    objects.py      buildings, parked cars, street lights, trees, placed clear of the route
    conditions.py   Condition (time of day, weather, season, traffic) and its named presets;
                    CameraRig (another lane, camera yaw, pitch, height, field of view)
    traffic.py      a condition's traffic: parked cars moved or gone, moving cars, pedestrians
    world.py        World.build(route_poses, seed, condition=...): all of the above, plus sun and sky
    effects.py      a condition's per-pixel effects: snow, wet streets, lights after dark, rain, twigs
    render.py       Renderer(world, intrinsics).render(T_world_camera, time_s=) -> RenderResult
    routes.py       make_procedural_route(seed, frames): street-grid drives at 10 Hz
    photometric.py  exposure changes, white balance, vignetting and sensor noise
    generate.py     generate_sequence(...): the KITTI layout on disk (``atdn synth``)

Imports are lazy: ``from models.data.synth import World`` loads only what it needs.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Material": "street",
    "World": "world",
    "Renderer": "render",
    "RenderResult": "render",
    "make_procedural_route": "routes",
    "make_procedural_drive": "routes",
    "PhotometricModel": "photometric",
    "generate_sequence": "generate",
    "Condition": "conditions",
    "CONDITIONS": "conditions",
    "CameraRig": "conditions",
    "get_condition": "conditions",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
