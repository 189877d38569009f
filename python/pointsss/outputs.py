"""The output rule: what each writer may replace, and where a cloud may go.

pointsss replaces an existing output only when it recognises it as its own
(see ``pointsss.atomic`` for how it is replaced). Each writer names one of the
``Ours`` below:

=============  ======================================================================
CLOUD          a folder whose manifest.json (or zarr.json) says PointCloud.1
EXR            an OpenEXR file whose header has a ``pointsss:`` attribute
STATS          a JSON Stats.1 record
REPORT         a report in any format: Report.1 JSON, the table or markdown text
               (first line "pointsss report: ..."), the csv (header "shot,frame,Samples
               (M points),..."), or the HTML page (title "pointsss report: ...")
STUDY          study.json (Study.1) or study.html (title "pointsss study: ...")
JOB            a job bundle file: the OpenJD template ("# pointsss job for ..."), its
               parameter values (params.json, parameter_values.yaml, holding StagePath
               and OutputDir), the OpenCue XML (a spec whose job is named ``*_pointsss``)
TASK_RECORD    a farm task's done-record (JSON with its fingerprint and outputs)
SIDECAR        a USD layer with a /PointsssBake prim
PREVIEW        a USD layer with a /PointsssPreview prim
=============  ======================================================================

An empty folder may always become a cloud. ``check_cloud_path`` keeps a cloud
away from the stage and from a service's roots.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable

from .atomic import Ours
from .errors import OutputError

_MAX_JSON_BYTES = 64 * 2**20
_HEAD_BYTES = 64 * 1024


def _json(path: Path) -> Any:
    if path.stat().st_size > _MAX_JSON_BYTES:
        return None
    try:
        return json.loads(path.read_bytes())
    except (ValueError, RecursionError):
        return None


def _schema_is(path: Path, schema: str) -> bool:
    rec = _json(path)
    return isinstance(rec, dict) and rec.get("schema") == schema


def _head(path: Path) -> str:
    with open(path, "rb") as fh:
        return fh.read(_HEAD_BYTES).decode("utf-8", errors="replace")


def is_cloud_store(path: str | os.PathLike[str]) -> bool:
    """A folder pointsss baked: its manifest.json, or its zarr group's attributes, say PointCloud.1
    (the group is checked too, so that a store whose manifest was damaged can still be re-baked)."""
    p = Path(path)
    manifest, group = p / "manifest.json", p / "zarr.json"
    if manifest.is_file() and _schema_is(manifest, "PointCloud.1"):
        return True
    if group.is_file():
        rec = _json(group)
        attrs = rec.get("attributes") if isinstance(rec, dict) else None
        mark = attrs.get("pointsss") if isinstance(attrs, dict) else None
        return isinstance(mark, dict) and mark.get("schema") == "PointCloud.1"
    return False


def is_pointsss_exr(path: str | os.PathLike[str]) -> bool:
    """An OpenEXR file with at least one ``pointsss:`` header attribute (every tile and frame has several)."""
    import OpenEXR

    p = Path(path)
    with open(p, "rb") as fh:
        if fh.read(4) != b"\x76\x2f\x31\x01":  # the OpenEXR magic number
            return False
    with OpenEXR.File(str(p), header_only=True) as f:
        return any(str(k).startswith("pointsss:") for k in f.header())


def is_stats_record(path: str | os.PathLike[str]) -> bool:
    return _schema_is(Path(path), "Stats.1")


_REPORT_STARTS = ("pointsss report: ", "# pointsss report: ", "shot,frame,Samples (M points)")


def is_report_file(path: str | os.PathLike[str]) -> bool:
    p = Path(path)
    head = _head(p)
    if head.startswith(_REPORT_STARTS):
        return True
    if head.lstrip().startswith("<!DOCTYPE html>") and "<title>pointsss report: " in head:
        return True
    return head.lstrip().startswith("{") and _schema_is(p, "Report.1")


def is_study_file(path: str | os.PathLike[str]) -> bool:
    p = Path(path)
    head = _head(p)
    if head.lstrip().startswith("<!DOCTYPE html>") and "<title>pointsss study: " in head:
        return True
    return head.lstrip().startswith("{") and _schema_is(p, "Study.1")


def _has_job_values(values: Any) -> bool:
    return isinstance(values, dict) and {"StagePath", "OutputDir"} <= set(values)


def is_job_file(path: str | os.PathLike[str]) -> bool:
    """A file of a job bundle that ``pointsss submit`` writes (OpenJD or OpenCue)."""
    p = Path(path)
    head = _head(p)
    if head.startswith("# pointsss job for "):
        return True
    if head.lstrip().startswith("{"):
        return _has_job_values(_json(p))
    if head.startswith("<?xml"):
        return _is_opencue_job(p)
    import yaml

    if p.stat().st_size > _MAX_JSON_BYTES:
        return False
    doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    values = doc.get("parameterValues") if isinstance(doc, dict) else None
    return isinstance(values, list) and _has_job_values(
        {v.get("name"): v.get("value") for v in values if isinstance(v, dict)})


def _is_opencue_job(path: Path) -> bool:
    import xml.etree.ElementTree as ET

    if path.stat().st_size > _MAX_JSON_BYTES:
        return False
    root = ET.parse(path).getroot()
    job = root.find("job")
    return root.tag == "spec" and job is not None and str(job.get("name", "")).endswith("_pointsss")


def is_task_record(path: str | os.PathLike[str]) -> bool:
    rec = _json(Path(path))
    return isinstance(rec, dict) and isinstance(rec.get("fingerprint"), str) and isinstance(rec.get("outputs"), list)


def _usd_layer_has(path: Path, prim: str) -> bool:
    from pxr import Sdf

    # opened anonymously: the layer registry keeps no stale copy under the final name
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    return layer is not None and layer.GetPrimAtPath(prim) is not None


def is_sidecar(path: str | os.PathLike[str]) -> bool:
    return _usd_layer_has(Path(path), "/PointsssBake")


def is_preview(path: str | os.PathLike[str]) -> bool:
    return _usd_layer_has(Path(path), "/PointsssPreview")


CLOUD = Ours("a pointsss cloud store (a directory with a PointCloud.1 manifest.json)", is_cloud_store, "dir")
EXR = Ours("an EXR written by pointsss (one with pointsss: header attributes)", is_pointsss_exr)
STATS = Ours("a pointsss Stats.1 record", is_stats_record)
REPORT = Ours("a pointsss report", is_report_file)
STUDY = Ours("a pointsss study record or page", is_study_file)
JOB = Ours("a file of a pointsss job bundle", is_job_file)
TASK_RECORD = Ours("a pointsss farm task record", is_task_record)
SIDECAR = Ours("a pointsss sidecar layer (one with a /PointsssBake prim)", is_sidecar)
PREVIEW = Ours("a pointsss preview layer (one with a /PointsssPreview prim)", is_preview)


# --------------------------------------------------------------------------- where a cloud may go

def _real(path: str | os.PathLike[str]) -> Path:
    return Path(os.path.realpath(os.path.abspath(os.fspath(path))))


def _within(inner: Path, outer: Path) -> bool:
    return inner == outer or inner.is_relative_to(outer)


def stage_files(stage: Any) -> list[str]:
    """The files on disk of every layer a Usd.Stage composed (root, sublayers, references, payloads)."""
    return sorted({layer.realPath for layer in stage.GetUsedLayers() if layer.realPath})


def check_cloud_path(cloud: str | os.PathLike[str], stage: str | os.PathLike[str] | None, *,
                     layers: Iterable[str | os.PathLike[str]] = (),
                     roots: Iterable[str | os.PathLike[str]] = ()) -> Path:
    """Refuse (OutputError) a cloud path that would replace the shot or a service's files.

    The cloud folder ``cloud`` may not be, nor hold, the stage file ``stage``
    or any of the files ``layers`` (the stage's layers on disk, see
    ``stage_files``); and it may not be one of ``roots`` (the folders a service
    serves) nor hold one. Paths are compared after resolving symbolic links.
    A stage given as an asset path that is not a file is checked through
    ``layers`` only. Returns the resolved cloud path.
    """
    real = _real(cloud)
    if real == Path(real.anchor):
        raise OutputError(f"cloud path {cloud} is the filesystem root: choose a folder of its own for the cloud")
    for root in roots:
        r = _real(root)
        if r == real:
            raise OutputError(f"cloud path {cloud} is the root {r} of this service: writing the cloud there would "
                              "replace everything under it; choose a folder inside the root")
        if _within(r, real):
            raise OutputError(f"cloud path {cloud} holds the root {r} of this service: writing the cloud there "
                              "would replace everything under it; choose a folder inside the root")
    shot = []
    if stage is not None and "://" not in os.fspath(stage) and os.path.isfile(stage):
        shot.append((os.fspath(stage), _real(stage)))
    shot += [(os.fspath(p), _real(p)) for p in layers if os.path.isfile(p)]
    for given, path in shot:
        if _within(path, real):
            which = "is" if path == real else "holds"
            raise OutputError(f"cloud path {cloud} {which} the stage file {given}: writing the cloud there would "
                              "replace the shot; choose a cloud folder outside the stage's files")
    return real
