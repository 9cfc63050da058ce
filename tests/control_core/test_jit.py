"""control_core._jit: how kernels are compiled, and the borrowed arrays of the compiled loops."""

import math

import numpy as np
import pytest

from control_core._jit import JIT_ENABLED, borrow, kernel


@kernel
def _fill_through_borrowed(a: np.ndarray, value: float) -> float:
    b = borrow(a)
    b[1:] = value  # a view of the borrowed array writes to the same memory
    b[0] = b.shape[0]
    return float(b.sum())


def test_borrowed_array_is_the_callers_memory() -> None:
    a = np.zeros(5)
    total = _fill_through_borrowed(a, 2.5)
    assert a.tolist() == [5.0, 2.5, 2.5, 2.5, 2.5]
    assert total == pytest.approx(15.0)


def test_borrow_keeps_shape_and_strides_of_a_2d_array() -> None:
    @kernel
    def column_sum(m: np.ndarray, j: int) -> float:
        b = borrow(m)
        return float(b[:, j].sum())

    m = np.arange(12.0).reshape(4, 3)
    assert column_sum(m, 1) == m[:, 1].sum()


@pytest.mark.skipif(not JIT_ENABLED, reason="the plain-Python path has nothing to borrow")
def test_borrow_refuses_what_is_not_an_array() -> None:
    from numba.core.errors import TypingError

    @kernel
    def bad(x: float) -> float:
        return borrow(x)  # type: ignore[no-any-return]

    with pytest.raises(TypingError):
        bad(1.0)


@kernel
def _libm_of(x: np.ndarray, out: np.ndarray) -> None:
    for i in range(x.shape[0]):
        out[0, i] = math.exp(x[i])
        out[1, i] = math.log(x[i] + 746.0)
        out[2, i] = math.cos(x[i])
        out[3, i] = math.pow(x[i] + 746.0, 0.37)


@pytest.mark.skipif(not JIT_ENABLED, reason="the plain path calls CPython's math module itself")
def test_compiled_libm_calls_are_the_process_libm_and_give_its_numbers() -> None:
    """_bind_libm: compiled code calls this process's libm directly (not numba's stubs into glibc's
    compatibility wrappers), and its results are the very numbers CPython's math module gives."""
    import ctypes

    import llvmlite.binding as ll

    process = ctypes.CDLL(None)
    for fname in ("exp", "log", "cos", "pow"):
        resolved = ctypes.cast(getattr(process, fname), ctypes.c_void_p).value
        assert ll.address_of_symbol(fname) == resolved, fname
    x = np.linspace(-745.0, 709.0, 40001)
    out = np.empty((4, x.size))
    _libm_of(x, out)
    assert out[0].tolist() == [math.exp(v) for v in x]
    assert out[1].tolist() == [math.log(v + 746.0) for v in x]
    assert out[2].tolist() == [math.cos(v) for v in x]
    assert out[3].tolist() == [math.pow(v + 746.0, 0.37) for v in x]
