#!/usr/bin/env python3
"""A production-like shot, end to end through the installed command: what a
fresh ``pointsss bake`` and a fresh ``pointsss evaluate`` process cost, phase
by phase, against what the integrator alone costs for the same shading points.

    .venv/bin/python bench/bench_shot.py [--shot chess|still-life] [--pieces 32] [--segments 24]
        [--resolution 480x270] [--samples-per-mfp 0.5] [--growth 10] [--full]

The shot is built in code in a temporary folder (``--out`` keeps it):

- ``chess``: a board and a table (subdivision occluders, behind a payload),
  ``--pieces`` chess pieces (lathe-turned Catmull-Clark cages of ``--segments``²
  faces each) as instanceable references to per-kind asset files behind
  payloads, each with a ``look`` variant: marble (MaterialX standard_surface
  with subsurface) on ``--sss-pieces`` of them, ebony (no subsurface, an
  occluder) on the rest; plus a PointInstancer of ``--captured`` pieces
  beside the board whose prototypes are payloads of the same assets.
- ``still-life``: a table, a PointInstancer scattering ``--pieces`` wax candles
  (subsurface) and pebbles (occluders), and three instanceable vases.

Both have three rect lights, a dome and a sun (DistantLight), and a camera with
UsdRender settings (1920x1080 with ``--full``, else ``--resolution``).
``--full`` also sets 128 segments (over 500 k cage faces across the instances)
and the bake's default density (one sample per mean free path).

It runs ``pointsss bake`` and ``pointsss evaluate`` (one frame-sized tile) as
fresh subprocesses of the installed command, reads their Stats.1 records and
prints: CPU per phase, peak RSS of each process, shading points per CPU second
end to end, the integrator call's CPU alone for the same shading points, the
ratio of the two, and a tile's memory at cloud sizes N and ``--growth`` x N
(the extra points out of view, baked without culling).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # also when a test loads this file by path
from _machine import machine  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # scenes.py, the stage helpers

#: scene units are centimetres
METERS_PER_UNIT = 0.01
#: marble: MaterialX subsurface_radius (per channel) x subsurface_scale = mean free path, cm
MARBLE_RADIUS = (1.0, 0.5, 0.25)
MARBLE_SCALE = 0.16
BOARD_SQUARE = 4.0
TABLE_QUADS = 16
#: the 32 pieces of a chess set, back rank first
CHESS_SET = ["rook", "knight", "bishop", "queen", "king", "bishop", "knight", "rook"] + ["pawn"] * 8

# (radius, height) control points of each lathe profile, from the top pole down to the bottom pole (cm)
_BASE = [(0.75, 1.6), (1.05, 0.9), (1.45, 0.55), (1.55, 0.3), (1.55, 0.0), (0.0, 0.0)]
PROFILES: dict[str, list[tuple[float, float]]] = {
    "pawn": [(0.0, 4.6), (0.55, 4.5), (0.8, 4.1), (0.75, 3.6), (0.45, 3.3), (0.85, 3.1), (0.5, 2.9),
             (0.6, 2.0)] + _BASE,
    "rook": [(0.0, 5.4), (0.85, 5.4), (0.95, 5.0), (0.75, 4.8), (0.7, 2.6)] + _BASE,
    "knight": [(0.0, 6.0), (0.5, 5.9), (0.85, 5.3), (0.95, 4.4), (0.7, 3.6), (0.8, 2.4)] + _BASE,
    "bishop": [(0.0, 6.6), (0.2, 6.5), (0.45, 6.0), (0.7, 5.3), (0.5, 4.8), (0.85, 4.6), (0.5, 4.4),
               (0.6, 2.4)] + _BASE,
    "queen": [(0.0, 7.3), (0.35, 7.2), (0.9, 6.7), (0.65, 6.3), (0.95, 6.0), (0.55, 5.7), (0.65, 2.6)] + _BASE,
    "king": [(0.0, 8.0), (0.25, 7.9), (0.3, 7.4), (0.85, 7.1), (0.6, 6.6), (0.95, 6.3), (0.55, 6.0),
             (0.65, 2.6)] + _BASE,
    "candle": [(0.0, 9.0), (0.8, 8.8), (1.0, 8.4), (1.0, 0.3), (0.95, 0.0), (0.0, 0.0)],
    "pebble": [(0.0, 1.2), (0.9, 1.0), (1.4, 0.5), (1.2, 0.1), (0.0, 0.0)],
    "vase": [(0.0, 0.4), (2.0, 0.4), (2.2, 14.0), (1.6, 15.0), (3.0, 9.0), (3.2, 4.0), (2.0, 0.0), (0.0, 0.0)],
}


def lathe_arrays(profile: list[tuple[float, float]], segments: int, rings: int | None = None, *,
                 lean: float = 0.0) -> tuple[np.ndarray, list[int], np.ndarray]:
    """(points, face counts, face indices) of a surface of revolution about +Z:
    the profile (radius, height), resampled by arc length to ``rings`` rings
    between its two poles, ``segments`` around; triangle fans at the poles,
    quads elsewhere, counter-clockwise seen from outside. ``lean`` bends the
    top over along +X (a knight's head) so that not every piece is round."""
    rings = segments if rings is None else rings
    prof = np.asarray(profile, np.float64)
    seg_len = np.linalg.norm(np.diff(prof, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg_len)])
    t = np.linspace(0.0, s[-1], rings + 2)[1:-1]
    r, z = np.interp(t, s, prof[:, 0]), np.interp(t, s, prof[:, 1])
    phi = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.stack([np.outer(r, np.cos(phi)), np.outer(r, np.sin(phi)), np.repeat(z[:, None], segments, 1)], -1)
    ring = ring.reshape(-1, 3)
    top, bottom = np.array([[0.0, 0.0, prof[0, 1]]]), np.array([[0.0, 0.0, prof[-1, 1]]])
    pts = np.vstack([top, ring, bottom])
    if lean:
        h = max(float(prof[:, 1].max()), 1e-9)
        pts[:, 0] += lean * np.clip(pts[:, 2] / h - 0.5, 0.0, None) ** 2
    j = np.arange(segments)
    jn = (j + 1) % segments
    south = len(pts) - 1
    fans_top = np.stack([np.zeros(segments, np.int64), 1 + j, 1 + jn], -1)
    i = np.arange(rings - 1)[:, None]
    a, b = 1 + i * segments + j, 1 + (i + 1) * segments + j
    c, d = 1 + (i + 1) * segments + jn, 1 + i * segments + jn
    quads = np.stack([a, b, c, d], -1).reshape(-1, 4)
    last = 1 + (rings - 1) * segments
    fans_bottom = np.stack([np.full(segments, south), last + jn, last + j], -1)
    counts = [3] * segments + [4] * len(quads) + [3] * segments
    indices = np.concatenate([fans_top.ravel(), quads.ravel(), fans_bottom.ravel()])
    return pts, counts, indices


