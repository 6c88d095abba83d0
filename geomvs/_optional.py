"""Optional dependencies: imported where they are used, with an error that names the extra to install.

The core of geomvs needs torch, kornia and numpy alone. File formats, metrics, synthetic scenes and the
command line need more; each lives in an extra of ``pyproject.toml`` (``io``, ``eval``, ``synthetic``,
``all``), so ``import geomvs`` stays light and a missing package says how to get it.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Iterator
from types import ModuleType
from typing import TypeVar

__all__ = ["require", "progress_bar"]

_T = TypeVar("_T")


def require(module: str, *, extra: str, purpose: str) -> ModuleType:
    """Import ``module`` or fail with a message naming the extra that provides it.

    Args:
        module: dotted module name, e.g. ``"scipy.spatial"``.
        extra: the extra of geomvs that installs it, e.g. ``"eval"``.
        purpose: what needs it, e.g. ``"nearest neighbours of point clouds"``.

    Raises:
        ModuleNotFoundError: ``"{package} is needed for {purpose}: pip install 'geomvs[{extra}]'"``.

    >>> require("math", extra="io", purpose="a doctest").sqrt(4.0)
    2.0
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        package = module.split(".")[0]
        raise ModuleNotFoundError(
            f"{package} is needed for {purpose}: pip install 'geomvs[{extra}]'", name=error.name
        ) from error


def progress_bar(iterable: Iterable[_T], *, desc: str, unit: str, disable: bool = False, **options) -> Iterator[_T]:
    """``tqdm(iterable, ...)`` when tqdm is installed (it is in ``geomvs[all]``), else the iterable itself.

    Progress bars are a courtesy of the command line: library calls run the same without tqdm.
    """
    if disable:
        return iter(iterable)
    try:
        from tqdm import tqdm
    except ModuleNotFoundError:
        return iter(iterable)
    return iter(tqdm(iterable, desc=desc, unit=unit, **options))
