"""The PointCloud.1 manifest: what a cloud store holds, for which stage and frame.

A manifest is a JSON object (``CLOUD/manifest.json``) validated by
``schemas/pointcloud.schema.json``. Its ``id`` is a content hash: the SHA-256 of
the canonical JSON of everything except ``id``, ``created`` and ``timings``, so
two bakes of the same stage, frame and settings that give the same bytes get
the same id, and an evaluation can tell a stale cloud from a current one.

The stage is identified by its path as given and by ``stage.hash``, a hash of
every layer the stage composed (root layer, sublayers, references and
payloads, as the resolver found them) and of every file its images depend on
besides (texture maps with each UDIM tile, light maps, MaterialX includes:
pointsss.scene.inputs), so editing or repainting any of them is detected.
``stage.layers`` and ``stage.inputs`` list each with its own hash, so that a
stale cloud's message names the file that changed.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import stat
import threading
import time
from pathlib import Path
from typing import Any

from ..errors import CloudError, InputError, NotFoundError
from ..schema import validate

SCHEMA = "PointCloud.1"
MANIFEST_NAME = "manifest.json"

# A manifest that claims more than this is refused before anything is allocated:
# 2^32 points is ~100 GiB in memory, far beyond any one frame's cloud.
MAX_POINTS = 2**32
MAX_CHUNKS = 2**24
MAX_GROUPS = 2**20
# manifest.json itself is small; a huge one is hostile or broken
MAX_MANIFEST_BYTES = 64 * 2**20

#: the store layout this pointsss writes and reads (manifest ``store.version``; stores of the first
#: layout have none). 2: no chunk trees on disk (a load rebuilds them), normals as octahedral codes
STORE_VERSION = 2

# keys that do not take part in the content hash
_UNHASHED = ("id", "created", "timings")


def _canonical(record: dict[str, Any]) -> bytes:
    body = {k: v for k, v in record.items() if k not in _UNHASHED}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def manifest_id(record: dict[str, Any]) -> str:
    """Content hash of a manifest (hex SHA-256, ignoring id, created and timings)."""
    return hashlib.sha256(_canonical(record)).hexdigest()


def stage_layers(stage: Any) -> list[dict[str, str]]:
    """Every layer a Usd.Stage composed, with a SHA-256 of its content.

    File layers are hashed from the bytes on disk (their resolved path);
    anonymous and in-memory layers from their exported text, except the
    stand-ins pointsss builds for .mtlx documents (and the layers naming them),
    which are hashed from the files they stand in for. The session layer
    is left out: it is not part of the shot.
    """
    from pointsss.scene.mtlx import stand_in_origin

    session = stage.GetSessionLayer()
    out = []
    for layer in stage.GetUsedLayers():
        if session is not None and layer.identifier == session.identifier:
            continue
        origin = stand_in_origin(layer)  # an in-memory stand-in for a .mtlx or a layer naming one
        real = origin or layer.realPath
        h = hashlib.sha256()
        if real and os.path.isfile(real):
            with open(real, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        else:
            h.update(layer.ExportToString().encode())
        name = origin or (layer.identifier if not layer.anonymous else "anon")
        out.append({"identifier": name, "hash": h.hexdigest()})
    out.sort(key=lambda d: (d["identifier"], d["hash"]))
    return out


#: a file's digest is reused while its (device, inode, size, mtime, ctime) stay the same, but only
#: when its ctime was this much older than the moment it was hashed: a write within the file
#: system's timestamp granularity of the hash could leave every stamp as it was ("racy" stamps)
RACY_MARGIN_NS = 2_000_000_000
_DIGESTS: dict[str, tuple[tuple[int, ...], str]] = {}
_DIGESTS_LOCK = threading.Lock()
_DIGEST_ENTRIES = 65536


def _stamp(st: os.stat_result) -> tuple[int, ...]:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def file_digest(path: str) -> str | None:
    """BLAKE2b (hex) of the file at ``path``, streamed, or None when it is not a regular file
    that can be read (missing, a folder, a FIFO: the reader that uses it says why)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode):
        return None
    stamp = _stamp(st)
    with _DIGESTS_LOCK:
        known = _DIGESTS.get(path)
    if known is not None and known[0] == stamp:
        return known[1]
    began = time.time_ns()
    try:
        with open(path, "rb") as fh:
            digest = hashlib.file_digest(fh, "blake2b").hexdigest()
        after = _stamp(os.stat(path))  # a file written while it was read is hashed again next time
    except OSError:
        return None
    if after == stamp and stamp[4] < began - RACY_MARGIN_NS:
        with _DIGESTS_LOCK:
            if len(_DIGESTS) >= _DIGEST_ENTRIES:
                _DIGESTS.clear()
            _DIGESTS[path] = (stamp, digest)
    return digest


def stage_inputs(stage: Any) -> list[dict[str, Any]]:
    """Every texture, light texture and MaterialX include of the stage (pointsss.scene.inputs) with
    a BLAKE2b of its content (``hash`` None: no readable file there)."""
    from pointsss.scene.inputs import stage_input_files

    return [{"kind": f.kind, "prim": f.prim, "file": f.file, "path": f.path,
             "hash": file_digest(f.path) if f.path else None} for f in stage_input_files(stage)]


