"""The clinical data layer (docs/data.md): SQLAlchemy 2 models, Alembic migrations, data functions.

``db`` (engine, pragmas, migrations, session factories), ``models``, ``limits`` (engineering caps, LIM-4),
``audit`` (append-only log, LOG-1..3), ``clinicians``, ``patients``, ``plans``, ``schedule``, ``runs``,
``progression``, ``outcomes`` (run ends, crash recovery), ``session_metrics``, ``telemetry`` (the ``rt1``
encoding) and ``writer`` (the telemetry writer thread). Data functions take a ``Session`` and never open one.
"""