def lathe_cage_faces(segments: int, rings: int | None = None) -> int:
    rings = segments if rings is None else rings
    return segments * (rings + 1)


def _materials(stage, root: str):
    from scenes import add_sss_material

    marble = add_sss_material(stage, f"{root}/Looks/Marble", "standard_surface", color=(0.86, 0.82, 0.74),
                              radius=MARBLE_RADIUS, scale=MARBLE_SCALE, ior=1.5)
    ebony = add_sss_material(stage, f"{root}/Looks/Ebony", "plain", color=(0.05, 0.04, 0.03))
    return marble, ebony


def write_piece_asset(path: Path, kind: str, segments: int) -> int:
    """An asset file /Piece (default prim) holding one Catmull-Clark mesh Geo
    (subdivisionScheme left to USD's default) and a ``look`` variant set
    binding marble (subsurface) or ebony (none). Returns its cage faces."""
    from pxr import Usd, UsdGeom
    from scenes import add_mesh, bind_material

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, METERS_PER_UNIT)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    root = UsdGeom.Xform.Define(stage, "/Piece")
    stage.SetDefaultPrim(root.GetPrim())
    pts, counts, idx = lathe_arrays(PROFILES[kind], segments, lean=0.9 if kind == "knight" else 0.0)
    geo = add_mesh(stage, "/Piece/Geo", pts, counts, idx, subdivision_scheme=None)
    marble, ebony = _materials(stage, "/Piece")
    looks = root.GetPrim().GetVariantSets().AddVariantSet("look")
    for name, mat in (("marble", marble), ("ebony", ebony)):
        looks.AddVariant(name)
        looks.SetVariantSelection(name)
        with looks.GetVariantEditContext():
            bind_material(geo.GetPrim(), mat)
    looks.SetVariantSelection("ebony")
    stage.GetRootLayer().Save()
    return len(counts)


