"""What the repository modules share."""

from __future__ import annotations

from app.core.errors import InvalidInput


def check_text(what: str, value: str, max_len: int) -> None:
    # Postgres would refuse an over-long value with a DataError and SQLite would store it: check
    # here, so that both answer with the same 422.
    if not value or len(value) > max_len:
        raise InvalidInput(f"{what} must be 1 to {max_len} characters, got {len(value)}")
