"""A covering index for the keyframe counts that every index load and catch-up checks.

- ``ix_keyframes_map_encoder``: (map_id, encoder_version, embedding_dim, id). The count,
  largest id and dim of a map's keyframes of one encoder (``keyframe_stats``,
  ``count_keyframes``) are then read from the index alone, without the rows, whose JPEGs
  make a 100k-keyframe map 1.6 GB: 3 s of a service's start-up with such a map
  (bench.cost_curves).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index("ix_keyframes_map_encoder", "keyframes", ["map_id", "encoder_version", "embedding_dim", "id"])


def downgrade() -> None:
    op.drop_index("ix_keyframes_map_encoder", table_name="keyframes")
