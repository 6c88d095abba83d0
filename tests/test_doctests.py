"""Every ``>>>`` example in the docstrings of geomvs and geomvs_models runs and prints what it shows."""

from __future__ import annotations

import doctest
import importlib
import inspect
import pkgutil

import pytest

import geomvs
import geomvs_models


def _module_names() -> list[str]:
    names = []
    for package in (geomvs, geomvs_models):
        names.append(package.__name__)
        names += [info.name for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    return sorted(names)


def _doctests(module) -> list[doctest.DocTest]:
    """The module's doctests, including those of decorated functions.

    ``functools.wraps`` wrappers live in another module's globals, where doctest's own finder skips them.
    """
    finder = doctest.DocTestFinder(exclude_empty=True)
    tests = finder.find(module, module.__name__, globs=dict(vars(module)))
    seen = {test.name for test in tests}
    for name, value in vars(module).items():
        unwrapped = inspect.unwrap(value) if callable(value) else value
        if unwrapped is value or getattr(unwrapped, "__module__", None) != module.__name__:
            continue
        for test in finder.find(unwrapped, f"{module.__name__}.{name}", module=False, globs=dict(vars(module))):
            if test.name not in seen:
                tests.append(test)
    return [test for test in tests if test.examples]


MODULES = _module_names()


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    report: list[str] = []
    for test in _doctests(module):
        runner.run(test, out=report.append)
    assert runner.failures == 0, "".join(report)


def test_the_examples_are_found():
    # the decorated geometry functions carry examples too: they must not be skipped
    found = {test.name for name in MODULES for test in _doctests(importlib.import_module(name))}
    assert "geomvs.cameras.project" in found and "geomvs.regression.winner_take_all" in found
    assert len(found) >= 30
