"""Real databases for tests (throwaway SQLite files and Postgres databases) and row factories.

Postgres is reached through a maintenance URL, ``ATDN_TEST_POSTGRES_URL`` (default: the local
server as user ``postgres``). Every database made here has a random ``atdn_test_`` name and is
dropped by whoever made it, so no test depends on what an earlier run left behind.
"""

from __future__ import annotations

import functools
import os
import uuid
from collections.abc import Sequence

import numpy as np
import psycopg
from psycopg import sql
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from app.db import repositories
from app.db.engine import begin_write
from app.db.models import DriveSession, Map
from app.db.repositories import AppendResult, NewFrame, NewKeyframe

POSTGRES_ADMIN_URL = os.environ.get("ATDN_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
DB_PREFIX = "atdn_test_"


# --------------------------------------------------------------------------- Postgres databases


def _libpq(url: str) -> str:
    """A SQLAlchemy URL as a libpq connection string for psycopg."""
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


def _admin() -> psycopg.Connection:
    return psycopg.connect(_libpq(POSTGRES_ADMIN_URL), autocommit=True, connect_timeout=3)


@functools.cache
def postgres_unavailable_reason() -> str | None:
    """None if the Postgres server answers, else why not (asked once per test run)."""
    try:
        with _admin() as conn:
            conn.execute("SELECT 1")
    except psycopg.Error as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return f"cannot connect to {make_url(POSTGRES_ADMIN_URL).render_as_string()}: {first}"
    return None


def postgres_url(name: str) -> str:
    """The SQLAlchemy URL of database ``name`` on the test server."""
    return make_url(POSTGRES_ADMIN_URL).set(database=name).render_as_string(hide_password=False)


def create_postgres_database(*, template: str | None = None) -> str:
    """A new, empty (or copied from ``template``) database with a random name; returns its name."""
    name = f"{DB_PREFIX}{uuid.uuid4().hex[:12]}"
    query = sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name))
    if template is not None:
        query = sql.SQL("CREATE DATABASE {} TEMPLATE {}").format(sql.Identifier(name), sql.Identifier(template))
    with _admin() as conn:
        conn.execute(query)
    return name


def drop_postgres_database(name: str) -> None:
    """Drop a test database, closing whatever connections are still open to it."""
    if not name.startswith(DB_PREFIX):
        raise ValueError(f"refusing to drop {name!r}: not a test database")
    with _admin() as conn:
        conn.execute(sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name)))


def empty_postgres_database(name: str, tables: Sequence[str]) -> None:
    """Delete every row of ``tables`` (children first) in one transaction; far cheaper than a new database."""
    with psycopg.connect(_libpq(postgres_url(name)), connect_timeout=3) as conn:
        for table in tables:
            conn.execute(sql.SQL("DELETE FROM {}").format(sql.Identifier(table)))


# --------------------------------------------------------------------------- rows


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A random rigid (3, 4) pose: a rotation from a QR decomposition and a translation in metres."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return np.hstack([q, rng.normal(scale=10.0, size=(3, 1))])


def make_map(db: Session, *, name: str | None = None, encoder_version: str = "enc-v1") -> Map:
    """A map with a unique name (flushed, not committed)."""
    return repositories.create_map(
        db, name=name or f"map-{uuid.uuid4().hex[:8]}", encoder_version=encoder_version, description="test"
    )


def make_session(db: Session, *, map_id: int, vehicle_id: str = "car-1") -> DriveSession:
    """A drive session with KITTI-like intrinsics at 416x128 (flushed, not committed)."""
    return repositories.create_session(
        db, map_id=map_id, vehicle_id=vehicle_id, fx=240.0, fy=240.0, cx=208.0, cy=64.0, width=416, height=128
    )


def make_frames(*, start: int, count: int, dim: int = 16, keyframe_every: int = 1, seed: int = 0) -> list[NewFrame]:
    """``count`` frames from index ``start``; every ``keyframe_every``-th one is a keyframe."""
    rng = np.random.default_rng(seed)
    frames = []
    for index in range(start, start + count):
        keyframe = None
        if (index - start) % keyframe_every == 0:
            keyframe = NewKeyframe(
                embedding=rng.normal(size=dim).astype(np.float32),
                image_jpeg=b"\xff\xd8jpeg-" + str(index).encode() + b"\xff\xd9",
            )
        frames.append(NewFrame(index=index, timestamp=0.1 * index, pose=random_pose(rng), keyframe=keyframe))
    return frames


def ingest(
    factory: sessionmaker[Session],
    *,
    session_id: int,
    count: int,
    dim: int = 16,
    keyframe_every: int = 1,
    seed: int = 0,
) -> AppendResult:
    """Append ``count`` frames after the session's last one, the way ingest does, and commit."""
    with factory() as db:
        begin_write(db)
        drive = repositories.get_session(db, session_id=session_id)
        frames = make_frames(start=drive.next_index, count=count, dim=dim, keyframe_every=keyframe_every, seed=seed)
        result = repositories.append_frames(db, session_id=session_id, frames=frames, tail_image=b"tail")
        db.commit()
        return result


def embeddings_of(frames: Sequence[NewFrame]) -> np.ndarray:
    """The embeddings of the keyframes among ``frames``, stacked. Shape: (K, d)."""
    return np.stack([np.asarray(f.keyframe.embedding, dtype=np.float32) for f in frames if f.keyframe is not None])
