"""Guard against stale numba caches.

numba's on-disk cache is keyed by the source file of the cached function only: a kernel that calls a
kernel in another module (``rtloop.run_sim`` calls ``core`` and ``control_core``), or freezes another
module's constants (``core`` and ``layout``), keeps running the *old* code after that module changes.
Before the first compiled call we hash every source the loop kernels depend on and drop the engine's cache
files when the hash moved.
"""

from __future__ import annotations

import hashlib
import pathlib

_DONE = False


def _sources() -> list[pathlib.Path]:
    here = pathlib.Path(__file__).resolve().parent
    files = [here / "layout.py", here / "core.py", here / "rtloop.py"]
    try:
        import control_core

        cc = pathlib.Path(control_core.__file__).resolve().parent
        files += sorted(cc.glob("*.py")) + sorted(cc.glob("controllers/*.py"))
    except Exception:  # pragma: no cover - control_core always importable in this repo
        pass
    return files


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
        for pattern in ("core.*.nbi", "core.*.nbc", "rtloop.*.nbi", "rtloop.*.nbc"):
            for p in cache.glob(pattern):
                p.unlink(missing_ok=True)
        stamp.write_text(digest)
    except OSError:  # read-only install: numba then falls back to compiling in memory
        pass
