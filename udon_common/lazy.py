"""Heavy libraries that only some inputs need, declared at a module's top and imported at first use.

``trimesh = lazy("trimesh")`` at the top of a module reads as the import it stands for; the library is imported
(``importlib.import_module``) when an attribute is first read, so an agent mapping the synthetic room does not
load trimesh for a ground-truth mesh it never opens, nor scipy's rotations for a TUM reader it never builds.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any


class LazyModule:
    """Stands for the module ``name``; every attribute read is passed to the module, imported the first time."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attr: str) -> Any:
        if self._module is None:
            self._module = importlib.import_module(self._name)
        return getattr(self._module, attr)

    def __repr__(self) -> str:
        return f"<lazy module {self._name!r} ({'imported' if self._module else 'not imported yet'})>"


def lazy(name: str) -> Any:
    """A stand-in for ``import name`` that imports it when one of its attributes is first read."""
    return LazyModule(name)
