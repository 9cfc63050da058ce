"""The examples in control_core's docstrings run (doctests), without collecting every module as tests."""

import doctest
import importlib
import pkgutil

import pytest

import control_core

MODULES = sorted(m.name for m in pkgutil.walk_packages(control_core.__path__, "control_core."))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name: str) -> None:
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0, f"{result.failed} of {result.attempted} doctest examples failed in {name}"
