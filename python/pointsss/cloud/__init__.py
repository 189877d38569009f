"""Point clouds: the in-memory cloud and tree (pointcloud) and the on-disk store.

The names are imported on first use, so that reading a manifest
(pointsss.cloud.manifest) does not load numpy and the numerical core.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {"ARRAY_NAMES": "pointcloud", "PointCloud": "pointcloud"}

__all__ = ["ARRAY_NAMES", "PointCloud"]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
