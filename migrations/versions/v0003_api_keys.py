"""API keys with roles, the maps a vehicle key is scoped to; a heartbeat on idempotency claims.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

ID = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
TIMESTAMP = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "api_keys",
        sa.Column("id", ID, primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("role", sa.String(16), nullable=False),
        sa.Column("prefix", sa.String(16), nullable=False),
        sa.Column("key_sha256", sa.String(64), nullable=False),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.Column("revoked_at", TIMESTAMP, nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_api_keys"),
        sa.UniqueConstraint("prefix", name="uq_api_keys_prefix"),
        sa.CheckConstraint("role IN ('admin', 'vehicle')", name="ck_api_keys_role_known"),
        sqlite_autoincrement=True,
    )
    op.create_table(
        "api_key_maps",
        sa.Column("key_id", ID, nullable=False),
        sa.Column("map_id", ID, nullable=False),
        sa.PrimaryKeyConstraint("key_id", "map_id", name="pk_api_key_maps"),
        sa.ForeignKeyConstraint(
            ["key_id"], ["api_keys.id"], name="fk_api_key_maps_key_id_api_keys", ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(["map_id"], ["maps.id"], name="fk_api_key_maps_map_id_maps", ondelete="CASCADE"),
    )
    op.create_index("ix_api_key_maps_map_id", "api_key_maps", ["map_id"])
    with op.batch_alter_table("idempotency_records", table_kwargs={"sqlite_autoincrement": True}) as batch:
        batch.add_column(sa.Column("heartbeat_at", TIMESTAMP, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("idempotency_records", table_kwargs={"sqlite_autoincrement": True}) as batch:
        batch.drop_column("heartbeat_at")
    op.drop_index("ix_api_key_maps_map_id", table_name="api_key_maps")
    op.drop_table("api_key_maps")
    op.drop_table("api_keys")