def write_board_asset(path: Path) -> int:
    """The board (8x8 squares, polygonal) on a Catmull-Clark table top, both without subsurface."""
    from pxr import Usd, UsdGeom
    from scenes import add_box, add_plane

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, METERS_PER_UNIT)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    root = UsdGeom.Xform.Define(stage, "/Board")
    stage.SetDefaultPrim(root.GetPrim())
    _marble, ebony = _materials(stage, "/Board")
    side = 8 * BOARD_SQUARE
    add_plane(stage, "/Board/Squares", side, 8, center=(0.0, 0.0, 0.01), material=ebony)
    add_box(stage, "/Board/Frame", (side + 3.0, side + 3.0, 1.5), (0.0, 0.0, -0.75), material=ebony)
    # a flat Catmull-Clark grid stays flat when refined: a subdivision occluder that looks like a table top
    add_plane(stage, "/Board/Table", (4 * side, 3 * side), TABLE_QUADS, center=(0.0, 0.0, -1.5),
              subdivision_scheme=None, material=ebony)
    stage.GetRootLayer().Save()
    return 64 + 6 + TABLE_QUADS * TABLE_QUADS


def _instance(stage, path: str, asset: Path, look: str, translate, rotate_z: float = 0.0):
    from pxr import Gf, UsdGeom

    prim = stage.DefinePrim(path, "Xform")
    prim.GetPayloads().AddPayload(f"./{asset.name}")
    prim.GetVariantSets().GetVariantSet("look").SetVariantSelection(look)
    x = UsdGeom.Xformable(prim)
    x.AddTranslateOp().Set(Gf.Vec3d(*map(float, translate)))
    if rotate_z:
        x.AddRotateZOp().Set(float(rotate_z))
    return prim


def _lights_camera(stage, resolution: tuple[int, int], target, distance: float) -> None:
    from pxr import Gf, Sdf, UsdRender
    from scenes import add_camera, add_distant_light, add_dome_light, add_rect_light

    add_distant_light(stage, "/World/Lights/Sun", direction=(-0.5, 0.6, -0.65), intensity=2.5)
    add_dome_light(stage, "/World/Lights/Dome", intensity=0.25, color=(0.7, 0.8, 1.0))
    t = np.asarray(target, np.float64)
    for name, pos, inten in (("Key", (-40.0, -40.0, 50.0), 40.0), ("Fill", (45.0, -30.0, 25.0), 12.0),
                             ("Rim", (10.0, 50.0, 35.0), 25.0)):
        p = np.asarray(pos)
        add_rect_light(stage, f"/World/Lights/{name}", position=p, direction=t - p, width=20.0, height=20.0,
                       intensity=inten)
    eye = t + distance * np.array([0.0, -0.8, 0.6])
    add_camera(stage, "/World/Camera", position=eye, direction=t - eye, focal_length=35.0,
               horizontal_aperture=36.0, vertical_aperture=36.0 * 9 / 16, clipping_range=(1.0, 10000.0))
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateCameraRel().SetTargets([Sdf.Path("/World/Camera")])
    settings.CreateResolutionAttr(Gf.Vec2i(*resolution))
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")


def _offscreen(stage, area: float, target, distance: float) -> None:
    """An SSS plane of ``area`` behind the camera: cloud points no tile looks at."""
    from scenes import add_plane, add_sss_material

    if area <= 0:
        return
    mat = add_sss_material(stage, "/World/Looks/OffscreenMarble", "standard_surface", radius=MARBLE_RADIUS,
                           scale=MARBLE_SCALE)
    t = np.asarray(target, np.float64)
    centre = t + 3.0 * distance * np.array([0.0, -0.8, 0.6])
    add_plane(stage, "/World/Offscreen", math.sqrt(area), 8, center=centre, material=mat)


