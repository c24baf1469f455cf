"""A session camera's mounting rotation: how it is turned on its car.

- ``sessions.mount_yaw_deg`` and ``sessions.mount_pitch_deg``: the camera's yaw (to the right)
  and pitch (up) against the car's straight ahead; NULL for a camera that looks straight ahead,
  as every session before this revision is taken to. The encoder sees each keyframe turned back
  by them (``models.views.to_camera``).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-24
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

AUTOINCREMENT = {"sqlite_autoincrement": True}


def upgrade() -> None:
    with op.batch_alter_table("sessions", table_kwargs=AUTOINCREMENT) as batch:
        batch.add_column(sa.Column("mount_yaw_deg", sa.Double(), nullable=True))
        batch.add_column(sa.Column("mount_pitch_deg", sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("sessions", table_kwargs=AUTOINCREMENT) as batch:
        batch.drop_column("mount_pitch_deg")
        batch.drop_column("mount_yaw_deg")
