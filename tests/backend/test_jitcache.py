"""The stale-cache guard (backend.engine._jitcache) covers every backend module that compiles kernels."""

from __future__ import annotations

import pathlib

from backend.engine import _jitcache

BACKEND = pathlib.Path(_jitcache.__file__).resolve().parent.parent


def test_every_backend_module_with_kernels_is_hashed_and_its_cache_dropped_when_the_engine_changes() -> None:
    compiled = {
        p.resolve() for p in BACKEND.rglob("*.py") if "@jit" in p.read_text() or "njit(" in p.read_text()
    }
    assert compiled, "no kernels found: the scan is wrong"
    assert compiled <= set(_jitcache._sources())
    assert {p.parent / "__pycache__" for p in compiled} <= set(_jitcache._cache_dirs())
