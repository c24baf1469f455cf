"""What the repository modules share."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from app.core.errors import InvalidInput, NotFound

# ids are 64-bit signed in both databases; anything outside cannot name a row
MAX_ID = 2**63 - 1


def check_text(what: str, value: str, max_len: int) -> None:
    # Postgres would refuse an over-long value with a DataError and SQLite would store it: check
    # here, so that both answer with the same 422.
    if not value or len(value) > max_len:
        raise InvalidInput(f"{what} must be 1 to {max_len} characters, got {len(value)}")


def check_id(what: str, value: int) -> int:
    """``value`` if it can be an id; NotFound otherwise (an id past int64 names nothing, and the
    database driver would fail on it rather than find nothing)."""
    if not 0 <= int(value) <= MAX_ID:
        raise NotFound(f"{what} {value} does not exist")
    return int(value)


def column(rows: Sequence[Any], i: int, dtype: type = np.int64, *, none: Any = None) -> npt.NDArray[Any]:
    """Column ``i`` of result rows as a (N,) array; a NULL becomes ``none`` (when given)."""
    values = (r[i] if none is None or r[i] is not None else none for r in rows)
    return np.fromiter(values, dtype=dtype, count=len(rows))


def pose_column(rows: Sequence[Any], i: int) -> npt.NDArray[np.float64]:
    """Column ``i`` of result rows, each a stored (3, 4) pose, as a (N, 3, 4) array."""
    return np.stack([r[i] for r in rows]) if rows else np.zeros((0, 3, 4))
