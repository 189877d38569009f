"""Typed clients of the pointsss services, and a whole render through them.

Failed calls raise the same pointsss exceptions the in-process functions
raise (the server sends the class; see services/errors.py). Calls that find
no server (UNAVAILABLE), or a server busy with as many calls as it takes,
are retried with exponential backoff.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import grpc
import numpy as np

from pointsss.errors import InputError, PointsssError

from ._rpc import bake_pb2, bake_pb2_grpc, common_pb2, evaluate_pb2, evaluate_pb2_grpc
from .arrays import from_message, to_message
from .auth import call_metadata, channel_credentials, load_token
from .errors import ServerBusyError, UnavailableError, from_rpc_error

RETRY_CODES = (grpc.StatusCode.UNAVAILABLE,)
DEFAULT_RETRIES = 4
DEFAULT_BACKOFF_S = 0.25
MAX_MESSAGE_BYTES = 256 * 1024 * 1024
# A server that stops answering keepalive pings (a frozen or powered-off
# machine sends no reset) fails its calls with UNAVAILABLE after about
# KEEPALIVE_S + KEEPALIVE_TIMEOUT_S, instead of hanging them forever.
KEEPALIVE_S = 20.0
KEEPALIVE_TIMEOUT_S = 10.0


def _short(path: Any, limit: int = 200) -> str:
    """A path for an error message, shortened when it is very long."""
    text = os.fspath(path) if isinstance(path, (str, os.PathLike)) else str(path)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def parse_target(target: str) -> str:
    """``HOST:PORT`` checked; a bare port means 127.0.0.1."""
    text = str(target).strip()
    if text.isdigit():
        text = f"127.0.0.1:{text}"
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"service address {target!r} is not HOST:PORT")
    return text


def _channel(target: str, tls_ca: str | None, keepalive_s: float = KEEPALIVE_S) -> grpc.Channel:
    options = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
               ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
               ("grpc.enable_retries", 0),
               ("grpc.keepalive_time_ms", int(keepalive_s * 1000)),
               ("grpc.keepalive_timeout_ms", int(min(KEEPALIVE_TIMEOUT_S, keepalive_s) * 1000)),
               ("grpc.http2.ping_timeout_ms", int(min(KEEPALIVE_TIMEOUT_S, keepalive_s) * 1000)),
               ("grpc.http2.max_pings_without_data", 0)]
    if tls_ca is not None:
        return grpc.secure_channel(target, channel_credentials(tls_ca or None), options=options)
    return grpc.insecure_channel(target, options=options)


class _Client:
    def __init__(self, target: str, *, token: str | None = None, tls_ca: str | None = None,
                 retries: int = DEFAULT_RETRIES, backoff_s: float = DEFAULT_BACKOFF_S,
                 timeout_s: float | None = None, keepalive_s: float = KEEPALIVE_S) -> None:
        self.target = parse_target(target)
        self.token = token if token is not None else load_token()
        self.retries = max(0, int(retries))
        self.backoff_s = float(backoff_s)
        self.timeout_s = timeout_s
        self.channel = _channel(self.target, tls_ca, keepalive_s)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "_Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, method: Callable[..., Any], request: Any, what: str) -> Any:
        attempt = 0
        while True:
            try:
                return method(request, metadata=call_metadata(self.token), timeout=self.timeout_s)
            except grpc.RpcError as err:
                exc = from_rpc_error(err, f"{what} at {self.target}")
                if (err.code() in RETRY_CODES or isinstance(exc, ServerBusyError)) and attempt < self.retries:
                    time.sleep(self.backoff_s * (2 ** attempt))
                    attempt += 1
                    continue
                raise exc from None


@dataclass
class ServiceBakeResult:
    """What BakeService.Bake returned: the same fields as pointsss.bake's BakeResult."""

    path: Path
    manifest: dict[str, Any]
    stats: dict[str, Any]
    manifest_id: str


