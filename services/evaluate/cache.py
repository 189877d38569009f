"""A bounded LRU of opened clouds and their integrators, for EvaluatePoints."""

from __future__ import annotations

import collections
import os
import threading
from pathlib import Path
from typing import Any

from pointsss.errors import CloudError, InputError

DEFAULT_CAPACITY = 4


class CloudCache:
    """Keeps the last ``capacity`` clouds loaded, keyed by path and manifest id."""

    def __init__(self, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise InputError(f"cloud cache capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self._lock = threading.Lock()
        self._entries: "collections.OrderedDict[tuple[str, float], dict[str, Any]]" = collections.OrderedDict()
        self.loads = 0

    def _key(self, path: Path) -> tuple[str, float]:
        try:
            stamp = max((p.stat().st_mtime_ns for p in [path, *path.glob("*.json")]), default=0)
        except FileNotFoundError:
            stamp = 0
        return str(path), float(stamp)

    def get(self, path: Path, source: str | None = None) -> dict[str, Any]:
        """``{"cloud", "manifest", "profiles": {group id: profile}, "integrators": {}}``.

        ``source``: where to read the cloud ``path`` from when it is not cached (a path
        through a folder the caller holds open)."""
        key = self._key(path)
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                return entry
        entry = self._open(Path(source) if source else path)
        with self._lock:
            self._entries[key] = entry
            self._entries.move_to_end(key)
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
            self.loads += 1
        return entry

    def __len__(self) -> int:
        return len(self._entries)

    @staticmethod
    def _open(path: Path) -> dict[str, Any]:
        from pointsss.cloud.store import open_cloud
        from pointsss.profiles import profile_from_dict

        if not os.path.exists(path):
            from pointsss.errors import NotFoundError

            raise NotFoundError(f"cloud {path} does not exist: bake it first (pointsss bake)")
        store = open_cloud(str(path))
        manifest = dict(store.manifest)
        cloud = store.load()
        profiles: dict[int, Any] = {}
        for group in manifest.get("groups", []):
            if group.get("profile"):
                profiles[int(group["id"])] = profile_from_dict(group["profile"])
        if not profiles:
            raise CloudError(f"cloud {path} records no group profiles in its manifest: re-bake it")
        return {"cloud": cloud, "manifest": manifest, "profiles": profiles, "integrators": {},
                "lock": threading.Lock()}
