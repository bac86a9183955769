"""preparation: how far a sweep's shared preparation is, one row per stage (world, cache,
texts, embeddings): done / total in the stage's unit, when it started, last moved and ended.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "preparation",
        sa.Column("sweep", sa.String(length=100), nullable=False),
        sa.Column("stage", sa.String(length=32), nullable=False),
        sa.Column("unit", sa.String(length=16), nullable=False),
        sa.Column("done", sa.Integer(), nullable=False),
        sa.Column("total", sa.Integer(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(["sweep"], ["sweeps.name"], name=op.f("fk_preparation_sweep_sweeps"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("sweep", "stage", name=op.f("pk_preparation")),
    )


def downgrade() -> None:
    op.drop_table("preparation")