class BakeClient(_Client):
    def __init__(self, target: str, **kwargs: Any) -> None:
        super().__init__(target, **kwargs)
        self.stub = bake_pb2_grpc.BakeServiceStub(self.channel)

    def bake(self, stage_path: str | os.PathLike[str], frame: float, out: str | os.PathLike[str], *,
             spacing: float | None = None, samples_per_mfp: float | None = None, seed: int | None = None,
             progress: Callable[[str, float, str], None] | None = None, **settings: Any) -> ServiceBakeResult:
        request = bake_pb2.BakeRequest(stage_uri=os.fspath(stage_path), frame=float(frame), cloud_uri=os.fspath(out),
                                       settings_json=json.dumps(settings) if settings else "")
        if spacing is not None:
            request.spacing = float(spacing)
        if samples_per_mfp is not None:
            request.samples_per_mfp = float(samples_per_mfp)
        if seed is not None:
            request.seed = int(seed)

        def stream(req: Any, **kw: Any) -> ServiceBakeResult:
            result = None
            for message in self.stub.Bake(req, **kw):  # read to the end: the call ends OK, not cancelled
                if message.HasField("progress"):
                    if progress is not None:
                        p = message.progress
                        progress(p.phase, p.fraction, p.message)
                elif result is None:
                    r = message.result
                    result = ServiceBakeResult(Path(r.cloud_uri), json.loads(r.manifest_json or "{}"),
                                               json.loads(r.stats_json or "{}"), r.manifest_id)
            if result is not None:
                return result
            raise UnavailableError(f"bake at {self.target} ended without a result", grpc.StatusCode.UNAVAILABLE)

        return self._call(stream, request, f"bake of {_short(stage_path)} frame {frame:g}")


def _integrator_message(disk: bool | None = None, k: int | None = None, disk_scale: float | None = None,
                        max_solid_angle: float | None = None, weight: str | None = None,
                        disk_rule: str | None = None, max_error: float | None = None) -> "evaluate_pb2.IntegratorSettings":
    msg = evaluate_pb2.IntegratorSettings()
    for name, value in (("disk", disk), ("k", k), ("disk_scale", disk_scale),
                        ("max_solid_angle", max_solid_angle), ("weight", weight), ("disk_rule", disk_rule),
                        ("max_error", max_error)):
        if value is not None:
            setattr(msg, name, value)
    return msg


_INTEGRATOR_KEYS = ("disk", "k", "disk_scale", "max_solid_angle", "weight", "disk_rule", "max_error")


