"""Idempotency-Key records: claim, replay, complete, release."""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import delete, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.errors import (
    Conflict,
    IdempotencyInFlight,
    IdempotencyMismatch,
)
from app.db.models import (
    IDEMPOTENCY_COMPLETED,
    IDEMPOTENCY_IN_FLIGHT,
    KEY_LEN,
    IdempotencyRecord,
)
from app.db.repositories._common import check_text
from app.db.types import (
    utcnow,
)


def idempotency_get(session: Session, *, scope: str, key: str) -> IdempotencyRecord | None:
    """The record of (scope, key), if any."""
    return session.scalars(
        select(IdempotencyRecord)
        .where(IdempotencyRecord.scope == scope, IdempotencyRecord.key == key)
        .execution_options(populate_existing=True)
    ).one_or_none()


def idempotency_begin(
    session: Session, *, scope: str, key: str, request_hash: str, stale_after: timedelta | None = None
) -> IdempotencyRecord:
    """Claim (scope, key) for a request, or return the completed record to replay.

    - New key: an ``in_flight`` record is created and returned. Commit it before doing the
      work, so that concurrent requests with the key see it.
    - Completed with the same ``request_hash``: that record is returned (``status ==
      "completed"``); the caller replays ``status_code`` and ``response_json``.
    - Another ``request_hash``: IdempotencyMismatch (422).
    - Still in flight: IdempotencyInFlight (409), unless its last heartbeat (or, without one,
      its start) is more than ``stale_after`` ago: its process died, and the claim is taken
      over and returned.
    """
    check_text("idempotency scope", scope, KEY_LEN)
    check_text("idempotency key", key, KEY_LEN)
    record = IdempotencyRecord(scope=scope, key=key, request_hash=request_hash, status=IDEMPOTENCY_IN_FLIGHT)
    try:
        with session.begin_nested():
            session.add(record)
        return record
    except IntegrityError:
        pass
    existing = idempotency_get(session, scope=scope, key=key)
    if existing is None:  # deleted (released) between our insert and this read: the caller may retry
        raise IdempotencyInFlight(f"idempotency key {key!r} is being processed; retry")
    if existing.request_hash != request_hash:
        raise IdempotencyMismatch(f"idempotency key {key!r} was used with a different request")
    if existing.status == IDEMPOTENCY_COMPLETED:
        return existing
    if stale_after is not None:
        now = utcnow()
        taken = session.execute(
            update(IdempotencyRecord)
            .where(
                IdempotencyRecord.id == existing.id,
                IdempotencyRecord.status == IDEMPOTENCY_IN_FLIGHT,
                func.coalesce(IdempotencyRecord.heartbeat_at, IdempotencyRecord.created_at) < now - stale_after,
            )
            .values(heartbeat_at=now)
            .execution_options(synchronize_session=False)
        )
        if taken.rowcount == 1:  # type: ignore[attr-defined]
            session.refresh(existing)
            return existing
    raise IdempotencyInFlight(f"a request with idempotency key {key!r} is still in flight")


def idempotency_heartbeat(session: Session, *, record_id: int) -> bool:
    """Renew an in-flight claim (its request still runs); False if it is no longer in flight."""
    done = session.execute(
        update(IdempotencyRecord)
        .where(IdempotencyRecord.id == record_id, IdempotencyRecord.status == IDEMPOTENCY_IN_FLIGHT)
        .values(heartbeat_at=utcnow())
        .execution_options(synchronize_session=False)
    )
    return bool(done.rowcount == 1)  # type: ignore[attr-defined]


def idempotency_complete(
    session: Session, *, record: IdempotencyRecord, status_code: int, response_json: str
) -> IdempotencyRecord:
    """Store the response of a claimed request; do it in the transaction of the work itself."""
    if record.status != IDEMPOTENCY_IN_FLIGHT:
        raise Conflict(f"idempotency record {record.id} is already {record.status}")
    record.status = IDEMPOTENCY_COMPLETED
    record.status_code = status_code
    record.response_json = response_json
    record.completed_at = utcnow()
    session.flush()
    return record


def idempotency_release(session: Session, *, record: IdempotencyRecord) -> None:
    """Forget an in-flight claim whose request failed, so that the client may retry the key."""
    session.execute(
        delete(IdempotencyRecord)
        .where(IdempotencyRecord.id == record.id, IdempotencyRecord.status == IDEMPOTENCY_IN_FLIGHT)
        .execution_options(synchronize_session=False)
    )


def idempotency_purge(session: Session, *, older_than: timedelta) -> int:
    """Delete the records a client can no longer replay: completed more than ``older_than``
    ago, or in flight with no heartbeat for as long (their requests died). Returns how many."""
    cutoff = utcnow() - older_than
    done = session.execute(
        delete(IdempotencyRecord)
        .where(
            ((IdempotencyRecord.status == IDEMPOTENCY_COMPLETED) & (IdempotencyRecord.completed_at < cutoff))
            | (
                (IdempotencyRecord.status == IDEMPOTENCY_IN_FLIGHT)
                & (func.coalesce(IdempotencyRecord.heartbeat_at, IdempotencyRecord.created_at) < cutoff)
            )
        )
        .execution_options(synchronize_session=False)
    )
    return int(done.rowcount or 0)  # type: ignore[attr-defined]
