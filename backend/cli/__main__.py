"""``python -m backend.cli``: the ``rehab`` command."""

from backend.cli import main

raise SystemExit(main())
