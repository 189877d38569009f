"""EvaluateService: thin adapters over ``pointsss.evaluate.evaluate_tile`` and
``pointsss.Integrator``."""

from __future__ import annotations

import json
from typing import Any

import grpc
import numpy as np

from pointsss.errors import InputError
from pointsss.evaluate.shading import point_radiance, profile_incidence
from pointsss.limits import check, check_disk_rule, check_settings, parse_tiles

from .._rpc import evaluate_pb2, evaluate_pb2_grpc
from .._work import Cancelled, Job, accepts, filter_kwargs
from ..arrays import from_message, to_message
from ..errors import abort
from ..limits import Roots, check_request, parse_settings
from ..outputs import ConfinedDir
from .cache import CloudCache

# EvaluatePoints works through a batch in chunks of this many points, checking
# between chunks whether the caller is still there.
POINTS_CHUNK = 16384


def integrator_settings(msg: "evaluate_pb2.IntegratorSettings") -> dict[str, Any]:
    """The request's integrator settings that are set, by evaluate_tile's names (``disk_rule`` checked)."""
    out = {name: getattr(msg, name) for name in ("disk", "k", "disk_scale", "max_solid_angle", "weight", "disk_rule",
                                                     "max_error")
           if msg.HasField(name)}
    if "disk_rule" in out:
        check_disk_rule(out["disk_rule"], "integrator disk_rule")
    if "max_error" in out:
        out["max_error"] = check("max_error", out["max_error"], "integrator max_error")
    return out


def integrator_keywords(settings: dict[str, Any]) -> dict[str, Any]:
    """integrator_settings' dict as pointsss.Integrator's keywords (disk_rule is its alpha_rule)."""
    out = dict(settings)
    if "disk_rule" in out:
        out["alpha_rule"] = out.pop("disk_rule")
    return out


def _json_object(text: str, what: str) -> dict[str, Any]:
    return parse_settings(text, what)


def _unproc_error(err: BaseException, folders: tuple[ConfinedDir, ...]) -> BaseException:
    for folder in folders:
        folder.unproc_error(err)
    return err


def _exact_irradiance(request: "evaluate_pb2.EvaluatePointsRequest", m: int, radiance: bool) -> np.ndarray | None:
    """The request's exact_irradiance (M,3), checked; None when it is not set."""
    if not request.HasField("exact_irradiance"):
        return None
    if not radiance:
        raise InputError("exact_irradiance weights the radiance of an mc group: it needs quantity radiance")
    exact = from_message(request.exact_irradiance, "exact_irradiance", dtype="<f4", shape=(m, 3))
    bad = ~(np.isfinite(exact) & (exact >= 0)).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"exact_irradiance[{i}] = {exact[i].tolist()} is not finite and non-negative")
    return exact


