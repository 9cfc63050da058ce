"""control_core._jit: how kernels are compiled, and the borrowed arrays of the compiled loops."""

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
