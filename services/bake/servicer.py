"""BakeService: a thin adapter over ``pointsss.bake``."""

from __future__ import annotations

import json
from typing import Any, Iterator

import grpc

from pointsss.errors import InputError
from pointsss.limits import check, check_settings
from pointsss.outputs import check_cloud_path

from .._rpc import bake_pb2, bake_pb2_grpc, common_pb2
from .._work import Job, accepts, filter_kwargs
from ..errors import abort
from ..limits import Roots


def _settings(request: "bake_pb2.BakeRequest") -> dict[str, Any]:
    out: dict[str, Any] = {}
    if request.settings_json:
        try:
            extra = json.loads(request.settings_json)
        except json.JSONDecodeError as err:
            raise InputError(f"settings_json is not JSON: {err}") from err
        if not isinstance(extra, dict):
            raise InputError("settings_json must be a JSON object of bake settings")
        out.update(extra)
    for name in ("spacing", "samples_per_mfp", "seed"):
        if request.HasField(name):
            out[name] = getattr(request, name)
    # every number by the limits table, before the bake allocates anything
    check("frame", request.frame, "frame")
    return check_settings(out, "settings_json")


def bake_function() -> Any:
    from pointsss.bake import bake

    return bake


class BakeServicer(bake_pb2_grpc.BakeServiceServicer):
    def __init__(self, roots: Roots) -> None:
        self.roots = roots

    def Bake(self, request: "bake_pb2.BakeRequest", context: grpc.ServicerContext) -> Iterator["bake_pb2.BakeResponse"]:
        try:
            stage = self.roots.resolve(request.stage_uri, "stage")
            out = self.roots.resolve(request.cloud_uri, "cloud")
            check_cloud_path(out, stage, roots=self.roots.roots)
            bake = bake_function()
            kwargs = filter_kwargs(bake, _settings(request))
            job = Job(context, f"bake of {request.stage_uri} frame {request.frame:g}")
            if accepts(bake, "progress"):
                kwargs["progress"] = job.progress
            events = job.run(lambda: bake(str(stage), request.frame, str(out), **kwargs))
            try:
                for kind, value in events:
                    if kind == "progress":
                        phase, fraction, message = value
                        yield bake_pb2.BakeResponse(progress=common_pb2.Progress(phase=phase, fraction=fraction,
                                                                                 message=message))
                    else:
                        manifest = dict(value.manifest)
                        yield bake_pb2.BakeResponse(result=bake_pb2.BakeResult(
                            cloud_uri=str(value.path), manifest_id=str(manifest.get("id", "")),
                            manifest_json=json.dumps(manifest, sort_keys=True),
                            stats_json=json.dumps(value.stats, sort_keys=True)))
            finally:
                events.close()  # a cancelled stream stops the bake, not only the stream
        except Exception as err:  # noqa: BLE001 - every failure becomes a status code
            abort(context, err)