class EvaluateServicer(evaluate_pb2_grpc.EvaluateServiceServicer):
    def __init__(self, roots: Roots, cache: CloudCache | None = None) -> None:
        self.roots = roots
        self.cache = cache or CloudCache()

    # -- EvaluateTile --------------------------------------------------------
    def EvaluateTile(self, request: "evaluate_pb2.EvaluateTileRequest",
                     context: grpc.ServicerContext) -> "evaluate_pb2.EvaluateTileResponse":
        try:
            check_request(request)
            stage = self.roots.resolve(request.stage_uri, "stage")
            cloud = self.roots.resolve(request.cloud_uri, "cloud")
            out = self.roots.resolve(request.out_uri, "tile output")
            stats = self.roots.resolve(request.stats_uri, "tile stats output") if request.stats_uri else None
            from pointsss.evaluate import evaluate_tile
            from pointsss.evaluate.tile import stats_path_for

            parse_tiles((request.tiles.columns, request.tiles.rows))
            check("tile", request.tile_index, "tile_index")
            kwargs = _json_object(request.settings_json, "settings_json")
            for reserved in ("stats_out", "out", "progress", "stage_path", "cloud_path", "frame", "tile_index", "tiles"):
                if reserved in kwargs:
                    raise InputError(f"settings_json may not set {reserved!r}: it has its own request field")
            kwargs.update(integrator_settings(request.integrator))
            if request.HasField("spp"):
                kwargs["spp"] = request.spp
            if request.allow_stale_cloud:
                kwargs["allow_stale_cloud"] = True
            # every number by the limits table, before the tile allocates anything
            kwargs = filter_kwargs(evaluate_tile, check_settings(kwargs, "settings"))
            stats = stats or stats_path_for(out)
            with ConfinedDir(self.roots, cloud, create=False, what="cloud") as cloud_dir, \
                    ConfinedDir(self.roots, out.parent) as tile_dir, ConfinedDir(self.roots, stats.parent) as stats_dir:
                held = (cloud_dir, tile_dir, stats_dir)
                kwargs["stats_out"] = stats_dir.path(stats.name)
                try:
                    value = self._run_tile(context, request, kwargs, stage, cloud_dir.here(), tile_dir.path(out.name))
                except Exception as err:  # noqa: BLE001 - its message names paths through the held folders
                    raise _unproc_error(err, held) from None
                if value is None:
                    context.abort(grpc.StatusCode.CANCELLED, "the client cancelled the call")
                stats_dir.fix_json_file(stats.name, (tile_dir, cloud_dir))
                tile_dir.check_in_place()
                stats_dir.check_in_place()
                record = json.dumps(value, sort_keys=True)
                for folder in held:
                    record = folder.unproc(record, in_json=True)
                return evaluate_pb2.EvaluateTileResponse(tile_uri=str(out), stats_json=record)
        except Exception as err:  # noqa: BLE001 - every failure becomes a status code
            abort(context, err)
        raise AssertionError("unreachable")

    def _run_tile(self, context: grpc.ServicerContext, request: "evaluate_pb2.EvaluateTileRequest",
                  kwargs: dict[str, Any], stage: Any, cloud: Any, out: str) -> Any:
        """The tile's stats record, or None when the caller went away."""
        from pointsss.evaluate import evaluate_tile
        from pointsss.scene.layers import open_confined_stage

        job = Job(context, f"tile {request.tile_index} of {request.stage_uri} frame {request.frame:g}")
        if accepts(evaluate_tile, "progress"):
            kwargs["progress"] = job.progress
        tiles = (int(request.tiles.columns), int(request.tiles.rows))

        def work() -> Any:
            checked = open_confined_stage(stage, self.roots.roots)  # held open during the tile
            try:
                return evaluate_tile(str(stage), request.frame, str(cloud), int(request.tile_index), tiles, out,
                                     **kwargs)
            finally:
                del checked

        for kind, value in job.run(work):
            if kind == "result":
                return value
        return None

    # -- EvaluatePoints ------------------------------------------------------
    def EvaluatePoints(self, request: "evaluate_pb2.EvaluatePointsRequest",
                       context: grpc.ServicerContext) -> "evaluate_pb2.EvaluatePointsResponse":
        try:
            return self._evaluate_points(request, context)
        except Exception as err:  # noqa: BLE001 - every failure becomes a status code
            abort(context, err)

    def _integrator(self, entry: dict[str, Any], group: int, settings: dict[str, Any]) -> Any:
        from pointsss import Integrator

        key = (group, tuple(sorted(settings.items())))
        with entry["lock"]:
            integ = entry["integrators"].get(key)
            if integ is None:
                profiles = entry["profiles"]
                if group not in profiles:
                    raise InputError(f"group {group} is not in cloud {entry['manifest'].get('id', '')[:12]}: "
                                     f"it holds groups {sorted(profiles)}")
                integ = Integrator(entry["cloud"], profiles[group], **integrator_keywords(settings))
                entry["integrators"][key] = integ
            return integ

    def _evaluate_points(self, request: "evaluate_pb2.EvaluatePointsRequest",
                         context: grpc.ServicerContext) -> "evaluate_pb2.EvaluatePointsResponse":
        check_request(request)
        path = self.roots.resolve(request.cloud_uri, "cloud")
        positions = from_message(request.positions, "positions", dtype="<f8", shape=(None, 3))
        m = positions.shape[0]
        normals = from_message(request.normals, "normals", dtype="<f4", shape=(m, 3))
        irradiance = from_message(request.irradiance, "irradiance", dtype="<f4", shape=(m, 3))
        if request.HasField("groups"):
            groups = from_message(request.groups, "groups", dtype="<i4", shape=(m,))
        else:
            groups = np.zeros(m, dtype=np.int32)
        radiance = request.quantity == evaluate_pb2.QUANTITY_RADIANCE
        directions = None
        if radiance:
            if not request.HasField("directions"):
                raise InputError("radiance needs directions (unit vectors towards the viewer, (M,3) float32)")
            directions = from_message(request.directions, "directions", dtype="<f4", shape=(m, 3))
        exact = _exact_irradiance(request, m, radiance)
        settings = integrator_settings(request.integrator)
        with ConfinedDir(self.roots, path, create=False, what="cloud") as cloud_dir:
            try:
                entry = self.cache.get(path, source=cloud_dir.here())
            except Exception as err:  # noqa: BLE001 - its message names paths through the held folder
                raise _unproc_error(err, (cloud_dir,)) from None

        values = np.zeros((m, 3), dtype=np.float64)
        terms = {"local": np.zeros((m, 3), np.float32), "global": np.zeros((m, 3), np.float32),
                 "alpha": np.zeros((m, 3), np.float32), "nodes": np.zeros(m, np.int32)} if request.terms else None
        for group in np.unique(groups):
            integ = self._integrator(entry, int(group), settings)
            index = np.flatnonzero(groups == group)
            for start in range(0, index.size, POINTS_CHUNK):
                if not context.is_active():
                    raise Cancelled("the client cancelled the call")
                sel = index[start:start + POINTS_CHUNK]
                args = (positions[sel], np.ascontiguousarray(normals[sel]), np.ascontiguousarray(irradiance[sel]),
                        np.ascontiguousarray(groups[sel]))
                if terms is not None:
                    got = integ.exitance_terms(*args)
                    exitance = np.asarray(got["exitance"])
                    terms["local"][sel] = got["local"]
                    terms["global"][sel] = got["global"]
                    terms["alpha"][sel] = got["alpha"]
                    terms["nodes"][sel] = got["nodes"]
                else:
                    exitance = np.asarray(integ.exitance(*args))
                if radiance:
                    assert directions is not None
                    prof = entry["profiles"][int(group)]
                    cos = np.einsum("ij,ij->i", normals[sel].astype(np.float64), directions[sel].astype(np.float64))
                    # an mc group's exit factor, and its reflection factor where the caller sent exact_irradiance,
                    # as evaluate_tile shades its points
                    albedo = profile_incidence(prof)
                    exitance = point_radiance(exitance, np.full(sel.size, float(getattr(prof, "eta", 1.3))), cos,
                                              None if albedo is None else np.tile(albedo, (sel.size, 1)),
                                              irradiance[sel], None if exact is None else exact[sel])
                values[sel] = exitance
        response = evaluate_pb2.EvaluatePointsResponse(values=to_message(values),
                                                       manifest_id=str(entry["manifest"].get("id", "")))
        if terms is not None:
            response.local_term.CopyFrom(to_message(terms["local"], "<f4"))
            response.global_term.CopyFrom(to_message(terms["global"], "<f4"))
            response.alpha.CopyFrom(to_message(terms["alpha"], "<f4"))
            response.nodes.CopyFrom(to_message(terms["nodes"], "<i4"))
        return response
