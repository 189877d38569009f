"""The shot job for OpenCue, built with pyoutline.

Layers: ``bake`` over the frame range; one ``evaluate_t<i>`` layer per tile
over the same range, each frame waiting on that frame's bake
(frame-by-frame); ``assemble`` over the range, waiting frame-by-frame on
every tile layer. The frame number is OpenCue's ``#IFRAME#`` token.

``write_job(spec, job_dir)`` serialises the outline to the OpenCue XML job
spec (``job_dir/job.xml``) without a Cuebot; ``submit(spec)`` launches it on
the Cuebot that the OpenCue client configuration (or CUEBOT_HOSTS) names.
Serialising writes pyoutline's session under $HOME/.opencue/sessions (the
``outline.cfg`` session_dir).

Every layer gets the job's cores (``cores``), memory (``memory``, the
estimate unless given), tags, service and timeout (OpenCue counts it in
minutes: the task timeout rounded up); the spec gets the facility, show,
shot and user, and the job its retries (``maxretries``).
"""

from __future__ import annotations

import os
import shlex
from pathlib import Path
from typing import Any

from ..atomic import write_bytes_atomic
from ..errors import OutputError
from ..outputs import JOB
from .job import JobSpec

XML_NAME = "job.xml"


def _command(spec: JobSpec, kind: str, tile: int | None = None) -> str:
    argv = [spec.python, *spec.task_argv(kind, frame="#IFRAME#", tile=None if tile is None else str(tile))]
    # #IFRAME# must stay unquoted for OpenCue to substitute it; nothing else in argv is a token.
    return " ".join(a if a == "#IFRAME#" else shlex.quote(a) for a in argv)


def layer_resources(spec: JobSpec) -> dict[str, Any]:
    """The pyoutline layer arguments every layer of the job gets."""
    out: dict[str, Any] = {"service": spec.service, "timeout": max(1, -(-int(spec.timeout_s) // 60))}
    if spec.cpus is not None:
        out["cores"] = int(spec.cpus)
    if spec.memory_mib is not None:
        out["memory"] = f"{int(spec.memory_mib)}m"
    if spec.tags:
        out["tags"] = list(spec.tags)
    return out


def build_outline(spec: JobSpec) -> Any:
    """The pyoutline Outline of the job (layers and frame-by-frame dependencies)."""
    import outline
    from outline.depend import DependType
    from outline.modules.shell import Shell

    ol = outline.Outline(spec.name, frame_range=spec.frames_expr, shot=spec.shot, show=spec.show,
                         user=spec.user, facility=spec.facility, name_unique=False)
    res = layer_resources(spec)
    bake = Shell("bake", command=_command(spec, "bake"), range=spec.frames_expr, chunk=1, threadable=True, **res)
    ol.add_layer(bake)
    tile_layers = []
    for i in range(spec.n_tiles):
        layer = Shell(f"evaluate_t{i:03d}", command=_command(spec, "evaluate", i), range=spec.frames_expr,
                      chunk=1, threadable=True, **res)
        layer.depend_on(bake, DependType.FrameByFrame)
        ol.add_layer(layer)
        tile_layers.append(layer)
    assemble = Shell("assemble", command=_command(spec, "assemble"), range=spec.frames_expr, chunk=1, **res)
    for layer in tile_layers:
        assemble.depend_on(layer, DependType.FrameByFrame)
    ol.add_layer(assemble)
    return ol


def serialize(spec: JobSpec) -> str:
    """The OpenCue XML job spec (cjsl DTD), made without a Cuebot."""
    launcher = _launcher(spec)
    return launcher.serialize(use_pycuerun=False)


def _launcher(spec: JobSpec) -> Any:
    from outline.cuerun import OutlineLauncher

    return OutlineLauncher(build_outline(spec), priority=spec.priority, nomail=True, user=spec.user,
                           maxretries=int(spec.retries))


def write_job(spec: JobSpec, job_dir: str | os.PathLike[str]) -> dict[str, Path]:
    out = Path(os.path.abspath(os.fspath(job_dir)))
    xml = serialize(spec)
    path = out / XML_NAME
    write_bytes_atomic(path, xml.encode(), ours=JOB)
    return {"xml": path}


def submit(spec: JobSpec) -> list[str]:
    """Launch the job on the configured Cuebot; returns the job names."""
    launcher = _launcher(spec)
    try:
        jobs = launcher.launch(use_pycuerun=False)
    except Exception as err:  # noqa: BLE001 - opencue raises its own connection errors
        raise OutputError(f"cannot submit to OpenCue: {type(err).__name__}: {err}; set CUEBOT_HOSTS or the "
                          "OpenCue client configuration to your Cuebot, or launch job.xml later with opencue.api.launchSpec") from err
    return [j.name() for j in jobs]