def build_shot(directory: str | os.PathLike, *, kind: str = "chess", pieces: int = 32, segments: int = 24,
               sss_pieces: int = 9, captured: int = 4, resolution: tuple[int, int] = (1920, 1080),
               offscreen_sss_area: float = 0.0) -> dict[str, Any]:
    """Write the shot (shot.usda and its asset files) under ``directory``;
    returns what it holds: path, cage faces across every instance, instance
    and prototype counts, SSS instances."""
    from pxr import Gf, Sdf, UsdGeom, Vt
    from scenes import make_stage

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    kinds = sorted(set(CHESS_SET)) if kind == "chess" else ["candle", "pebble", "vase"]
    cage = {k: write_piece_asset(d / f"piece_{k}.usda", k, segments) for k in kinds}
    board_faces = write_board_asset(d / "board.usda")
    stage = make_stage(d / "shot.usda", meters_per_unit=METERS_PER_UNIT)
    board = stage.DefinePrim("/World/Set", "Xform")
    board.GetPayloads().AddPayload("./board.usda")
    info = {"path": str(d / "shot.usda"), "kind": kind, "cage_faces": board_faces, "instances": 0,
            "sss_instances": 0, "segments": segments}
    prototypes = set()
    if kind == "chess":
        if pieces < 1 or pieces > 64:
            raise ValueError(f"a board holds 1 to 64 pieces, not {pieces}")
        for n in range(pieces):
            row, col = divmod(n, 8)
            piece = CHESS_SET[n % 16]
            rank = row if row < 2 else 7 - (row - 2) % 6  # white's two ranks, then black's from the far side
            look = "marble" if n < sss_pieces else "ebony"
            pos = ((col - 3.5) * BOARD_SQUARE, (rank - 3.5) * BOARD_SQUARE, 0.0)
            prim = _instance(stage, f"/World/Pieces/P{n:02d}", d / f"piece_{piece}.usda", look, pos,
                             rotate_z=180.0 if rank >= 4 else 0.0)
            prim.SetInstanceable(True)
            info["cage_faces"] += cage[piece]
            info["instances"] += 1
            info["sss_instances"] += look == "marble"
            prototypes.add((piece, look))
        # captured pieces beside the board: a PointInstancer whose prototypes are payloads of the assets
        protos = [("pawn", "marble"), ("pawn", "ebony"), ("knight", "ebony")]
        inst = UsdGeom.PointInstancer.Define(stage, "/World/Captured")
        targets = []
        for j, (piece, look) in enumerate(protos):
            p = _instance(stage, f"/World/Captured/Protos/P{j}", d / f"piece_{piece}.usda", look, (0.0, 0.0, 0.0))
            targets.append(p.GetPath())
        inst.CreatePrototypesRel().SetTargets(targets)
        idx = [j % len(protos) for j in range(captured)]
        inst.CreateProtoIndicesAttr(Vt.IntArray(idx))
        inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(4.5 * BOARD_SQUARE + 4.0 * (j // 4), (j % 4 - 1.5) * 5.0, 0.0)
                                                for j in range(captured)]))
        for j in idx:
            info["cage_faces"] += cage[protos[j][0]]
            info["sss_instances"] += protos[j][1] == "marble"
        info["instances"] += captured
        prototypes.update(protos)
        target, distance = (0.0, 2.0, 0.0), 66.0
    elif kind == "still-life":
        inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
        protos = [("candle", "marble"), ("pebble", "ebony")]
        targets = [_instance(stage, f"/World/Scatter/Protos/P{j}", d / f"piece_{k}.usda", look,
                             (0.0, 0.0, 0.0)).GetPath() for j, (k, look) in enumerate(protos)]
        inst.CreatePrototypesRel().SetTargets(targets)
        rng = np.random.default_rng(3)
        idx = (rng.random(pieces) < 0.4).astype(int)  # ~60 % candles
        side = math.sqrt(pieces) * 3.0
        xy = (rng.random((pieces, 2)) - 0.5) * side
        inst.CreateProtoIndicesAttr(Vt.IntArray([int(v) for v in idx]))
        inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(np.column_stack([xy, np.zeros(pieces)]).astype(np.float32)))
        inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(np.repeat(rng.uniform(0.6, 1.3, (pieces, 1)), 3, 1)
                                                      .astype(np.float32)))
        for j in idx:
            info["cage_faces"] += cage[protos[j][0]]
            info["sss_instances"] += protos[j][1] == "marble"
        for n in range(3):
            prim = _instance(stage, f"/World/Vases/V{n}", d / "piece_vase.usda", "ebony",
                             ((n - 1) * 0.35 * side, 0.55 * side, 0.0))
            prim.SetInstanceable(True)
            info["cage_faces"] += cage["vase"]
        info["instances"] += pieces + 3
        prototypes.update(protos + [("vase", "ebony")])
        target, distance = (0.0, 0.0, 3.0), max(40.0, 1.4 * side)
    else:
        raise ValueError(f"unknown shot {kind!r}: chess or still-life")
    _lights_camera(stage, resolution, target, distance)
    _offscreen(stage, offscreen_sss_area, target, distance)
    stage.GetRootLayer().Save()
    info["prototypes"] = len(prototypes)
    return info


# --------------------------------------------------------------------------- running the command

