"""API keys and what each may do: authentication and authorization, with no HTTP in them.

A key is ``atdn_<prefix>_<secret>``: 8 hex characters shown in listings, then 32 random bytes
(url-safe base64). The database keeps the prefix and the SHA-256 of the whole key, never the
key: with 256 random bits a fast hash cannot be searched, and a slow password hash would cost
every request for nothing. A key is printed once, when it is made.

Roles:

* ``admin`` may do everything.
* ``vehicle`` is scoped to one or more maps. On them it may create sessions, upload, relocalize,
  read and export; nothing else (no new maps, no deletes, no merges or imports, no keys). A map
  outside its scope does not exist for it: 404, and map listings leave it out.

With authentication off (``atdn serve --insecure-dev`` or ``ATDN_AUTH=off``) every request is
an admin; the service says so in its log at start.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from typing import Literal

from sqlalchemy.orm import Session, sessionmaker

from app.core.errors import Forbidden, NotFound, Unauthenticated
from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import ROLE_ADMIN, ROLE_VEHICLE
from app.services.container import Services

_KEY = re.compile(r"^atdn_([0-9a-f]{8})_[A-Za-z0-9_-]{43}$")

Action = Literal["read", "write", "admin"]


@dataclass(frozen=True)
class Principal:
    """Who is asking: the key's id and role, and for a vehicle the maps it may use."""

    key_id: int | None
    role: str
    map_ids: frozenset[int] = frozenset()

    @property
    def is_admin(self) -> bool:
        return self.role == ROLE_ADMIN

    def can_see(self, map_id: int) -> bool:
        return self.is_admin or int(map_id) in self.map_ids


OPEN = Principal(key_id=None, role=ROLE_ADMIN)  # authentication off


def _sha256(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def new_key() -> tuple[str, str]:
    """A fresh key and its prefix."""
    prefix = secrets.token_hex(4)
    return f"atdn_{prefix}_{secrets.token_urlsafe(32)}", prefix


def authenticate(services: Services, *, token: str | None) -> Principal:
    """The principal of a bearer token. Raises Unauthenticated for a missing, malformed,
    unknown or revoked key (one message for all but the missing one: it says nothing of which)."""
    if not token:
        raise Unauthenticated("this service needs an API key: send Authorization: Bearer <key>")
    match = _KEY.match(token)
    if match is None:
        raise Unauthenticated("the API key is not valid")
    with services.sessions() as db:
        record = repo.key_by_prefix(db, prefix=match.group(1))
    if record is None or record.revoked or not hmac.compare_digest(record.key_sha256, _sha256(token)):
        raise Unauthenticated("the API key is not valid")
    return Principal(key_id=record.id, role=record.role, map_ids=record.map_ids)


def authorize(principal: Principal, *, map_id: int | None, action: Action) -> None:
    """Allow or refuse one action. A vehicle never learns of maps outside its scope (NotFound);
    on its own maps it may read and write, not administer (Forbidden)."""
    if principal.is_admin:
        return
    if map_id is not None and not principal.can_see(map_id):
        raise NotFound(f"map {map_id} does not exist")
    if action == "admin" or map_id is None:
        raise Forbidden(f"a {principal.role} key may not do this; it needs an admin key")


def map_of_session(services: Services, *, session_id: int) -> int:
    with services.sessions() as db:
        return int(repo.get_session(db, session_id=session_id).map_id)


def map_of_keyframe(services: Services, *, keyframe_id: int) -> int:
    with services.sessions() as db:
        return int(repo.get_keyframe(db, keyframe_id=keyframe_id).map_id)


# --------------------------------------------------------------------------- keys (the CLI's)


@dataclass(frozen=True)
class NewKey:
    """A key just made: the key itself (shown once) and its stored record."""

    key: str
    record: repo.KeyRecord


def create_key(
    sessions: sessionmaker[Session], *, role: str, map_ids: list[int] | None = None, name: str = ""
) -> NewKey:
    """Make a key (``sessions``: the database's session factory; the keys CLI needs no models)."""
    key, prefix = new_key()
    with sessions() as db:
        begin_write(db)
        record = repo.create_key(
            db, role=role, prefix=prefix, key_sha256=_sha256(key), name=name, map_ids=list(map_ids or [])
        )
        db.commit()
    return NewKey(key, record)


def list_keys(sessions: sessionmaker[Session]) -> list[repo.KeyRecord]:
    with sessions() as db:
        return repo.list_keys(db)


def revoke_key(sessions: sessionmaker[Session], *, key_id: int) -> repo.KeyRecord:
    with sessions() as db:
        begin_write(db)
        record = repo.revoke_key(db, key_id=key_id)
        db.commit()
        return record


__all__ = [
    "OPEN",
    "ROLE_ADMIN",
    "ROLE_VEHICLE",
    "NewKey",
    "Principal",
    "authenticate",
    "authorize",
    "create_key",
    "list_keys",
    "map_of_keyframe",
    "map_of_session",
    "new_key",
    "revoke_key",
]