class EvaluateClient(_Client):
    def __init__(self, target: str, **kwargs: Any) -> None:
        super().__init__(target, **kwargs)
        self.stub = evaluate_pb2_grpc.EvaluateServiceStub(self.channel)

    def evaluate_tile(self, stage_path: str | os.PathLike[str], frame: float, cloud_path: str | os.PathLike[str],
                      tile_index: int, tiles: Sequence[int], out: str | os.PathLike[str], *,
                      spp: int | None = None, allow_stale_cloud: bool = False,
                      stats_out: str | os.PathLike[str] | None = None, **settings: Any) -> dict[str, Any]:
        """Render one tile on the worker; returns its Stats.1 record."""
        integ = {k: settings.pop(k) for k in _INTEGRATOR_KEYS if k in settings}
        columns, rows = (int(t) for t in tiles)
        request = evaluate_pb2.EvaluateTileRequest(
            stage_uri=os.fspath(stage_path), frame=float(frame), cloud_uri=os.fspath(cloud_path),
            tile_index=int(tile_index), tiles=common_pb2.Tiles(columns=columns, rows=rows), out_uri=os.fspath(out),
            integrator=_integrator_message(**integ), allow_stale_cloud=bool(allow_stale_cloud),
            settings_json=json.dumps(settings) if settings else "",
            stats_uri=os.fspath(stats_out) if stats_out is not None else "")
        if spp is not None:
            request.spp = int(spp)
        reply = self._call(self.stub.EvaluateTile, request, f"tile {tile_index} of frame {frame:g}")
        return json.loads(reply.stats_json or "{}")

    def evaluate_points(self, cloud_path: str | os.PathLike[str], positions: np.ndarray, normals: np.ndarray,
                        irradiance: np.ndarray, groups: np.ndarray | None = None, *, quantity: str = "exitance",
                        directions: np.ndarray | None = None, terms: bool = False,
                        exact_irradiance: np.ndarray | None = None, **integrator: Any) -> Any:
        """Exitance (or radiance, with ``directions``) at the caller's shading points.

        ``exact_irradiance`` (M,3), for the radiance of an mc group: the points' light weighted by the exact
        reflection towards the viewer (LightRig.irradiance with incidence_albedo and exit_cosine), with
        ``irradiance`` the incidence-weighted one: the radiance then takes the reflection factor as
        evaluate_tile's does.

        Returns an (M,3) array, or with ``terms`` a dict like
        ``Integrator.exitance_terms`` (plus ``values``).
        """
        quantities = {"exitance": evaluate_pb2.QUANTITY_EXITANCE, "radiance": evaluate_pb2.QUANTITY_RADIANCE}
        if quantity not in quantities:
            raise InputError(f"quantity must be 'exitance' or 'radiance', got {quantity!r}")
        unknown = sorted(set(integrator) - set(_INTEGRATOR_KEYS))
        if unknown:
            raise InputError(f"unknown integrator setting(s) {', '.join(unknown)}; known: {', '.join(_INTEGRATOR_KEYS)}")
        request = evaluate_pb2.EvaluatePointsRequest(
            cloud_uri=os.fspath(cloud_path), positions=to_message(positions, "<f8"),
            normals=to_message(normals, "<f4"), irradiance=to_message(irradiance, "<f4"),
            quantity=quantities[quantity], integrator=_integrator_message(**integrator), terms=bool(terms))
        if groups is not None:
            request.groups.CopyFrom(to_message(groups, "<i4"))
        if directions is not None:
            request.directions.CopyFrom(to_message(directions, "<f4"))
        if exact_irradiance is not None:
            request.exact_irradiance.CopyFrom(to_message(exact_irradiance, "<f4"))
        reply = self._call(self.stub.EvaluatePoints, request, f"EvaluatePoints on {_short(cloud_path)}")
        m = int(np.asarray(positions).shape[0]) if np.ndim(positions) else 0
        values = from_message(reply.values, "values", dtype=reply.values.dtype or "<f8", shape=(m, 3))
        if not terms:
            return values
        return {"values": values,
                "local": from_message(reply.local_term, "local", dtype="<f4", shape=(m, 3)),
                "global": from_message(reply.global_term, "global", dtype="<f4", shape=(m, 3)),
                "alpha": from_message(reply.alpha, "alpha", dtype="<f4", shape=(m, 3)),
                "nodes": from_message(reply.nodes, "nodes", dtype="<i4", shape=(m,)),
                "manifest_id": reply.manifest_id}


# -- a whole render through running services ----------------------------------

@dataclass
class _Worker:
    target: str
    client: EvaluateClient
    failures: int = 0
    tiles_done: list[int] = field(default_factory=list)


