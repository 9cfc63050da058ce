"""One place that decides how kernels are compiled.

Kernels are ``numba.njit(cache=True, nogil=True)`` so the live loop can run them beside a web server
without holding the GIL. ``REHAB_NO_JIT=1`` runs the same code as plain Python (the reference path used
to test the compiled one, and a debugging aid).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

JIT_ENABLED = os.environ.get("REHAB_NO_JIT", "") not in ("1", "true", "yes")


def kernel(fn: F) -> F:
    """Compile ``fn`` with numba (cached, GIL released); the plain function stays at ``fn.py_func``."""
    if not JIT_ENABLED:
        fn.py_func = fn  # type: ignore[attr-defined]
        return fn
    import numba

    return numba.njit(cache=True, nogil=True, fastmath=False)(fn)  # type: ignore[return-value]
