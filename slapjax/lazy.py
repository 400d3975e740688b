"""Packages whose names load their module on first use (PEP 562's module `__getattr__`).

A package that must stay cheap to import (`slapjax.clip`, `slapjax.online`,
`slapjax.export`: their users may want one JAX-free module of it, or none of JAX) keeps a
literal `_LAZY = {name: module}` table, which tests/test_layers.py reads as import edges,
and hands it here:

    _LAZY = {"Adapter": "slapjax.online.adapter", ...}
    __getattr__, __dir__ = lazy.attach(__name__, _LAZY)

Standard library only, so that importing it costs nothing.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping


def attach(
    package: str, table: Mapping[str, str], *, submodules: bool = False
) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """(`__getattr__`, `__dir__`) for `package`, whose names `table` maps to their module.

    A name loads its module on first use and is then stored in the package, so it is
    found directly from then on. With `submodules`, the last component of every module
    in `table` (`slapjax.clip.model` -> `model`) is an attribute too, the submodule.
    """
    namespace = vars(sys.modules[package])
    subs = sorted({m.rpartition(".")[2] for m in table.values()}) if submodules else []

    def __getattr__(name: str):
        if name in table:
            value = getattr(importlib.import_module(table[name]), name)
            namespace[name] = value
            return value
        if name in subs:
            return importlib.import_module(f"{package}.{name}")
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*namespace, *table, *subs})

    return __getattr__, __dir__
