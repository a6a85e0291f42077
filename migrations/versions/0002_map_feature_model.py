"""maps.feature_model: the model a map's features were extracted with after an adaptation job

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # batch mode: SQLite cannot ALTER a table in place for every change; add_column works, batch keeps it
    # portable.
    with op.batch_alter_table("maps") as batch:
        batch.add_column(sa.Column("feature_model", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("maps") as batch:
        batch.drop_column("feature_model")