def combined_hash(layers: list[dict[str, Any]], inputs: list[dict[str, Any]]) -> str:
    """One SHA-256 over the layers' content hashes and, when there are any, the input files' (by
    kind, file name and content, so that moving the shot to another folder keeps it)."""
    h = hashlib.sha256()
    for entry in layers:
        h.update(entry["hash"].encode())
    for entry in sorted(inputs, key=lambda e: (e["kind"], os.path.basename(e["file"]), str(e["hash"]))):
        h.update(f"\0{entry['kind']}\0{os.path.basename(entry['file'])}\0{entry['hash']}".encode())
    return h.hexdigest()


def stage_identity(stage: Any) -> dict[str, Any]:
    """``{"hash", "layers", "inputs"}``: the manifest's record of the stage's content."""
    layers, inputs = stage_layers(stage), stage_inputs(stage)
    return {"hash": combined_hash(layers, inputs), "layers": layers, "inputs": inputs}


def stage_hash(stage: Any) -> str:
    """The stage's content hash: every layer, as resolved, and every file of stage_inputs."""
    return stage_identity(stage)["hash"]


def _by_file(entries: Any) -> dict[tuple[str, str], dict[str, Any]]:
    return {(str(e.get("kind")), str(e.get("file"))): e for e in entries or []}


def vanished_inputs(recorded: dict[str, Any], now: dict[str, Any]) -> list[dict[str, Any]]:
    """The input files of a manifest's ``stage`` record that were read at the bake and have no
    readable file now (a UDIM tile deleted since included)."""
    has = _by_file(now.get("inputs"))
    out = []
    for key, old in _by_file(recorded.get("inputs")).items():
        new = has.get(key)
        if old.get("hash") is not None and (new.get("hash") is None if new else file_digest(old["path"]) is None):
            out.append(old)
    return out


def identity_changes(recorded: dict[str, Any], now: dict[str, Any], limit: int = 3) -> list[str]:
    """What differs between a manifest's ``stage`` record and the stage's identity now, as phrases
    naming each file (the first ``limit``, then a count)."""
    out: list[str] = []
    if "inputs" not in recorded and now.get("inputs"):
        out.append("it was baked by a pointsss that did not record the stage's texture files")
    was = {("layer", str(e["identifier"])): e for e in recorded.get("layers") or []}
    has = {("layer", str(e["identifier"])): e for e in now.get("layers") or []}
    if "inputs" in recorded:
        was.update(_by_file(recorded["inputs"]))
        has.update(_by_file(now.get("inputs")))
    for key in sorted(set(was) | set(has)):
        old, new = was.get(key), has.get(key)
        entry = new or old
        name = f"{key[0]} {entry.get('path') or key[1]}" + (f" (of {entry['prim']})" if "prim" in entry else "")
        if old is None:
            out.append(f"{name} is new since the bake")
        elif new is None:
            out.append(f"{name} is no longer used")
        elif old.get("hash") != new.get("hash"):
            out.append(f"{name} " + ("is missing now" if new.get("hash") is None else "changed since the bake"))
    if len(out) > limit:
        out = out[:limit] + [f"{len(out) - limit} more files"]
    return out


def new_manifest(*, stage_path: str = "", stage_hash: str | None = None, frame: float = 0.0,
                 time_code: float | None = None, meters_per_unit: float = 1.0,
                 groups: list[dict[str, Any]] | None = None, settings: dict[str, Any] | None = None,
                 timings: dict[str, float] | None = None, skipped: list[dict[str, str]] | None = None) -> dict[str, Any]:
    """A manifest without its store section; ``write_cloud`` completes it."""
    from .. import __version__

    return {
        "schema": SCHEMA,
        "stage": {"path": str(stage_path), "hash": stage_hash},
        "frame": float(frame),
        "time_code": float(frame if time_code is None else time_code),
        "units": {"meters_per_unit": float(meters_per_unit)},
        "groups": list(groups or []),
        "settings": dict(settings or {}),
        "software": {"pointsss": __version__},
        "timings": dict(timings or {}),
        "skipped": list(skipped or []),
    }


