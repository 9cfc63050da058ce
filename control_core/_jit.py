"""One place that decides how kernels are compiled.

Kernels are ``numba.njit(cache=True, nogil=True)`` so the live loop can run them beside a web server
without holding the GIL. ``REHAB_NO_JIT=1`` runs the same code as plain Python (the reference path used
to test the compiled one, and a debugging aid).

numba keys its on-disk cache by the source file of each function only, so a kernel that calls kernels
or freezes constants from other modules (``simulate`` calls ``plant`` and ``controllers``) would keep
running old code after those change. Before the first kernel is defined we hash every control_core
source and drop control_core's cache files when the hash moved.

Naming of kernels (the suffix says how a kernel takes its data; the rest of the name says what it
computes, with the paper's equation numbers in its docstring):

``name_k``
    a :func:`kernel`: compiled on its own, callable from Python and from other kernels; it takes whole
    packed parameter arrays (``pp``, ``ev``, ...: the layouts ``P_*``, ``E_*`` of ``pam``, ``elbow`` and
    ``plant``). Where a ``_k`` and an ``_o`` share a name, the ``_k`` is the ``_o`` at offset 0.
``name_o``
    an :func:`inline_kernel` that reads a packed array *at an offset*: ``(..., a, o)`` means the record
    starts at ``a[o]``. Callers pass one big array and an offset instead of a slice, because numba
    reference-counts every view it makes (see :func:`inline_kernel`).
``name_fo``
    an ``_o`` kernel that also takes precomputed factors at an offset, ``(..., f, fo)``: the
    per-period constants (for example ``exp(-k_h/c_h dt)`` of the Maxwell modules) computed once by the
    matching ``*_factors_k`` instead of every call.
``name_sc_o``
    an ``_o`` kernel that returns, beside its twin's results, a quantity derived from the same sine and
    cosine (``kinematics_sc_o``: the sine of gravity's angle, sin(θ + β)), so the trigonometry runs once.
``_name_o``
    the same convention for a module's private helpers.

Every kernel keeps its plain-Python function at ``fn.py_func`` (and runs as plain Python with
``REHAB_NO_JIT=1``); ``tests/control_core/test_pam.py`` and ``test_plant.py`` compare the two paths.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

JIT_ENABLED = os.environ.get("REHAB_NO_JIT", "") not in ("1", "true", "yes")
_PACKAGE = pathlib.Path(__file__).resolve().parent
_checked = False


def _drop_stale_caches() -> None:
    """Remove control_core's numba cache files if any control_core source changed since they were made."""
    global _checked
    if _checked:
        return
    _checked = True
    sources = sorted(_PACKAGE.glob("*.py")) + sorted(_PACKAGE.glob("controllers/*.py"))
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in sources)).hexdigest()
    stamp = _PACKAGE / "__pycache__" / "numba-sources.sha256"
    try:
        if stamp.exists() and stamp.read_text() == digest:
            return
        for pattern in (
            "__pycache__/*.nbi",
            "__pycache__/*.nbc",
            "controllers/__pycache__/*.nbi",
            "controllers/__pycache__/*.nbc",
        ):
            for f in _PACKAGE.glob(pattern):
                f.unlink(missing_ok=True)
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:  # a read-only install: numba then compiles in memory, which is only slower
        pass


def kernel(fn: F) -> F:
    """Compile ``fn`` with numba (cached, GIL released); the plain function stays at ``fn.py_func``."""
    return _compile(fn, {})


def inline_kernel(fn: F) -> F:
    """A small kernel inlined into its callers by numba (``inline="always"``).

    numba reference-counts, with two atomic operations, every array view it makes and every array it
    passes to a call it does not inline; in the plant's and controller's hot paths that was half of a
    simulated period. Hot helpers therefore take the packed array and an offset, and are inlined."""
    return _compile(fn, {"inline": "always"})


