"""A package's public names loaded on first use (PEP 562): a script's ``--help`` and its
argument refusals answer before the heavy modules behind those names (JAX, MJX) load."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping


def module_getattr(package: str, table: Mapping[str, str]) -> Callable[[str], object]:
    """The ``__getattr__`` of ``package``: each name of ``table`` (name -> its module) is
    imported from its module when first asked for; any other name is an AttributeError."""

    def __getattr__(name: str):
        if name not in table:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(table[name]), name)

    return __getattr__
