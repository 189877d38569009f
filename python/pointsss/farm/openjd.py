"""The shot job as an Open Job Description template (jobtemplate-2023-09).

``write_job(spec, job_dir)`` writes

    job_dir/template.yaml            the job template; defaults are relative
    job_dir/params.json              the values as submitted (absolute paths):
                                     openjd run job_dir/template.yaml -p file://job_dir/params.json
    job_dir/parameter_values.yaml    the same values as a Deadline Cloud job bundle
                                     (deadline bundle submit job_dir)

Steps: Bake (a task per frame), Evaluate (a task per frame and tile, after
Bake) and AssembleReport (a task per frame, after Evaluate). Open Job
Description dependencies are whole steps: every bake ends before the first
tile starts.

Every step carries hostRequirements (amount.worker.vcpu, amount.worker.memory
in MiB: the memory estimate unless one was given, attr.worker.os.family and
attr.worker.cpu.arch when asked for), a timeout per task and the cancelation
mode NOTIFY_THEN_TERMINATE with its grace period. With more than one frame
per task the Frame task parameter is a CHUNK[INT] (the TASK_CHUNKING
extension) and each task runs a range of frames.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import yaml

from ..atomic import check_output, write_bytes_atomic
from ..errors import InputError, OutputError
from ..outputs import JOB
from .job import JobSpec, task_argv

SPEC_VERSION = "jobtemplate-2023-09"
TEMPLATE_NAME = "template.yaml"
PARAMS_NAME = "params.json"
BUNDLE_PARAMS_NAME = "parameter_values.yaml"
CHUNKING = "TASK_CHUNKING"


def _p(name: str) -> str:
    return "{{Param.%s}}" % name


def _argv(spec: JobSpec, kind: str, tile: bool = False) -> list[str]:
    return task_argv(kind, stage=_p("StagePath"), frame="{{Task.Param.Frame}}", tiles=_p("Tiles"),
                     out_dir=_p("OutputDir"), settings=_p("Settings"), resume=_p("Resume"),
                     tile="{{Task.Param.Tile}}" if tile else None, shot=_p("Shot"),
                     frame_pattern=spec.frame_pattern)


def host_requirements(spec: JobSpec) -> dict[str, Any]:
    """The hostRequirements of every step: vCPUs and memory (MiB), OS family and CPU architecture."""
    amounts = []
    if spec.cpus is not None:
        amounts.append({"name": "amount.worker.vcpu", "min": int(spec.cpus)})
    if spec.memory_mib is not None:
        amounts.append({"name": "amount.worker.memory", "min": int(spec.memory_mib)})
    attributes = []
    if spec.os_family is not None:
        attributes.append({"name": "attr.worker.os.family", "anyOf": [spec.os_family]})
    if spec.cpu_arch is not None:
        attributes.append({"name": "attr.worker.cpu.arch", "anyOf": [spec.cpu_arch]})
    out: dict[str, Any] = {}
    if amounts:
        out["amounts"] = amounts
    if attributes:
        out["attributes"] = attributes
    return out


def _on_run(spec: JobSpec, argv: list[str]) -> dict[str, Any]:
    return {"command": _p("Python"), "args": argv, "timeout": int(spec.timeout_s),
            "cancelation": {"mode": "NOTIFY_THEN_TERMINATE", "notifyPeriodInSeconds": int(spec.cancel_grace_s)}}


def _step(spec: JobSpec, name: str, description: str, argv: list[str], task_params: list[dict[str, Any]],
          depends: str | None) -> dict[str, Any]:
    step: dict[str, Any] = {
        "name": name,
        "description": description,
        "parameterSpace": {"taskParameterDefinitions": task_params},
        "script": {"actions": {"onRun": _on_run(spec, argv)}},
    }
    requirements = host_requirements(spec)
    if requirements:
        step["hostRequirements"] = requirements
    if depends:
        step["dependencies"] = [{"dependsOn": depends}]
    return step


def _frame_parameter(spec: JobSpec) -> dict[str, Any]:
    if spec.frames_per_task <= 1:
        return {"name": "Frame", "type": "INT", "range": _p("Frames")}
    return {"name": "Frame", "type": "CHUNK[INT]", "range": _p("Frames"),
            "chunks": {"defaultTaskCount": int(spec.frames_per_task), "rangeConstraint": "NONCONTIGUOUS"}}


def _relative(path: Path, base: Path) -> str:
    try:
        return Path(os.path.relpath(path, base)).as_posix()
    except ValueError:  # another drive
        return path.name


def template(spec: JobSpec, job_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The job template. Its PATH defaults are relative to ``job_dir`` (a job
    bundle moves as a whole); the submitted values are in params.json."""
    base = Path(os.path.abspath(os.fspath(job_dir)))
    frame = _frame_parameter(spec)
    tile = {"name": "Tile", "type": "INT", "range": _p("TileIndices")}
    stage_default = _relative(spec.stage, base) if "://" not in str(spec.stage) else spec.stage.name
    extensions = {"extensions": [CHUNKING]} if spec.frames_per_task > 1 else {}
    return {
        "specificationVersion": SPEC_VERSION,
        **extensions,
        # no comma: Frames may hold one ("1001-1003,1007"), and job names are read in comma-separated lists
        "name": "{{Param.Show}}_{{Param.Shot}}_%s_pointsss" % spec.span,
        "description": "pointsss: bake the SSS irradiance cloud of each frame, evaluate its tiles, assemble the "
                       "frame EXR and refresh the shot report.",
        "parameterDefinitions": [
            {"name": "StagePath", "type": "PATH", "objectType": "FILE", "dataFlow": "IN",
             "description": "the USD shot", "default": stage_default},
            {"name": "OutputDir", "type": "PATH", "objectType": "DIRECTORY", "dataFlow": "OUT",
             "description": "frames, clouds, tiles, stats and report (the pointsss render layout)",
             "default": _relative(spec.output_dir, base)},
            {"name": "Frames", "type": "STRING", "description": "frames, e.g. 1001-1010 or 1001,1005-1007",
             "default": spec.frames_expr, "minLength": 1},
            {"name": "Tiles", "type": "STRING", "description": "tile grid COLUMNSxROWS",
             "default": spec.tiles_expr, "minLength": 3},
            {"name": "TileIndices", "type": "STRING",
             "description": "tile indices to evaluate: 0-(COLUMNS*ROWS-1) for the whole frame",
             "default": spec.tile_indices_expr, "minLength": 1},
            {"name": "Settings", "type": "STRING", "description": "bake and tile settings, a JSON object",
             "default": spec.settings_json},
            {"name": "Resume", "type": "STRING", "description": "skip tasks whose outputs are up to date",
             "allowedValues": ["true", "false"], "default": "true" if spec.resume else "false"},
            {"name": "Python", "type": "STRING",
             "description": "the Python interpreter with pointsss installed, on the farm nodes",
             "default": "python3", "minLength": 1},
            {"name": "Show", "type": "STRING", "default": spec.show, "minLength": 1},
            {"name": "Shot", "type": "STRING", "default": spec.shot, "minLength": 1},
        ],
        "steps": [
            _step(spec, "Bake", "bake the irradiance point cloud of each frame", _argv(spec, "bake"), [frame], None),
            _step(spec, "Evaluate", "render one tile of each frame from its cloud", _argv(spec, "evaluate", tile=True),
                  [frame, tile], "Bake"),
            _step(spec, "AssembleReport", "stitch each frame's tiles into its EXR and refresh the report",
                  _argv(spec, "assemble"), [frame], "Evaluate"),
        ],
    }


