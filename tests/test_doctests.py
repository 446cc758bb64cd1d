"""The numpydoc ``Examples`` sections of the package's modules run as doctests.

Only modules that hold examples that run are test cases (a module without one, or with only
``+SKIP`` ones, is not a passed test);
``test_modules_with_examples`` keeps their number from falling unnoticed.
"""

import doctest
import importlib
import pkgutil

import pytest

import conecal

_FINDER = doctest.DocTestFinder()
_ALL = sorted(m.name for m in pkgutil.walk_packages(conecal.__path__, "conecal.") if not m.name.endswith("__main__"))


def _n_examples(name: str) -> int:
    """The examples of a module that run (those marked ``+SKIP`` do not)."""
    return sum(1 for t in _FINDER.find(importlib.import_module(name)) for e in t.examples
               if not e.options.get(doctest.SKIP))


MODULES = [name for name in _ALL if _n_examples(name) > 0]


def test_modules_with_examples():
    """At least 30 of the package's modules hold examples (the count when this test was written)."""
    assert len(MODULES) >= 30, f"only {len(MODULES)} of {len(_ALL)} modules hold examples: {MODULES}"


@pytest.mark.parametrize("name", MODULES)
def test_examples(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write a file write it here
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0, f"no example of {name} ran"
    assert result.failed == 0, f"{result.failed} example(s) of {name} failed"
