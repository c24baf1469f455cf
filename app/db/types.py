"""Column types and value packing shared by every table.

Poses are stored as 96-byte blobs: 12 little-endian float64, the 3x4 row-major ``T`` of the
KITTI convention. A blob round-trips every bit exactly on SQLite and Postgres (JSON text would
too, through ``repr``, but it is three times larger and needs parsing); a CHECK constraint
keeps its length at 96. Embeddings are float32 little-endian blobs, with their dimension in a
column beside them.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import BigInteger, DateTime, Dialect, Integer, LargeBinary
from sqlalchemy.types import TypeDecorator

from app.core.errors import InvalidInput

PoseArray = npt.NDArray[np.float64]
EmbeddingArray = npt.NDArray[np.float32]

POSE_BYTES = 12 * 8
_POSE_DTYPE = np.dtype("<f8")
_EMBEDDING_DTYPE = np.dtype("<f4")

# 64-bit ids on Postgres; on SQLite only INTEGER PRIMARY KEY aliases the rowid (and autoincrements),
# and SQLite integers are 64-bit anyway.
IdType = BigInteger().with_variant(Integer(), "sqlite")


def pose_to_3x4(pose: npt.ArrayLike) -> PoseArray:
    """A pose given as (3, 4), (12,) or homogeneous (4, 4) -> a float64 (3, 4) copy.

    Raises InvalidInput for any other shape, a (4, 4) whose last row is not [0, 0, 0, 1], or
    non-finite values.
    """
    T = np.asarray(pose, dtype=np.float64)
    if T.shape == (12,):
        T = T.reshape(3, 4)
    elif T.shape == (4, 4):
        if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise InvalidInput(f"pose: a (4, 4) pose must end with the row [0, 0, 0, 1], got {T[3].tolist()}")
        T = T[:3]
    elif T.shape != (3, 4):
        raise InvalidInput(f"pose: expected shape (3, 4), (12,) or (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InvalidInput("pose: values must be finite")
    return np.array(T, dtype=np.float64, copy=True)


def identity_pose() -> PoseArray:
    """The identity as a (3, 4) pose."""
    return np.eye(3, 4, dtype=np.float64)


def pack_pose(pose: npt.ArrayLike) -> bytes:
    """A pose (see ``pose_to_3x4``) -> 96 bytes."""
    return pose_to_3x4(pose).astype(_POSE_DTYPE, copy=False).tobytes()


def unpack_pose(blob: bytes) -> PoseArray:
    """96 bytes -> a writable float64 (3, 4) pose."""
    if len(blob) != POSE_BYTES:
        raise ValueError(f"pose blob: expected {POSE_BYTES} bytes, got {len(blob)}")
    return np.frombuffer(blob, dtype=_POSE_DTYPE).astype(np.float64).reshape(3, 4)


def pack_embedding(embedding: npt.ArrayLike) -> bytes:
    """A float embedding of shape (d,) -> 4·d bytes of little-endian float32.

    Raises InvalidInput unless it is 1-D, non-empty and finite.
    """
    e = np.asarray(embedding)
    if e.ndim != 1 or e.shape[0] == 0:
        raise InvalidInput(f"embedding: expected shape (d,) with d >= 1, got {e.shape}")
    e32 = e.astype(_EMBEDDING_DTYPE, copy=False)
    if not np.all(np.isfinite(e32)):
        raise InvalidInput("embedding: values must be finite float32")
    return e32.tobytes()


def unpack_embedding(blob: bytes, dim: int) -> EmbeddingArray:
    """4·dim bytes -> a writable float32 (dim,) embedding."""
    if len(blob) != 4 * dim:
        raise ValueError(f"embedding blob: expected {4 * dim} bytes for dim {dim}, got {len(blob)}")
    return np.frombuffer(blob, dtype=_EMBEDDING_DTYPE).astype(np.float32)


class PoseType(TypeDecorator[PoseArray]):
    """A 3x4 pose column (see the module docstring); Python values are float64 (3, 4) arrays."""

    impl = LargeBinary
    cache_ok = True

    def process_bind_param(self, value: Any, dialect: Dialect) -> bytes | None:
        return None if value is None else pack_pose(value)

    def process_result_value(self, value: Any, dialect: Dialect) -> PoseArray | None:
        return None if value is None else unpack_pose(bytes(value))

    def compare_values(self, x: Any, y: Any) -> bool:
        # The ORM compares old and new values to detect changes; arrays need an exact elementwise test.
        if x is None or y is None:
            return x is y
        return bool(np.array_equal(np.asarray(x), np.asarray(y)))


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC timestamp on both backends (SQLite drops the zone; it is put back)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: Any, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if not isinstance(value, datetime) or value.tzinfo is None:
            raise ValueError(f"UTCDateTime: expected an aware datetime, got {value!r}")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: Any, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        assert isinstance(value, datetime)
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def utcnow() -> datetime:
    return datetime.now(UTC)
