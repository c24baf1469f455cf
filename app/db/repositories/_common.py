"""What the repository modules share."""

from __future__ import annotations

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
