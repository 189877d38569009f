"""Point clouds: the in-memory cloud and tree (pointcloud) and the on-disk store.

The names are imported on first use, so that reading a manifest
(pointsss.cloud.manifest) does not load numpy and the numerical core.
"""

from __future__ import annotations

from .._lazy import lazy_names

_LAZY = {"ARRAY_NAMES": "pointcloud", "PointCloud": "pointcloud"}

__all__ = ["ARRAY_NAMES", "PointCloud"]


__getattr__, __dir__ = lazy_names(__name__, _LAZY, __all__)
