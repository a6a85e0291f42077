"""Alembic environment: the service schema (app.storage.db.Base.metadata), URL from the settings.

Run through ``lidar-reloc db upgrade`` (also done at service start-up) or plain ``alembic upgrade head``
from the repository root. A connection handed in through ``config.attributes["connection"]`` is used as
is (the service passes its own engine so SQLite gets WAL and the busy timeout).
"""

from __future__ import annotations

from alembic import context

from app.settings import load_settings
from app.storage.db import Base, make_engine

config = context.config
target_metadata = Base.metadata


def _url() -> str:
    return config.get_main_option("sqlalchemy.url") or load_settings().resolved_database_url


def run_migrations_offline() -> None:
    context.configure(url=_url(), target_metadata=target_metadata, literal_binds=True, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def _run_with(connection) -> None:
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run_with(connection)
        return
    engine = make_engine(_url())
    with engine.connect() as connection:
        _run_with(connection)
    engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
