"""Alembic environment: migrations run on the connection :func:`service.db.migrate` hands in."""
from __future__ import annotations

from alembic import context

from service.db import metadata

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=metadata, render_as_batch=True)
with context.begin_transaction():
    context.run_migrations()