def _distribute_tiles(workers: list[_Worker], tile_ids: Iterable[int],
                      run: Callable[[_Worker, int], None], *, max_failures: int, backoff_s: float,
                      on_retry: Callable[[_Worker, int, BaseException], None] | None = None) -> None:
    """Run every tile once on some worker; a tile whose worker fails with
    UNAVAILABLE goes back in the queue for another worker."""
    pending: "queue.Queue[int]" = queue.Queue()
    todo = list(tile_ids)
    for t in todo:
        pending.put(t)
    done: set[int] = set()
    lock = threading.Lock()
    errors: list[BaseException] = []
    alive = {w.target for w in workers}
    stop = threading.Event()

    def loop(worker: _Worker) -> None:
        while not stop.is_set():
            with lock:
                if len(done) == len(todo):
                    return
            try:
                tile = pending.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                run(worker, tile)
            except (UnavailableError, ServerBusyError) as err:  # the tile goes to another worker
                pending.put(tile)
                worker.failures += 1
                if on_retry is not None:
                    on_retry(worker, tile, err)
                if worker.failures >= max_failures:
                    with lock:
                        alive.discard(worker.target)
                        if not alive:
                            errors.append(UnavailableError(
                                f"every worker is unavailable ({', '.join(w.target for w in workers)}); "
                                f"{len(todo) - len(done)} tile(s) not rendered: start workers and re-run",
                                grpc.StatusCode.UNAVAILABLE))
                            stop.set()
                    return
                time.sleep(backoff_s * (2 ** (worker.failures - 1)))
                continue
            except BaseException as err:  # noqa: BLE001 - a real error ends the render
                with lock:
                    errors.append(err)
                stop.set()
                return
            worker.failures = 0
            worker.tiles_done.append(tile)
            with lock:
                done.add(tile)

    threads = [threading.Thread(target=loop, args=(w,), name=f"pointsss-tiles-{w.target}", daemon=True)
               for w in workers]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    if len(done) != len(todo):  # pragma: no cover - every path above sets an error
        raise UnavailableError("tiles were left unrendered", grpc.StatusCode.UNAVAILABLE)


_BAKE_KEYS = ("spacing", "samples_per_mfp", "seed", "camera", "resolution")
_TILE_KEYS = ("spp", "disk", "k", "disk_scale", "max_solid_angle", "camera", "resolution", "allow_stale_cloud",
              "time_metadata", "threads", "light_samples", "edge_samples", "disk_rule", "max_error")


