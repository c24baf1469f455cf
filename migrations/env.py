"""Alembic environment: migrates the connection the caller hands over, or the configured database.

``app.db.migrate`` puts a connection into ``config.attributes["connection"]``. From the
``alembic`` command line, the URL comes from ``-x url=...`` or else from the service's
settings (``ATDN_DATABASE_URL`` / ``ATDN_DATA_DIR``); no URL is written down here.
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context
from sqlalchemy import Connection

import app.db.models  # noqa: F401  (registers the tables on the metadata)
from app.core.config import get_settings
from app.db.base import Base
from app.db.engine import make_engine
from app.db.migrate import CONNECTION_ATTRIBUTE, migration_connection

config = context.config
if config.config_file_name is not None:  # the alembic command line; code keeps its own logging
    fileConfig(config.config_file_name, disable_existing_loggers=False)
target_metadata = Base.metadata


def _run(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        # SQLite cannot ALTER most things: batch mode recreates the table instead.
        render_as_batch=connection.dialect.name == "sqlite",
        # With BEGIN emitted by the engine (app.db.engine), SQLite DDL is transactional too,
        # so a failing migration leaves the schema as it was.
        transactional_ddl=True,
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get(CONNECTION_ATTRIBUTE)
    if connection is not None:
        _run(connection)
        return
    url = context.get_x_argument(as_dictionary=True).get("url") or get_settings().effective_database_url
    engine = make_engine(url)
    try:
        with migration_connection(engine) as connection:
            _run(connection)
    finally:
        engine.dispose()


if context.is_offline_mode():
    raise SystemExit("offline (--sql) migrations are not supported: give a database to migrate")
run_migrations_online()
