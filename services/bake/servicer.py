"""BakeService: a thin adapter over ``pointsss.bake``.

Before the bake reads anything, every layer and asset of the stage is checked
against the server's roots (``pointsss.scene.layers``), and the cloud is
written into its folder as it was opened and checked (``services.outputs``).
"""

from __future__ import annotations

import json
from typing import Any, Iterator

import grpc

from pointsss.limits import check, check_settings
from pointsss.outputs import check_cloud_path

from .._rpc import bake_pb2, bake_pb2_grpc, common_pb2
from .._work import Job, accepts, filter_kwargs
from ..errors import abort
from ..limits import Roots, check_request, parse_settings
from ..outputs import ConfinedDir

STATS_NAME = "bake.stats.json"


def _settings(request: "bake_pb2.BakeRequest") -> dict[str, Any]:
    out: dict[str, Any] = {}
    out.update(parse_settings(request.settings_json, "settings_json"))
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
            check_request(request)
            stage = self.roots.resolve(request.stage_uri, "stage")
            out = self.roots.resolve(request.cloud_uri, "cloud")
            check_cloud_path(out, stage, roots=self.roots.roots)
            bake = bake_function()
            kwargs = filter_kwargs(bake, _settings(request))
            job = Job(context, f"bake of {request.stage_uri} frame {request.frame:g}")
            if accepts(bake, "progress"):
                kwargs["progress"] = job.progress
            with ConfinedDir(self.roots, out.parent) as folder:
                def work() -> Any:
                    from pointsss.scene.layers import open_confined_stage

                    checked = open_confined_stage(stage, self.roots.roots)  # held open during the bake
                    try:
                        return bake(str(stage), request.frame, folder.path(out.name), **kwargs)
                    finally:
                        del checked

                events = job.run(work)
                finished = False
                try:
                    for kind, value in events:
                        if kind == "progress":
                            phase, fraction, message = value
                            yield bake_pb2.BakeResponse(progress=common_pb2.Progress(
                                phase=phase, fraction=fraction, message=folder.unproc(message)))
                        else:
                            finished = True
                            yield self._result(folder, out, value)
                finally:
                    events.close()  # a cancelled stream stops the bake, not only the stream
                if not finished:  # the work stopped because the caller went away
                    context.abort(grpc.StatusCode.CANCELLED, "the client cancelled the call")
        except Exception as err:  # noqa: BLE001 - every failure becomes a status code
            abort(context, err)

    @staticmethod
    def _result(folder: ConfinedDir, out: Any, value: Any) -> "bake_pb2.BakeResponse":
        with folder.child(out.name) as cloud:
            cloud.fix_json_file(STATS_NAME, (folder,))
        folder.check_in_place()
        manifest = dict(value.manifest)
        stats = json.loads(folder.unproc(json.dumps(value.stats, sort_keys=True), in_json=True))
        return bake_pb2.BakeResponse(result=bake_pb2.BakeResult(
            cloud_uri=str(out), manifest_id=str(manifest.get("id", "")),
            manifest_json=json.dumps(manifest, sort_keys=True),
            stats_json=json.dumps(stats, sort_keys=True)))