def finish_manifest(record: dict[str, Any]) -> dict[str, Any]:
    """Stamp ``created`` and ``id``, validate, and return the record."""
    rec = json.loads(json.dumps(record, default=_jsonable))
    rec["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    rec["id"] = manifest_id(rec)
    validate_manifest(rec, what="cloud manifest")
    return rec


def _jsonable(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot store {type(o).__name__} in a cloud manifest")


def validate_manifest(record: Any, *, what: str = "cloud manifest") -> None:
    """Schema check, then the sanity limits the schema cannot express."""
    try:
        validate(record, "PointCloud", what=what)
    except InputError as err:
        raise CloudError(str(err)) from err
    counts = record["counts"]
    n, s, chunks = counts["points"], counts["chunk_size"], counts["chunks"]
    if n > MAX_POINTS:
        raise CloudError(f"{what} claims {n} points (more than {MAX_POINTS}): refusing to read it; re-run the bake")
    if chunks > MAX_CHUNKS or len(record["groups"]) > MAX_GROUPS:
        raise CloudError(f"{what} claims {chunks} chunks and {len(record['groups'])} groups: refusing to read it")
    expect = math.ceil(n / s) if n else 0
    if chunks != expect:
        raise CloudError(f"{what} is inconsistent: {n} points in chunks of {s} make {expect} chunks, not {chunks}")
    if sum(g.get("count", 0) for g in record["groups"]) not in (0, n):
        raise CloudError(f"{what} is inconsistent: its group counts do not add up to {n} points")


def load_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate ``CLOUD/manifest.json`` (or a manifest file itself)."""
    p = Path(path)
    if p.is_dir():
        p = p / MANIFEST_NAME
    try:
        size = p.stat().st_size
    except FileNotFoundError as err:
        raise NotFoundError(f"cloud manifest {p} does not exist: is {p.parent} a cloud store? bake it first") from err
    if size > MAX_MANIFEST_BYTES:
        raise CloudError(f"cloud manifest {p} is {size} bytes, too large to be a manifest: re-run the bake")
    def no_constant(name: str) -> None:
        raise CloudError(f"cloud manifest {p} holds {name}, which is not a JSON number: re-run the bake")

    try:
        rec = json.loads(p.read_bytes(), parse_constant=no_constant)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CloudError(f"cloud manifest {p} is not valid JSON ({err}): re-run the bake") from err
    except RecursionError:
        raise CloudError(f"cloud manifest {p} is nested too deeply to be a manifest: re-run the bake") from None
    validate_manifest(rec, what=f"cloud manifest {p}")
    if rec["id"] != manifest_id(rec):
        raise CloudError(f"cloud manifest {p} does not match its id (edited or damaged): re-run the bake")
    return rec


def file_crc32c(path: str | os.PathLike[str]) -> str:
    import crc32c

    value = 0
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            value = crc32c.crc32c(block, value)
    return f"{value:08x}"


def store_file_problems(root: str | os.PathLike[str], files: dict[str, Any], only: Any = None) -> list[str]:
    """The files of a store (manifest ``store.files``: relative path -> {"bytes", ...}) that are
    missing or do not have their recorded size; ``only`` limits the check to those keys."""
    problems = []
    keys = files if only is None else [k for k in only if k in files]
    for rel in keys:
        problem = file_size_problem(rel, Path(root) / rel, files[rel]["bytes"])
        if problem:
            problems.append(problem)
    return problems


def file_size_problem(rel: str, path: Path | None, want: int) -> str | None:
    """Why the store file ``rel`` at ``path`` (None: not there) fails its recorded size ``want``, or None."""
    try:
        if path is None:
            raise FileNotFoundError(rel)
        size = path.stat().st_size
    except FileNotFoundError:
        return f"cloud chunk {rel} is missing"
    if size != want:
        return f"cloud chunk {rel} is truncated or overwritten ({size} bytes, expected {want})"
    return None


def store_version_problem(path: str | os.PathLike[str], manifest: dict[str, Any]) -> str | None:
    """Why this pointsss cannot read the store at ``path`` (its layout version), or None."""
    from .. import __version__

    version = manifest["store"].get("version", 1)
    if version == STORE_VERSION:
        return None
    return (f"cloud store {path} is in store format {version}; pointsss {__version__} reads format "
            f"{STORE_VERSION} only")


def check_store_files(root: str | os.PathLike[str], manifest: dict[str, Any]) -> None:
    """Raise CloudError naming the first missing or resized file of the store at ``root``, or a store
    layout this pointsss does not read."""
    problem = store_version_problem(root, manifest)
    problems = [problem] if problem else store_file_problems(root, manifest["store"]["files"])
    if problems:
        f = float(manifest["frame"])
        raise CloudError(f"{problems[0]}: re-run the bake for frame {int(f) if f.is_integer() else f'{f:g}'}")


def load_manifest_if_sealed(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``CLOUD/manifest.json`` without the schema check when its id still matches its content: the bake
    validated it before sealing it with that id, so a task that only compares ids (a resumed farm task)
    need not load jsonschema. Anything else (unreadable, not JSON, edited) gets load_manifest's checks
    and its errors."""
    p = Path(path)
    p = p / MANIFEST_NAME if p.is_dir() else p
    try:
        if p.stat().st_size <= MAX_MANIFEST_BYTES:
            rec = json.loads(p.read_bytes())
            if (isinstance(rec, dict) and isinstance(rec.get("store", {}).get("files"), dict)
                    and all(isinstance(f, dict) and isinstance(f.get("bytes"), int) for f in rec["store"]["files"].values())
                    and rec.get("id") == manifest_id(rec)):
                return rec
    except (OSError, ValueError, TypeError, AttributeError, RecursionError):
        pass
    return load_manifest(path)