def _pointsss() -> list[str]:
    exe = shutil.which("pointsss", path=str(Path(sys.executable).parent)) or shutil.which("pointsss")
    return [exe] if exe else [sys.executable, "-m", "pointsss.cli"]


def run_command(args: list[str], cwd: Path) -> dict[str, float]:
    """Run one fresh pointsss process; its wall and CPU seconds (all threads, user + system)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(_pointsss() + args, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode:
        raise SystemExit(f"pointsss {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu}


def phase_cpu(rec: dict[str, Any]) -> dict[str, float]:
    return {k: float(v["cpu_s"]) for k, v in rec["phases"].items()}


def integrator_cpu(rec: dict[str, Any]) -> float:
    """The integrator call's own CPU: the k-NN search and the traversal (one core call)."""
    return sum(float(rec["phases"].get(p, {}).get("cpu_s", 0.0)) for p in ("knn", "traversal"))


def bake_and_tile(shot: Path, work: Path, tag: str, args: argparse.Namespace, *, cull: bool = True) -> dict[str, Any]:
    cloud = work / f"cloud_{tag}"
    tile = work / f"tile_{tag}.exr"
    bake_args = ["bake", str(shot), "--frame", "1", "--out", str(cloud), "--quiet"]
    if args.spacing:
        bake_args += ["--spacing", str(args.spacing)]
    elif args.samples_per_mfp:
        bake_args += ["--samples-per-mfp", str(args.samples_per_mfp)]
    if args.subdiv_level is not None:
        bake_args += ["--subdiv-level", str(args.subdiv_level)]
    if not cull:
        bake_args.append("--no-cull")
    b = run_command(bake_args, work)
    rule = ["--disk-rule", args.disk_rule] if args.disk_rule else []
    t = run_command(["evaluate", str(shot), "--frame", "1", "--cloud", str(cloud), "--tile", "0", "--tiles", "1x1",
                     "--out", str(tile), "--spp", str(args.spp), *rule], work)
    return {"bake": b, "tile": t, "bake_rec": json.loads((cloud / "bake.stats.json").read_text()),
            "tile_rec": json.loads(tile.with_name(tile.name[:-4] + ".stats.json").read_text())}


