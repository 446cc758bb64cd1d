"""Every module's examples run as doctests (the numpydoc ``Examples`` sections)."""

import doctest
import importlib
import pkgutil

import pytest

import conecal

MODULES = sorted(m.name for m in pkgutil.walk_packages(conecal.__path__, "conecal.") if not m.name.endswith("__main__"))


@pytest.mark.parametrize("name", MODULES)
def test_examples(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write a file write it here
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} example(s) of {name} failed"
