"""Alembic revisions, oldest first by ``down_revision``; each file is frozen once released."""
