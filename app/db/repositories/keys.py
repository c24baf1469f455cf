"""API keys: create (hashed), find by prefix, list, revoke; the maps a vehicle key may use."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.errors import InvalidInput, NotFound
from app.db.models import NAME_LEN, ROLE_ADMIN, ROLE_VEHICLE, ApiKey, ApiKeyMap, Map
from app.db.repositories._common import check_id
from app.db.types import utcnow


@dataclass(frozen=True)
class KeyRecord:
    """A stored key as the service reads it: never the key itself."""

    id: int
    name: str
    role: str
    prefix: str
    key_sha256: str
    revoked: bool
    map_ids: frozenset[int]


def _record(row: ApiKey, maps: Sequence[int]) -> KeyRecord:
    return KeyRecord(
        row.id, row.name, row.role, row.prefix, row.key_sha256, row.revoked_at is not None, frozenset(maps)
    )


def create_key(
    session: Session, *, role: str, prefix: str, key_sha256: str, name: str = "", map_ids: Sequence[int] = ()
) -> KeyRecord:
    """Store a key's hash with its role (and, for a vehicle, its maps: each must exist)."""
    if role not in (ROLE_ADMIN, ROLE_VEHICLE):
        raise InvalidInput(f"role must be {ROLE_ADMIN!r} or {ROLE_VEHICLE!r}, got {role!r}")
    if len(name) > NAME_LEN:
        raise InvalidInput(f"key name must be at most {NAME_LEN} characters")
    if role == ROLE_ADMIN and map_ids:
        raise InvalidInput("an admin key is not scoped to maps; leave out --map")
    if role == ROLE_VEHICLE and not map_ids:
        raise InvalidInput("a vehicle key needs at least one map it may use (--map ID)")
    known = set(session.scalars(select(Map.id).where(Map.id.in_([check_id("map", m) for m in map_ids]))))
    missing = sorted({int(m) for m in map_ids} - known)
    if missing:
        raise NotFound(f"map {missing[0]} does not exist")
    row = ApiKey(name=name, role=role, prefix=prefix, key_sha256=key_sha256)
    session.add(row)
    session.flush()
    session.add_all([ApiKeyMap(key_id=row.id, map_id=int(m)) for m in sorted(known)])
    session.flush()
    return _record(row, sorted(known))


def key_by_prefix(session: Session, *, prefix: str) -> KeyRecord | None:
    row = session.scalars(select(ApiKey).where(ApiKey.prefix == prefix)).one_or_none()
    if row is None:
        return None
    maps = list(session.scalars(select(ApiKeyMap.map_id).where(ApiKeyMap.key_id == row.id)))
    return _record(row, maps)


def list_keys(session: Session) -> list[KeyRecord]:
    rows = list(session.scalars(select(ApiKey).order_by(ApiKey.id)))
    grants: dict[int, list[int]] = {}
    for key_id, map_id in session.execute(select(ApiKeyMap.key_id, ApiKeyMap.map_id)):
        grants.setdefault(int(key_id), []).append(int(map_id))
    return [_record(r, grants.get(r.id, [])) for r in rows]


def revoke_key(session: Session, *, key_id: int) -> KeyRecord:
    row = session.get(ApiKey, check_id("API key", key_id))
    if row is None:
        raise NotFound(f"API key {key_id} does not exist")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        session.flush()
    maps = list(session.scalars(select(ApiKeyMap.map_id).where(ApiKeyMap.key_id == row.id)))
    return _record(row, maps)
