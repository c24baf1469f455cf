"""The session's speed track: geometric VO smooths a drive's scale over about a second.

- ``sessions.speed_track``: the recent speed measurements (``models.speed.SpeedTrack``); a
  session that predates it starts a new track at its next batch.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

AUTOINCREMENT = {"sqlite_autoincrement": True}


def upgrade() -> None:
    with op.batch_alter_table("sessions", table_kwargs=AUTOINCREMENT) as batch:
        batch.add_column(sa.Column("speed_track", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("sessions", table_kwargs=AUTOINCREMENT) as batch:
        batch.drop_column("speed_track")
