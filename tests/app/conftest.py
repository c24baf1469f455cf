"""Database fixtures: every test that takes ``db_url`` or ``engine`` runs on SQLite and on Postgres.

- ``db_url``: a fresh, empty database (for the migration tests).
- ``migrated_url`` / ``engine`` / ``session_factory`` / ``db``: an empty database at the head
  revision. SQLite: a copy of a file migrated once per run. Postgres: one database migrated
  once per run and emptied (DELETE, children first) before each test, which costs
  milliseconds where a new database costs a tenth of a second; ids keep growing across
  tests, so no test may assume particular id values.

With no Postgres server the Postgres cases are skipped, saying why; with
``ATDN_REQUIRE_POSTGRES=1`` (as in CI) they fail instead.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.core.config import Settings
from app.db import migrate
from app.db.base import Base
from app.db.engine import make_engine
from app.db.engine import session_factory as make_session_factory
from tests.utils.db import (
    create_postgres_database,
    drop_postgres_database,
    empty_postgres_database,
    make_map,
    make_session,
    postgres_unavailable_reason,
    postgres_url,
)

SQLITE = "sqlite"
POSTGRES = "postgresql"


def _sqlite_url(path: Path) -> str:
    return f"sqlite:///{path}"


@pytest.fixture(params=[SQLITE, POSTGRES])
def backend(request: pytest.FixtureRequest) -> str:
    """The database backend of this test case."""
    name: str = request.param
    if name == POSTGRES:
        reason = postgres_unavailable_reason()
        if reason is not None:
            if Settings().require_postgres:
                pytest.fail(f"ATDN_REQUIRE_POSTGRES is set but {reason}")
            pytest.skip(f"Postgres case skipped: {reason}")
    return name


@pytest.fixture
def db_url(backend: str, tmp_path: Path) -> Iterator[str]:
    """A fresh, empty (unmigrated) database."""
    if backend == SQLITE:
        yield _sqlite_url(tmp_path / "db" / "atdn.sqlite3")
        return
    name = create_postgres_database()
    try:
        yield postgres_url(name)
    finally:
        drop_postgres_database(name)


class _Templates:
    """Databases migrated to head once per run: copied (SQLite) or emptied (Postgres) per test."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.sqlite_file: Path | None = None
        self.postgres_name: str | None = None

    def sqlite(self) -> Path:
        if self.sqlite_file is None:
            path = self.root / "template.sqlite3"
            migrate.upgrade(_sqlite_url(path))
            assert not path.with_name(path.name + "-wal").exists(), "template must be checkpointed"
            self.sqlite_file = path
        return self.sqlite_file

    def postgres(self) -> str:
        if self.postgres_name is None:
            name = create_postgres_database()
            try:
                migrate.upgrade(postgres_url(name))
            except BaseException:
                drop_postgres_database(name)
                raise
            self.postgres_name = name
        return self.postgres_name

    def close(self) -> None:
        if self.postgres_name is not None:
            drop_postgres_database(self.postgres_name)


@pytest.fixture(scope="session")
def _templates(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Templates]:
    templates = _Templates(tmp_path_factory.mktemp("db-templates"))
    try:
        yield templates
    finally:
        templates.close()


@pytest.fixture
def migrated_url(backend: str, tmp_path: Path, _templates: _Templates) -> Iterator[str]:
    """A fresh database at the head revision."""
    if backend == SQLITE:
        path = tmp_path / "db" / "atdn.sqlite3"
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(_templates.sqlite(), path)
        yield _sqlite_url(path)
        return
    name = _templates.postgres()
    empty_postgres_database(name, [t.name for t in reversed(Base.metadata.sorted_tables)])
    yield postgres_url(name)


@pytest.fixture
def engine(migrated_url: str) -> Iterator[Engine]:
    eng = make_engine(migrated_url)
    try:
        yield eng
    finally:
        eng.dispose()


@pytest.fixture
def session_factory(engine: Engine) -> sessionmaker[Session]:
    return make_session_factory(engine)


@pytest.fixture
def db(session_factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session on a fresh migrated database; the test commits what it wants to keep."""
    with session_factory() as session:
        yield session


@pytest.fixture
def empty_session(session_factory: sessionmaker[Session]) -> tuple[int, int]:
    """(map id, session id) of a new map with one session and nothing in it."""
    with session_factory() as db:
        m = make_map(db)
        s = make_session(db, map_id=m.id)
        db.commit()
        return m.id, s.id