def wrapping_kernel(fn: F) -> F:
    """A kernel whose unsigned integer arithmetic wraps around on purpose (a hash). Compiled code wraps
    silently, as C does; numpy's scalars warn on it, so the plain-Python path runs it with overflow
    warnings off (and only it: an overflow anywhere else is still reported there)."""
    if JIT_ENABLED:
        return kernel(fn)
    import numpy as np

    @functools.wraps(fn)
    def wrapped(*args: Any) -> Any:
        with np.errstate(over="ignore"):
            return fn(*args)

    wrapped.py_func = wrapped  # type: ignore[attr-defined]
    return wrapped  # type: ignore[return-value]


def _make_borrow() -> Callable[[Any], Any]:
    if not JIT_ENABLED:
        return lambda a: a
    from numba.core import types
    from numba.extending import intrinsic
    from numba.np.arrayobj import make_array, populate_array

    @intrinsic
    def borrow(typingctx: Any, arr: Any) -> Any:
        if not isinstance(arr, types.Array):
            return None

        def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
            src = make_array(sig.args[0])(context, builder, args[0])
            dst = make_array(sig.return_type)(context, builder)
            populate_array(
                dst, data=src.data, shape=src.shape, strides=src.strides, itemsize=src.itemsize, meminfo=None
            )
            return dst._getvalue()

        return arr(arr), codegen

    return borrow  # type: ignore[return-value]


borrow = _make_borrow()
"""``a = borrow(a)``: the same array with no reference count, for a compiled loop's own arguments.

Inlining (:func:`inline_kernel`) removed the reference counts of calls, but numba still counts an array
every time an inlined helper takes it as an argument or makes a view of it, with two atomic
instructions, and LLVM can prune only the pairs it sees in straight-line code: after inlining, the
closed loop's IR still held 56 increments and 96 decrements (docs/results.md, "Speed"). A borrowed
array has no memory-info pointer, so numba's increments and decrements on it (and on its views)
compile to nothing. It is only safe for an argument, which the caller keeps alive for the whole call,
and only while it does not escape the call (stored or returned). In the plain-Python reference path it
is the identity."""


_libm_bound = False


def _bind_libm() -> None:
    """Point compiled code's libm calls at the C library this process resolves them to.

    numba binds ``exp``, ``cos``, ``log``, … to addresses inside its own helper extension, which was
    linked against an old glibc: each call then goes through that extension's PLT stub, and ``exp``,
    ``log`` and ``pow`` also through glibc's compatibility wrappers (their pre-2.29 versions, which
    check the result for errno and then call the same routine). Measured in one process, alternated:
    16.5 → 15.6 ns an exp, 21.1 → 19.9 ns a cos (docs/results.md, "Speed"). The routines are the same, so
    the numbers are too (tested). Done once, after numba has made its own bindings (it makes them when
    its CPU target starts) and before any kernel is linked."""
    global _libm_bound
    if _libm_bound:
        return
    _libm_bound = True
    import ctypes

    import llvmlite.binding as ll

    try:  # numba's internals: a version that moved them keeps its own bindings (slower, same numbers)
        from numba.core import intrinsics
        from numba.core.registry import cpu_target

        cpu_target.target_context  # noqa: B018 -- starting the target is what makes numba's bindings
    except (ImportError, AttributeError):
        return
    process = ctypes.CDLL(None)  # the symbols as this process's dynamic linker resolves them
    for fname in sorted(intrinsics.INTR_MATH):
        fn = getattr(process, fname, None)
        if fn is not None:
            ll.add_symbol(fname, ctypes.cast(fn, ctypes.c_void_p).value)


def _compile(fn: F, options: dict[str, Any]) -> F:
    if not JIT_ENABLED:
        fn.py_func = fn  # type: ignore[attr-defined]
        return fn
    import numba

    _drop_stale_caches()
    _bind_libm()
    return numba.njit(cache=True, nogil=True, fastmath=False, **options)(fn)  # type: ignore[no-any-return,unused-ignore]
