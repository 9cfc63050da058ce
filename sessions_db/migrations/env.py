"""Alembic environment.

* From the server and ``rehab db``: the migrations run on a connection handed over by
  :func:`sessions_db.db.upgrade` (``config.attributes["connection"]``).
* From ``alembic`` itself (``alembic current``, ``alembic history``, ``alembic upgrade head`` in the
  checkout, with its ``alembic.ini``): the database is ``sqlalchemy.url`` when the ini gives one, else
  ``REHAB_DATABASE_URL``, else the SQLite file of ``REHAB_DATA_DIR`` (default ``data``), as the server
  finds it.
* Offline (``alembic upgrade head --sql``, ``rehab db upgrade --sql``): the SQL is printed, for a DBA to
  review or apply.
"""

from __future__ import annotations

import os
from pathlib import Path

from alembic import context

from sessions_db.db import make_engine, normalise_url
from sessions_db.models import Base

config = context.config
target_metadata = Base.metadata


def database_url() -> str:
    url = config.get_main_option("sqlalchemy.url")
    if url:
        return normalise_url(url)
    if os.environ.get("REHAB_DATABASE_URL"):
        return normalise_url(os.environ["REHAB_DATABASE_URL"])
    data_dir = Path(os.environ.get("REHAB_DATA_DIR") or "data")
    return f"sqlite:///{(data_dir / 'rehab.sqlite3').resolve()}"


def run_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()
        return
    engine = make_engine(database_url(), pool_size=1, max_overflow=0)
    try:
        with engine.connect() as conn:
            context.configure(connection=conn, target_metadata=target_metadata, render_as_batch=True)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


def run_offline() -> None:
    context.configure(
        url=database_url(), target_metadata=target_metadata, literal_binds=True, render_as_batch=True
    )
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
