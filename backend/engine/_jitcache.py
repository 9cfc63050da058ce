"""Guard against stale numba caches.

numba's on-disk cache is keyed by the source file of the cached function only: a kernel that calls a
kernel in another module (``rtloop.run_sim`` calls ``core`` and ``control_core``), or freezes another
module's constants (``core`` and ``layout``), keeps running the *old* code after that module changes.
Before the first compiled call we hash every source the loop kernels depend on and, when the hash moved,
drop the numba cache files of the engine, of the backend modules whose kernels use it (``KERNEL_USERS``:
the loop benchmark's probe calls ``core``'s clock), *and* of ``control_core`` (a cached
``control_core`` kernel is exposed the same way: ``joint.py``'s kernels freeze ``cmac.py``'s layout
constants). Seen in practice: a ``control_core`` change left the compiled loop computing with a stale
packed-parameter layout while the Python path was right. The price is one recompile (~30-60 s) after a
``control_core`` change.
"""

from __future__ import annotations

import hashlib
import pathlib

_DONE = False


#: backend modules outside the engine whose kernels call the engine's (``core.clock_ns``, ``core.fence``) or
#: freeze its layout constants: their caches go stale the same way
KERNEL_USERS = ("bench_loop.py", "arms/udp_link.py")


def _sources() -> list[pathlib.Path]:
    here = pathlib.Path(__file__).resolve().parent
    files = [here / "layout.py", here / "core.py", here / "rtloop.py", here / "keep_awake.py"]
    files += [here.parent / f for f in KERNEL_USERS]
    try:
        import control_core

        cc = pathlib.Path(control_core.__file__).resolve().parent
        files += sorted(cc.glob("*.py")) + sorted(cc.glob("controllers/*.py"))
    except Exception:  # pragma: no cover - control_core always importable in this repo
        pass
    return files


def _cache_dirs() -> list[pathlib.Path]:
    here = pathlib.Path(__file__).resolve().parent
    dirs = [here / "__pycache__"]
    dirs += sorted({(here.parent / f).parent / "__pycache__" for f in KERNEL_USERS})
    try:
        import control_core

        cc = pathlib.Path(control_core.__file__).resolve().parent
        dirs += [cc / "__pycache__", cc / "controllers" / "__pycache__"]
    except Exception:  # pragma: no cover
        pass
    return dirs


def ensure_fresh() -> None:
    global _DONE
    if _DONE:
        return
    _DONE = True
    here = pathlib.Path(__file__).resolve().parent
    cache = here / "__pycache__"
    h = hashlib.sha256()
    for f in _sources():
        try:
            h.update(f.name.encode())
            h.update(f.read_bytes())
        except OSError:
            continue
    digest = h.hexdigest()
    stamp = cache / "numba-deps.sha256"
    try:
        if stamp.exists() and stamp.read_text() == digest:
            return
        cache.mkdir(exist_ok=True)
        for d in _cache_dirs():
            for pattern in ("*.nbi", "*.nbc"):
                for p in d.glob(pattern):
                    p.unlink(missing_ok=True)
        stamp.write_text(digest)
    except OSError:  # read-only install: numba then falls back to compiling in memory
        pass
