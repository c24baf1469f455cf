"""Run the Alembic migrations of ``migrations/`` against a database URL, from code.

The Alembic ``Config`` is built here, pointing at the ``migrations`` package, so that
upgrading works from a checkout and from an installed package alike (no ``alembic.ini``
needed; the one at the repository root is for the ``alembic`` command line).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine
from sqlalchemy.engine import URL

import migrations
from app.db.engine import make_engine


def _migrations_dir() -> Path:
    # ``__path__`` rather than ``__file__``: an editable install may expose the package as a
    # namespace package, which has no ``__file__``.
    for entry in migrations.__path__:
        if (Path(entry) / "env.py").is_file():
            return Path(entry).resolve()
    raise RuntimeError(f"no Alembic env.py in the migrations package ({list(migrations.__path__)})")


MIGRATIONS_DIR = _migrations_dir()

# The key of ``Config.attributes`` under which env.py finds the connection to migrate.
CONNECTION_ATTRIBUTE = "connection"


def alembic_config() -> Config:
    """An Alembic Config for ``migrations/`` (give it a connection in ``attributes`` to run it)."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    return config


@contextmanager
def migration_connection(engine: Engine) -> Iterator[Connection]:
    """A connection to migrate through, outside any transaction.

    On SQLite, foreign keys are off while it is open: batch migrations recreate tables, and
    with ``foreign_keys=ON`` dropping the old copy would cascade-delete the rows that point at
    it. ``PRAGMA foreign_key_check`` runs afterwards and raises if the migration broke a
    reference.
    """
    with engine.connect() as connection:
        sqlite = connection.dialect.name == "sqlite"
        raw = connection.connection.driver_connection if sqlite else None
        if raw is not None:
            raw.execute("PRAGMA foreign_keys = OFF")  # a no-op inside a transaction: sent before BEGIN
        try:
            yield connection
            if raw is not None:
                broken = raw.execute("PRAGMA foreign_key_check").fetchall()
                if broken:
                    raise RuntimeError(f"migration left dangling foreign keys: {broken[:10]}")
        finally:
            if raw is not None:
                raw.execute("PRAGMA foreign_keys = ON")


def upgrade(url: str | URL, revision: str = "head") -> None:
    """Migrate the database at ``url`` up to ``revision``; a no-op when it is there already."""
    _run(url, lambda config: command.upgrade(config, revision))


def downgrade(url: str | URL, revision: str) -> None:
    """Migrate the database at ``url`` down to ``revision`` (``"base"``: drop everything)."""
    _run(url, lambda config: command.downgrade(config, revision))


def current_revision(url: str | URL) -> str | None:
    """The revision the database at ``url`` is at, or None if it was never migrated."""
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


def head_revision() -> str:
    """The newest revision in ``migrations/versions``."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise RuntimeError(f"no migrations found in {MIGRATIONS_DIR}")
    return head


def _run(url: str | URL, action: Callable[[Config], None]) -> None:
    engine = make_engine(url)
    try:
        with migration_connection(engine) as connection:
            config = alembic_config()
            config.attributes[CONNECTION_ATTRIBUTE] = connection
            action(config)
    finally:
        engine.dispose()
