"""Keyframe selection: which frames of a drive become the map (§3.1, §3.3: the mapper is
trained "on the chosen keyframes").

A frame becomes a keyframe when, measured from the last keyframe,

* the camera has moved at least ``min_translation_m``, or
* it has turned at least ``min_rotation_deg`` (a car turning on the spot changes the view
  completely while barely moving), or
* optionally, its embedding has moved at least ``max_embedding_distance`` (the view changed
  for another reason: an occluder, a new street opening up).

The first frame is always a keyframe. Selection is greedy and deterministic, so the batch
form :func:`select_keyframes` and the incremental :class:`KeyframeSelector` (which the
service feeds upload batch by upload batch, across restarts) give identical indices; the
batch form is in fact the incremental one fed in one chunk.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from models.errors import ConfigError, ShapeError
from models.geometry import rotation_angle


@dataclass(frozen=True)
class KeyframeConfig:
    min_translation_m: float = 1.5
    min_rotation_deg: float = 5.0
    # None switches the embedding criterion off; embeddings are then ignored
    max_embedding_distance: float | None = None

    def __post_init__(self) -> None:
        if not self.min_translation_m > 0 or not self.min_rotation_deg > 0:
            raise ConfigError(
                f"keyframe thresholds must be positive, got {self.min_translation_m} m, {self.min_rotation_deg} deg"
            )
        if self.max_embedding_distance is not None and not self.max_embedding_distance > 0:
            raise ConfigError(f"max_embedding_distance must be positive or None, got {self.max_embedding_distance}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> KeyframeConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ConfigError(f"unknown KeyframeConfig fields {sorted(unknown)}")
        return cls(**d)


def _check_inputs(poses: np.ndarray, embeddings: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ShapeError(f"keyframe selection: expected poses (N, 4, 4), got {poses.shape}")
    if embeddings is None:
        return poses, None
    emb = np.asarray(embeddings, dtype=np.float32)
    if emb.ndim != 2 or len(emb) != len(poses):
        raise ShapeError(f"keyframe selection: expected embeddings (N={len(poses)}, D), got {emb.shape}")
    return poses, emb


class KeyframeSelector:
    """Incremental keyframe selection with a small, serialisable state.

    ``update`` takes the next chunk of frames and returns the *global* indices (counting
    every frame ever fed) of the new keyframes in it. ``state()`` is a JSON-able dict
    (config, frames seen, last keyframe pose and embedding) and ``from_state`` restores it,
    so feeding frames in any chunking, with or without a restart in between, selects the
    same keyframes as :func:`select_keyframes` on all of them at once (given the same
    embeddings: a chunk fed without embeddings skips the embedding criterion, and a
    keyframe chosen in it has no embedding to compare the next frames against).
    """

    def __init__(self, conf: KeyframeConfig | None = None) -> None:
        self.conf = conf or KeyframeConfig()
        self.frames_seen = 0
        self.keyframes_selected = 0
        self.last_pose: np.ndarray | None = None
        self.last_embedding: np.ndarray | None = None

    def _is_keyframe(self, pose: np.ndarray, emb: np.ndarray | None) -> bool:
        if self.last_pose is None:
            return True
        if np.linalg.norm(pose[:3, 3] - self.last_pose[:3, 3]) >= self.conf.min_translation_m:
            return True
        R_rel = self.last_pose[:3, :3].T @ pose[:3, :3]
        if math.degrees(float(rotation_angle(R_rel))) >= self.conf.min_rotation_deg:
            return True
        thr = self.conf.max_embedding_distance
        if thr is not None and emb is not None and self.last_embedding is not None:
            if emb.shape != self.last_embedding.shape:
                raise ShapeError(
                    f"keyframe selection: embedding of size {emb.shape[0]}, but the last keyframe's has "
                    f"{self.last_embedding.shape[0]}"
                )
            return float(np.linalg.norm(emb - self.last_embedding)) >= thr
        return False

    def update(self, poses: np.ndarray, embeddings: np.ndarray | None = None) -> np.ndarray:
        """Feed the next M frames; returns the global indices of those that become keyframes.

        Shape:
            - poses: (M, 4, 4) T_world_camera
            - embeddings: (M, D) or None
            - output: (K,) int64, ascending, each in [frames_seen, frames_seen + M)
        """
        poses, emb = _check_inputs(poses, embeddings)
        use_emb = emb is not None and self.conf.max_embedding_distance is not None
        picked: list[int] = []
        for k in range(len(poses)):
            e = emb[k] if use_emb and emb is not None else None
            if self._is_keyframe(poses[k], e):
                picked.append(self.frames_seen + k)
                self.last_pose = poses[k].copy()
                # keep the keyframe's embedding only when it is used, so the state stays small
                self.last_embedding = e.copy() if e is not None else None
        self.frames_seen += len(poses)
        self.keyframes_selected += len(picked)
        return np.asarray(picked, dtype=np.int64)

    def state(self) -> dict[str, Any]:
        """A JSON-able snapshot; floats survive a JSON round trip exactly."""
        return {
            "config": self.conf.to_dict(),
            "frames_seen": self.frames_seen,
            "keyframes_selected": self.keyframes_selected,
            "last_pose": None if self.last_pose is None else self.last_pose.tolist(),
            "last_embedding": None if self.last_embedding is None else self.last_embedding.tolist(),
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> KeyframeSelector:
        """Rebuild a selector from :meth:`state` output."""
        try:
            sel = cls(KeyframeConfig.from_dict(state["config"]))
            sel.frames_seen = int(state["frames_seen"])
            sel.keyframes_selected = int(state["keyframes_selected"])
            pose, emb = state["last_pose"], state["last_embedding"]
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"not a KeyframeSelector state: {exc!r}") from None
        if pose is not None:
            sel.last_pose = np.asarray(pose, dtype=np.float64)
            if sel.last_pose.shape != (4, 4):
                raise ShapeError(f"KeyframeSelector state: last_pose must be (4, 4), got {sel.last_pose.shape}")
        if emb is not None:
            sel.last_embedding = np.asarray(emb, dtype=np.float32)
        return sel


def select_keyframes(
    poses: np.ndarray, embeddings: np.ndarray | None = None, conf: KeyframeConfig | None = None
) -> np.ndarray:
    """Indices of the keyframes of one drive; the first frame is always one.

    Shape:
        - poses: (N, 4, 4) T_world_camera (ground truth or VO)
        - embeddings: (N, D) or None (used only when ``conf.max_embedding_distance`` is set)
        - output: (K,) int64, ascending, starting with 0 when N > 0
    """
    return KeyframeSelector(conf).update(poses, embeddings)
