"""Package exports whose modules load on first use, so that building the CLI's parser (and `cnos --help`)
imports no torch: heavy modules load only when a command runs."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(package: str, exports: dict[str, str]) -> Callable[[str], Any]:
    """Package `package`'s `__getattr__` that gives each name of `exports` (name -> module) from its module."""

    def get(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(exports[name]), name)

    return get
