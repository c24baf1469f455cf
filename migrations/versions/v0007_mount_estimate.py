"""Where a session camera's turn comes from, and its estimate from the drive.

- ``sessions.mount_source``: "declared" (the vehicle gave it), "estimated" (read from the
  drive's VO, ``models.mount``), or NULL while a session that declared none has not driven
  enough to tell. Sessions that declared a turn before this revision become "declared"; those
  that declared none stay NULL and are estimated from their next batch on.
- ``sessions.mount_since_index``: for an estimated turn, the first frame index embedded with it.
- ``sessions.mount_pairs``: for an estimated turn, how many frame pairs it is the median of.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-24
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

AUTOINCREMENT = {"sqlite_autoincrement": True}


def upgrade() -> None:
    with op.batch_alter_table("sessions", table_kwargs=AUTOINCREMENT) as batch:
        batch.add_column(sa.Column("mount_source", sa.String(16), nullable=True))
        batch.add_column(sa.Column("mount_since_index", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("mount_pairs", sa.Integer(), nullable=True))
        batch.create_check_constraint(
            "mount_source_known", "mount_source IS NULL OR mount_source IN ('declared', 'estimated')"
        )
    op.execute(
        "UPDATE sessions SET mount_source = 'declared' WHERE mount_yaw_deg IS NOT NULL OR mount_pitch_deg IS NOT NULL"
    )


def downgrade() -> None:
    with op.batch_alter_table("sessions", table_kwargs=AUTOINCREMENT) as batch:
        batch.drop_constraint("mount_source_known", type_="check")
        batch.drop_column("mount_pairs")
        batch.drop_column("mount_since_index")
        batch.drop_column("mount_source")