def _jsonable_setting(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def render_via_services(stage_path: str | os.PathLike[str], frames: Any, out_dir: str | os.PathLike[str],
                        *, bake_service: str, workers: Sequence[str], tiles: Any = (2, 2),
                        token: str | None = None, tls_ca: str | None = None, max_failures: int = 2,
                        bake_options: dict[str, Any] | None = None,
                        progress: Callable[[str, int, int], None] | None = None,
                        keepalive_s: float = KEEPALIVE_S, **settings: Any) -> list[Path]:
    """``pointsss render`` through running services; returns the frame paths.

    Bakes each frame on ``bake_service``, spreads its tiles over ``workers``
    (a tile whose worker dies or cannot be reached is re-run on another),
    assembles here and writes the stats: the same files, in the same layout,
    as the in-process ``pointsss.shot.render`` with the same settings
    (``spp``, ``disk``, ``k``, ``disk_scale``, ``max_solid_angle``, ``camera``,
    ``resolution``, ``spacing``, ``samples_per_mfp``, ``seed``,
    ``allow_stale_cloud``, ``time_metadata``, ``edge_samples``, ``disk_rule``, ``max_error``). ``bake_options``
    go to the bake service with each bake, as keywords of ``pointsss.bake``
    (``variants``, ``purposes``, ``subdiv_level``, ``light_samples``, ``cull``,
    ``camera_cap``, ``strict_geometry``); the tiles read the variants, purposes
    and subdivision the bake used from its cloud.

    Paths go to the services as absolute paths: they must see the stage and
    ``out_dir`` at the same paths (a shared volume) inside their roots.
    """
    from pointsss.evaluate import assemble
    from pointsss.limits import parse_frames
    from pointsss.naming import frame_path
    from pointsss.shot.render import frame_record
    from pointsss.scene.camera import parse_tiles
    from pointsss.stats.record import write_stats

    if not workers:
        raise InputError("render through services needs at least one worker (--workers HOST:PORT,...)")
    unknown = sorted(set(settings) - set(_BAKE_KEYS) - set(_TILE_KEYS))
    if unknown:
        raise InputError(f"unknown render setting(s) {', '.join(unknown)}")
    settings = {k: v for k, v in settings.items() if v is not None}
    grid = parse_tiles(tiles)
    frame_list = parse_frames(frames)
    n_tiles = grid[0] * grid[1]
    stage = os.path.abspath(os.fspath(stage_path)) if "://" not in os.fspath(stage_path) else os.fspath(stage_path)
    out = Path(os.path.abspath(os.fspath(out_dir)))
    out.mkdir(parents=True, exist_ok=True)
    bake_settings = {k: _jsonable_setting(v) for k, v in settings.items() if k in _BAKE_KEYS}
    bake_settings.update(bake_options or {})
    tile_settings = {k: _jsonable_setting(v) for k, v in settings.items() if k in _TILE_KEYS}
    record_settings = {"tiles": list(grid), "services": {"bake": bake_service, "workers": list(workers)},
                       **tile_settings, **bake_settings}
    time_metadata = bool(settings.get("time_metadata", True))
    report = progress or (lambda what, done, total: None)
    total = len(frame_list) * (n_tiles + 2)
    done = 0
    lock = threading.Lock()

    def step(what: str) -> None:
        nonlocal done
        with lock:
            done += 1
            report(what, done, total)

    frame_paths: list[Path] = []
    with BakeClient(bake_service, token=token, tls_ca=tls_ca, keepalive_s=keepalive_s) as baker:
        pool = [_Worker(parse_target(w), EvaluateClient(w, token=token, tls_ca=tls_ca, retries=0,
                                                        keepalive_s=keepalive_s)) for w in workers]
        try:
            for frame in frame_list:
                cloud = out / "clouds" / f"{frame:04d}"
                tdir = out / "tiles" / f"{frame:04d}"
                sdir = out / "stats" / f"{frame:04d}"
                sdir.mkdir(parents=True, exist_ok=True)
                tdir.mkdir(parents=True, exist_ok=True)
                baked = baker.bake(stage, frame, cloud, **bake_settings)
                write_stats(sdir / "bake.stats.json", baked.stats)
                records: list[dict[str, Any]] = [baked.stats]
                step(f"bake {frame}")
                tile_paths = [tdir / f"tile.{i}.exr" for i in range(n_tiles)]
                tile_records: dict[int, dict[str, Any]] = {}

                def run(worker: _Worker, tile: int, frame: int = frame, cloud: Path = cloud,
                        sdir: Path = sdir, tile_paths: list[Path] = tile_paths,
                        tile_records: dict[int, dict[str, Any]] = tile_records) -> None:
                    tile_records[tile] = worker.client.evaluate_tile(
                        stage, frame, cloud, tile, grid, tile_paths[tile],
                        stats_out=str(sdir / f"tile.{tile}.stats.json"), **tile_settings)
                    step(f"tile {frame}")

                def retry(worker: _Worker, tile: int, err: BaseException, frame: int = frame) -> None:
                    with lock:
                        report(f"retry tile {tile} of frame {frame}: worker {worker.target} failed ({err})", done, total)

                _distribute_tiles(pool, range(n_tiles), run, max_failures=max_failures, backoff_s=DEFAULT_BACKOFF_S,
                                  on_retry=retry)
                records.extend(tile_records[i] for i in range(n_tiles))
                path = frame_path(out, stage, frame)
                records.append(assemble([str(p) for p in tile_paths], str(path), time_metadata=time_metadata,
                                        stats_out=str(sdir / "assemble.stats.json")))
                step(f"assemble {frame}")
                write_stats(sdir / "frame.stats.json", frame_record(stage, frame, records, path, record_settings))
                frame_paths.append(path)
        finally:
            for w in pool:
                w.client.close()
    return frame_paths


__all__ = ["BakeClient", "EvaluateClient", "ServiceBakeResult", "render_via_services", "parse_target",
           "PointsssError"]
