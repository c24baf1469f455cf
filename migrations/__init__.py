"""Alembic migrations of the service's database; run them with ``app.db.migrate.upgrade(url)``."""