def print_run(run: dict[str, Any]) -> None:
    for which in ("bake", "tile"):
        rec, proc = run[f"{which}_rec"], run[which]
        phases = phase_cpu(rec)
        walls = {k: float(v["wall_s"]) for k, v in rec["phases"].items()}
        counted = sum(phases.values())
        print(f"\n{which} process: {proc['wall_s']:.1f} s wall, {proc['cpu_s']:.1f} CPU-s, peak RSS "
              f"{rec['memory']['peak_rss_bytes'] / 1e6:.0f} MB")
        print("| phase | CPU s | wall s | % of process CPU |")
        print("|---|---|---|---|")
        for k in sorted(phases, key=lambda p: -phases[p]):
            print(f"| {k} | {phases[k]:.2f} | {walls[k]:.2f} | {100 * phases[k] / proc['cpu_s']:.0f} |")
        rest = proc["cpu_s"] - counted
        print(f"| outside every phase (set-up between phases, record writing) | {rest:.2f} | | "
              f"{100 * rest / proc['cpu_s']:.0f} |")
    tile = run["tile_rec"]
    n = int(tile["counts"]["shading_points"])
    whole = run["bake"]["cpu_s"] + run["tile"]["cpu_s"]
    integ = integrator_cpu(tile)
    print(f"\nshading points {n}; cloud {run['bake_rec']['counts']['samples']} points; "
          f"{tile['disk']['chunks_read']} of {tile['disk']['chunks_total']} chunks read")
    print("| measure | CPU s | shading points per CPU-s |")
    print("|---|---|---|")
    print(f"| bake + evaluate processes, end to end | {whole:.2f} | {n / whole:.0f} |")
    print(f"| evaluate process alone | {run['tile']['cpu_s']:.2f} | {n / run['tile']['cpu_s']:.0f} |")
    print(f"| integrator call alone (knn + traversal) | {integ:.2f} | {n / integ if integ else float('inf'):.0f} |")
    print(f"ratio whole evaluate process CPU / integrator CPU: {run['tile']['cpu_s'] / integ if integ else float('inf'):.1f}; "
          f"bake + evaluate / integrator: {whole / integ if integ else float('inf'):.1f}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shot", choices=("chess", "still-life"), default="chess")
    ap.add_argument("--pieces", type=int, default=32, help="chess pieces on the board, or still-life scatter size")
    ap.add_argument("--segments", type=int, default=24, help="lathe segments (and rings) per piece cage")
    ap.add_argument("--sss-pieces", type=int, default=9, help="chess pieces in marble (subsurface)")
    ap.add_argument("--captured", type=int, default=4, help="chess pieces beside the board (point instanced)")
    ap.add_argument("--resolution", default="480x270")
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--disk-rule", choices=("channel", "scale"), default=None,
                    help="the evaluate's disk radius rule (default: pointsss's, 'channel')")
    density = ap.add_mutually_exclusive_group()
    density.add_argument("--samples-per-mfp", type=float, default=0.5, help="bake density (pointsss default 1)")
    density.add_argument("--spacing", type=float, default=None, help="bake spacing, cm")
    ap.add_argument("--subdiv-level", type=int, default=None, help="default: pointsss's (3 at a given mfp density)")
    ap.add_argument("--growth", type=float, default=10.0, help="cloud growth of the memory run (0: skip it)")
    ap.add_argument("--full", action="store_true",
                    help="1920x1080, 128 segments (> 500 k cage faces), the default density (1 sample per mfp)")
    ap.add_argument("--out", default=None, help="work folder (default: a temporary one, removed at the end)")
    args = ap.parse_args(argv)
    if args.full:
        args.resolution, args.segments, args.samples_per_mfp = "1920x1080", 128, None
    w, h = (int(v) for v in args.resolution.lower().split("x"))
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_shot_"))
    work.mkdir(parents=True, exist_ok=True)
    cmd = " ".join(shlex.quote(a) for a in [Path(sys.executable).name, "bench/bench_shot.py", *sys.argv[1:]])
    print(f"# bench_shot\nmachine: {machine()}; load average at start {os.getloadavg()[0]:.1f}\ncommand: {cmd}\n")
    try:
        info = build_shot(work / "shot", kind=args.shot, pieces=args.pieces, segments=args.segments,
                          sss_pieces=args.sss_pieces, captured=args.captured, resolution=(w, h))
        print(f"shot: {args.shot}, {info['instances']} instances of {info['prototypes']} prototypes "
              f"({info['sss_instances']} with subsurface), {info['cage_faces']} cage faces across the instances, "
              f"{args.segments} segments per piece; {w}x{h}, {args.spp} spp, one frame-sized tile")
        run = bake_and_tile(Path(info["path"]), work, "n", args)
        print_run(run)
        if args.growth and args.growth > 1:
            print_memory(info, work, args, w, h)
        print(f"\nload average at end {os.getloadavg()[0]:.1f}")
    finally:
        if not args.out:
            shutil.rmtree(work, ignore_errors=True)


def print_memory(info: dict[str, Any], work: Path, args: argparse.Namespace, w: int, h: int) -> None:
    """The same tile at cloud sizes N and growth x N: the extra points lie out of view (baked without culling)."""
    base = bake_and_tile(Path(info["path"]), work, "all", args, cull=False)
    n = int(base["bake_rec"]["counts"]["samples"])
    area = float(sum(g.get("area", 0.0) for g in json.loads((work / "cloud_all" / "manifest.json").read_text())["groups"]))
    big_info = build_shot(work / "shot_big", kind=args.shot, pieces=args.pieces, segments=args.segments,
                          sss_pieces=args.sss_pieces, captured=args.captured, resolution=(w, h),
                          offscreen_sss_area=(args.growth - 1.0) * area)
    big = bake_and_tile(Path(big_info["path"]), work, "big", args, cull=False)
    print(f"\ntile memory as the cloud grows out of view (both baked with --no-cull):")
    print("| cloud points | chunks read / total | MB read | cloud in memory MB | tile peak RSS MB | bake peak RSS MB |")
    print("|---|---|---|---|---|---|")
    for r in (base, big):
        t = r["tile_rec"]
        print(f"| {r['bake_rec']['counts']['samples']} | {t['disk']['chunks_read']} / {t['disk']['chunks_total']} | "
              f"{t['disk']['bytes_read'] / 1e6:.1f} | {t['memory'].get('cloud_bytes', 0) / 1e6:.1f} | "
              f"{t['memory']['peak_rss_bytes'] / 1e6:.0f} | {r['bake_rec']['memory']['peak_rss_bytes'] / 1e6:.0f} |")
    print(f"(N = {n} points)")


if __name__ == "__main__":
    main()