def parameter_values(spec: JobSpec) -> dict[str, str]:
    """The job's values as submitted: absolute paths, this interpreter."""
    return {
        "StagePath": str(spec.stage),
        "OutputDir": str(spec.output_dir),
        "Frames": spec.frames_expr,
        "Tiles": spec.tiles_expr,
        "TileIndices": spec.tile_indices_expr,
        "Settings": spec.settings_json,
        "Resume": "true" if spec.resume else "false",
        "Python": spec.python,
        "Show": spec.show,
        "Shot": spec.shot,
    }


def write_job(spec: JobSpec, job_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write the template and its parameter values into ``job_dir``."""
    out = Path(os.path.abspath(os.fspath(job_dir)))
    header = (f"# pointsss job for {spec.show}/{spec.shot} frames {spec.frames_expr}, tiles {spec.tiles_expr}.\n"
              f"# Run as submitted:  openjd run {TEMPLATE_NAME} -p file://{PARAMS_NAME}\n"
              f"# Deadline Cloud:    deadline bundle submit <this folder>\n")
    text = header + yaml.safe_dump(template(spec, out), sort_keys=False, width=120)
    values = parameter_values(spec)
    paths = {"template": out / TEMPLATE_NAME, "params": out / PARAMS_NAME, "bundle_params": out / BUNDLE_PARAMS_NAME}
    for path in paths.values():  # all three are checked before any is written
        check_output(path, JOB)
    write_bytes_atomic(paths["template"], text.encode(), ours=JOB)
    write_bytes_atomic(paths["params"], (json.dumps(values, indent=2) + "\n").encode(), ours=JOB)
    bundle = {"parameterValues": [{"name": k, "value": v} for k, v in values.items()]}
    write_bytes_atomic(paths["bundle_params"], yaml.safe_dump(bundle, sort_keys=False).encode(), ours=JOB)
    return paths


def check(template_path: str | os.PathLike[str]) -> None:
    """Validate a template with openjd-model (what ``openjd check`` does)."""
    from openjd.model import DecodeValidationError, decode_job_template, document_string_to_object, DocumentType

    text = Path(template_path).read_text()
    try:
        decode_job_template(template=document_string_to_object(document=text, document_type=DocumentType.YAML),
                            supported_extensions=[CHUNKING])
    except DecodeValidationError as err:
        raise InputError(f"job template {template_path} is not valid Open Job Description: {err}") from err


def submit(job_dir: str | os.PathLike[str]) -> str:
    """Submit the job bundle to Deadline Cloud with the ``deadline`` CLI."""
    exe = shutil.which("deadline")
    if exe is None:
        raise OutputError("cannot submit: the Deadline Cloud CLI ('deadline') is not installed here; the job bundle "
                          f"is in {job_dir}: submit it with 'deadline bundle submit {job_dir}'")
    proc = subprocess.run([exe, "bundle", "submit", "--yes", os.fspath(job_dir)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise OutputError(f"deadline bundle submit failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    return proc.stdout.strip()
