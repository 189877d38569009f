"""Task records: what a bake, tile or assembly was made from, so that a re-run
skips the outputs that still verify.

A task that finished writes ``DIR/tasks/<name>.json`` after its outputs: the
fingerprint of its inputs (stage content, upstream cloud manifest or tile
bytes, settings, pointsss version), the outputs, and the SHA-256 of each output
file. A re-run with resume on skips the task only when the fingerprint is the
same and every output is there with the recorded bytes; a cloud must also keep
its manifest id and pass every chunk's checksum. A task killed before its
record was written, or whose output was damaged since, is done again.

Both ``pointsss render --resume`` and the farm tasks (``pointsss.farm.task``)
use these records, in the render layout below.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Sequence

from .atomic import write_bytes_atomic
from .errors import PointsssError
from .outputs import TASK_RECORD

TASKS_DIR = "tasks"


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def stage_fingerprint(stage: str) -> str:
    """The content of every layer the stage composes (sublayers, references,
    payloads), as the cloud manifest hashes it; the root file when the stage
    cannot be opened (the task then fails with the reader's own message)."""
    try:
        from .cloud.manifest import stage_hash
        from .scene import open_stage

        return stage_hash(open_stage(stage))
    except Exception:  # noqa: BLE001 - the bake itself reports a bad stage clearly
        p = Path(stage)
        return sha256_file(p) if p.is_file() else stage


def fingerprint(**parts: Any) -> str:
    """One SHA-256 over ``parts`` (JSON) and the pointsss version."""
    from . import __version__

    blob = json.dumps({"pointsss": __version__, **parts}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


class Layout:
    """Where the tasks of one frame write, in the render layout:

        DIR/<pattern> (default <shot>.<frame:04d>.exr, pointsss.naming)   DIR/clouds/<frame>/   DIR/tiles/<frame>/tile.<i>.exr
        DIR/stats/<frame>/*.stats.json     DIR/tasks/<name>.json
    """

    def __init__(self, out_dir: str | Path, stage: str, frame: int, pattern: str | None = None,
                 shot: str | None = None) -> None:
        self.out = Path(out_dir)
        self.frame = frame
        self.stage = stage
        self.pattern, self.shot = pattern, shot
        tag = f"{frame:04d}"
        self.cloud = self.out / "clouds" / tag
        self.tiles = self.out / "tiles" / tag
        self.stats = self.out / "stats" / tag
        self.tasks = self.out / TASKS_DIR

    @property
    def frame_exr(self) -> Path:
        from .naming import frame_path

        return frame_path(self.out, self.stage, self.frame, self.pattern, self.shot)

    def tile(self, i: int) -> Path:
        return self.tiles / f"tile.{i}.exr"

    def tile_stats(self, i: int) -> Path:
        return self.stats / f"tile.{i}.stats.json"

    def record(self, name: str) -> Path:
        return self.tasks / f"{name}.json"

    def bake_record(self) -> Path:
        return self.record(f"bake.{self.frame:04d}")

    def tile_record(self, i: int) -> Path:
        return self.record(f"evaluate.{self.frame:04d}.{i}")

    def assemble_record(self) -> Path:
        return self.record(f"assemble.{self.frame:04d}")


def _file_digests(outputs: Sequence[Path]) -> list[str | None]:
    return [sha256_file(p) if p.is_file() else None for p in outputs]


def load_record(record: Path) -> dict[str, Any] | None:
    """A task record, or None when it is missing or unreadable."""
    try:
        body = json.loads(record.read_text())
    except (OSError, ValueError):
        return None
    return body if isinstance(body, dict) else None


def up_to_date(record: Path, fp: str, outputs: Sequence[Path]) -> bool:
    """True when ``record`` holds fingerprint ``fp`` and every output is there
    with the bytes it had when the record was written (directories: present;
    their content is the caller's to check)."""
    body = load_record(record)
    if body is None or body.get("fingerprint") != fp or not all(p.exists() for p in outputs):
        return False
    digests = body.get("sha256")
    if not isinstance(digests, list) or len(digests) != len(outputs):
        return False
    try:
        return _file_digests(outputs) == digests
    except OSError:
        return False


def record_done(record: Path, fp: str, outputs: Sequence[Path], extra: dict[str, Any] | None = None) -> None:
    """Write the task record, after the outputs (atomically)."""
    body = {"fingerprint": fp, "outputs": [str(p) for p in outputs], "sha256": _file_digests(outputs),
            **(extra or {})}
    write_bytes_atomic(record, (json.dumps(body, indent=2, sort_keys=True) + "\n").encode(), ours=TASK_RECORD)


def cloud_manifest_id(cloud: Path) -> str:
    """The id of the cloud's manifest, once the manifest is valid and every file it lists has its size:
    the checks opening the store makes first, without loading Zarr and numpy."""
    from .cloud.manifest import check_store_files, load_manifest_if_sealed

    manifest = load_manifest_if_sealed(cloud)
    check_store_files(cloud, manifest)
    return str(manifest.get("id", ""))


def cloud_manifest_id_or_none(cloud: Path) -> str | None:
    try:
        return cloud_manifest_id(cloud)
    except (PointsssError, OSError, ValueError):
        return None


def cloud_verifies(cloud: Path, manifest_id: Any) -> bool:
    """The cloud has manifest id ``manifest_id`` and every file it lists has its size and CRC32C
    (without loading Zarr and numpy: a resumed task that skips stays cheap)."""
    from .cloud.manifest import file_crc32c

    try:
        from .cloud.manifest import load_manifest_if_sealed

        manifest = load_manifest_if_sealed(cloud)
        if not manifest_id or str(manifest.get("id", "")) != str(manifest_id) or cloud_manifest_id(cloud) != str(manifest_id):
            return False
        return all(file_crc32c(Path(cloud) / rel) == want.get("crc32c")
                   for rel, want in manifest["store"]["files"].items())
    except (PointsssError, OSError, ValueError, KeyError, TypeError):
        return False


def bake_up_to_date(record: Path, fp: str, cloud: Path, stats: Path) -> bool:
    """A bake is up to date when its record holds ``fp``, its stats are unchanged
    and its cloud is the one the record names and is sound."""
    if not up_to_date(record, fp, [cloud, stats]):
        return False
    body = load_record(record) or {}
    return cloud_verifies(cloud, body.get("manifest_id"))
