"""Density benchmark: what the bake's density and refinement rules cost and what they keep.

Two studies, each printing its figures, the machine and the command:

``memory``: a chess-set-like shot built in code (metersPerUnit 0.01, cm): a
board (Catmull-Clark cage, no SSS) and 32 pieces, each an instanceable prim
whose payload is one of six lathe-turned Catmull-Clark piece assets; nine
white pieces carry an SSS material (marble-like, mfp 1.0 / 0.6 / 0.4 mm),
the others a plain one. A sun, a camera 80 cm away, 1280x720. The bake of
frame 1 and tile 0 of 4x4 each run in a fresh process at the defaults; the
figures are the process's peak RSS (VmHWM), wall time, triangles in the
scene and cloud points.

``error``: shots baked at today's density (one spacing for the shot: its
shortest mean free path, ``--spacing mfp_min``) and at the camera-capped,
per-group default, each rendered (one tile, spp 1) and compared with a
reference baked at a quarter of the shot's mfp_min (16x the samples per
area): relative RMSE over the SSS pixels (pointsss.shot.study.error_summary).
Shots: the four examples/, a sphere seen from far away, and a shader ball
(mfp 0.325 mm) that today's default refuses.

    .venv/bin/python bench/bench_density.py memory [--pointsss-src DIR]
    .venv/bin/python bench/bench_density.py error [--shots NAME ...]

``--pointsss-src DIR`` imports the package from DIR (a checkout's python/
folder holding its built _core) instead of the installed one, to measure
another commit's bake on the same stage.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

RESOLUTION = (1280, 720)
#: lathe profiles (height cm, [(relative height, radius cm), ...]) of the six piece kinds
PIECES = {
    "pawn": (5.0, [(0.0, 1.6), (0.12, 1.5), (0.2, 1.0), (0.55, 0.6), (0.62, 0.9), (0.7, 0.55), (0.85, 0.8),
                   (0.97, 0.5), (1.0, 0.0)]),
    "rook": (6.0, [(0.0, 1.8), (0.12, 1.7), (0.2, 1.2), (0.7, 1.0), (0.78, 1.3), (0.95, 1.3), (1.0, 0.9)]),
    "knight": (6.5, [(0.0, 1.8), (0.12, 1.7), (0.2, 1.1), (0.5, 0.9), (0.7, 1.2), (0.9, 0.8), (1.0, 0.3)]),
    "bishop": (7.0, [(0.0, 1.8), (0.1, 1.7), (0.2, 1.0), (0.6, 0.6), (0.66, 0.95), (0.72, 0.55), (0.9, 0.75),
                     (0.98, 0.3), (1.0, 0.0)]),
    "queen": (8.5, [(0.0, 2.0), (0.1, 1.9), (0.2, 1.2), (0.7, 0.7), (0.76, 1.1), (0.82, 0.8), (0.95, 1.1),
                    (1.0, 0.4)]),
    "king": (9.0, [(0.0, 2.0), (0.1, 1.9), (0.2, 1.2), (0.72, 0.7), (0.78, 1.1), (0.84, 0.8), (0.93, 0.9),
                   (1.0, 0.25)]),
}
BACK_ROW = ("rook", "knight", "bishop", "queen", "king", "bishop", "knight", "rook")
SQUARE = 5.0  # cm


def lathe_cage(height: float, profile: list[tuple[float, float]], rings: int, segments: int):
    """A closed Catmull-Clark cage turned from ``profile``: quads between rings, an n-gon cap at each end."""
    t = np.linspace(0.0, 1.0, rings)
    hz, hr = np.array([p[0] for p in profile]), np.array([p[1] for p in profile])
    radius = np.maximum(np.interp(t, hz, hr), 0.05)
    z = t * height
    phi = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    pts = np.stack([np.outer(radius, np.cos(phi)), np.outer(radius, np.sin(phi)),
                    np.repeat(z[:, None], segments, axis=1)], axis=-1).reshape(-1, 3)
    counts, idx = [], []
    for i in range(rings - 1):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            counts.append(4)
            idx += [a, b, b + segments, a + segments]
    counts += [segments, segments]
    idx += list(range(segments))[::-1] + [(rings - 1) * segments + j for j in range(segments)]
    return pts, counts, idx


def build_chess_stage(directory: Path, *, rings: int = 48, segments: int = 64, board_cells: int = 32) -> Path:
    """Write the chess-like shot (piece assets, shot.usda) under ``directory``; returns shot.usda."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdRender

    import scenes

    directory.mkdir(parents=True, exist_ok=True)
    for kind, (height, profile) in PIECES.items():
        st = scenes.make_stage(directory / f"{kind}.usda", meters_per_unit=0.01)
        root = UsdGeom.Xform.Define(st, "/Piece")
        st.SetDefaultPrim(root.GetPrim())
        pts, counts, idx = lathe_cage(height, profile, rings, segments)
        scenes.add_mesh(st, "/Piece/Geo", pts, counts, idx, subdivision_scheme=None)
        st.RemovePrim("/World")
        st.GetRootLayer().Save()
    shot = scenes.make_stage(directory / "shot.usda", meters_per_unit=0.01)
    marble = scenes.add_sss_material(shot, "/World/Looks/Marble", "standard_surface", color=(0.9, 0.88, 0.85),
                                     radius=(1.0, 0.6, 0.4), scale=0.1)
    plain = scenes.add_sss_material(shot, "/World/Looks/Ebony", "plain", color=(0.05, 0.04, 0.03))
    wood = scenes.add_sss_material(shot, "/World/Looks/Wood", "plain", color=(0.5, 0.35, 0.2))
    # board: a box cage 40 x 40 x 2 cm whose top is a fine grid (flat: its refinement buys nothing)
    n = board_cells
    top, tc, ti = scenes.plane_arrays(8 * SQUARE, n)
    pts = np.concatenate([np.asarray(top) + [0, 0, 0.0], np.asarray(top) + [0, 0, -2.0]])
    nv = len(top)
    counts = list(tc) + list(tc)
    idx = list(ti) + [nv + i for f in np.asarray(ti).reshape(-1, 4) for i in f[::-1]]
    edge = [r * (n + 1) + c for c, r in [(c, 0) for c in range(n)] + [(n, r) for r in range(n)]
            + [(c, n) for c in range(n, 0, -1)] + [(0, r) for r in range(n, 0, -1)]]
    for a, b in zip(edge, edge[1:] + edge[:1], strict=True):
        counts.append(4)
        idx += [b, a, nv + a, nv + b]
    board = scenes.add_mesh(shot, "/World/Set/Board", pts, counts, idx, subdivision_scheme=None)
    scenes.bind_material(board.GetPrim(), wood)
    k = 0
    for side, (row_back, row_pawn) in enumerate(((0, 1), (7, 6))):
        for col in range(8):
            for row, kind in ((row_back, BACK_ROW[col]), (row_pawn, "pawn")):
                prim = shot.DefinePrim(f"/World/Pieces/P{k:02d}_{kind}", "Xform")
                prim.GetPayloads().AddPayload(f"./{kind}.usda")
                prim.SetInstanceable(True)
                UsdGeom.Xformable(prim).AddTranslateOp().Set(
                    Gf.Vec3d((col - 3.5) * SQUARE, (row - 3.5) * SQUARE, 0.0))
                sss = side == 0 and (kind == "pawn" or kind == "queen")
                scenes.bind_material(prim, marble if sss else plain)
                k += 1
    scenes.add_distant_light(shot, "/World/Sun", direction=(0.4, 0.6, -0.7), angle=0.53, intensity=3.0)
    cam = UsdGeom.Camera.Define(shot, "/World/Camera")
    cam.CreateFocalLengthAttr(35.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(36.0 * RESOLUTION[1] / RESOLUTION[0])
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 1000.0))
    view = Gf.Matrix4d().SetLookAt(Gf.Vec3d(0, -65, 45), Gf.Vec3d(0, 0, 3), Gf.Vec3d(0, 0, 1))
    cam.AddTransformOp().Set(view.GetInverse())
    settings = UsdRender.Settings.Define(shot, "/Render/Settings")
    settings.CreateCameraRel().SetTargets([Sdf.Path("/World/Camera")])
    settings.CreateResolutionAttr(Gf.Vec2i(*RESOLUTION))
    shot.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    shot.GetRootLayer().Save()
    assert Usd.Stage.Open(str(directory / "shot.usda"))
    return directory / "shot.usda"


_CHILD = r"""
import json, os, sys, time
src = sys.argv[1]
if src:
    sys.meta_path[:] = [f for f in sys.meta_path if "ScikitBuild" not in type(f).__name__]
    sys.path.insert(0, src)
import pointsss
job = json.loads(sys.argv[2])
t0 = time.perf_counter()
if job["what"] == "bake":
    res = pointsss.bake(job["stage"], 1, job["out"])
    extra = {"points": res.manifest["counts"]["points"], "groups": len(res.manifest["groups"]),
             "spacing": res.manifest["settings"]["spacing"]}
else:
    from pointsss.evaluate import evaluate_tile
    rec = evaluate_tile(job["stage"], 1, job["cloud"], 0, (4, 4), job["out"])
    extra = {"shading_points": rec["counts"].get("shading_points")}
wall = time.perf_counter() - t0
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
print(json.dumps({"wall_s": wall, "peak_rss_kb": hwm, "pointsss": pointsss.__file__, **extra}))
"""


def _child(src: str, job: dict) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, src, json.dumps(job)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{job['what']} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


_COUNT = r"""
import json, sys
src = sys.argv[1]
if src:
    sys.meta_path[:] = [f for f in sys.meta_path if "ScikitBuild" not in type(f).__name__]
    sys.path.insert(0, src)
from pointsss.cloud.store import open_cloud
from pointsss.scene import load_scene, open_stage
kw = dict(open_cloud(sys.argv[3]).manifest["settings"].get("scene") or {})
kw.pop("purposes", None)
s = load_scene(open_stage(sys.argv[2]), 1, **kw)
sss = sum(len(m.triangles) for m in s.meshes if m.material is not None)
print(json.dumps({"triangles": sum(len(m.triangles) for m in s.meshes), "sss_triangles": sss}))
"""


def _triangles(src: str, shot: Path, cloud: Path) -> dict:
    """Triangles of the scene as the bake refined it (read again with the cloud's scene settings)."""
    proc = subprocess.run([sys.executable, "-c", _COUNT, src, str(shot), str(cloud)], capture_output=True, text=True,
                          check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def memory(args: argparse.Namespace) -> None:
    from _machine import machine

    work = Path(tempfile.mkdtemp(prefix="bench_density_"))
    try:
        shot = build_chess_stage(work / "chess", rings=args.rings, segments=args.segments)
        bake = _child(args.pointsss_src, {"what": "bake", "stage": str(shot), "out": str(work / "cloud")})
        tile = _child(args.pointsss_src, {"what": "tile", "stage": str(shot), "cloud": str(work / "cloud"),
                                          "out": str(work / "tile.exr")})
        tris = _triangles(args.pointsss_src, shot, work / "cloud")
        print(f"# machine: {machine()}")
        print(f"# command: python bench/bench_density.py memory --rings {args.rings} --segments {args.segments}"
              + (f" --pointsss-src {args.pointsss_src}" if args.pointsss_src else ""))
        print(f"# pointsss from: {bake['pointsss']}")
        print(f"# chess-like shot: 32 instanced payload pieces ({args.rings}x{args.segments} lathe cages), "
              f"9 SSS, board, {RESOLUTION[0]}x{RESOLUTION[1]}")
        print("| process | peak RSS | wall | scene triangles (SSS) | cloud points |")
        print("|---|---|---|---|---|")
        t = f"{tris['triangles']:,} ({tris['sss_triangles']:,})"
        print(f"| bake | {bake['peak_rss_kb'] / 2**20:.2f} GiB | {bake['wall_s']:.1f} s | {t} | {bake['points']:,} |")
        print(f"| tile 0 of 4x4 | {tile['peak_rss_kb'] / 2**20:.2f} GiB | {tile['wall_s']:.1f} s | {t} | |")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"# kept {work}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="study", required=True)
    m = sub.add_parser("memory", help="peak RSS of the bake and one tile on the chess-like shot")
    m.add_argument("--rings", type=int, default=48)
    m.add_argument("--segments", type=int, default=64)
    m.add_argument("--pointsss-src", default="", help="import pointsss from this python/ folder")
    m.add_argument("--keep", action="store_true", help="keep the temporary stage and cloud")
    e = sub.add_parser("error", help="error of today's density and of the camera-capped default")
    e.add_argument("--shots", nargs="*", default=None, choices=SHOTS)
    e.add_argument("--cap-pixels", nargs="+", type=float, default=[0.5],
                   help="camera cap factors to try (pixels; the shipped default is 0.5)")
    args = ap.parse_args(argv)
    if args.study == "memory":
        memory(args)
    else:
        error(args)


def build_far_sphere(path: Path) -> Path:
    """An SSS sphere (r 5 cm, mfp 1.0 / 0.6 / 0.4 mm) 1 m from a 320x320 camera: 0.5 px is 2.7x its mfp."""
    from pxr import Gf, Sdf, UsdGeom, UsdRender

    import scenes

    st = scenes.make_stage(path, meters_per_unit=1.0)
    mat = scenes.add_sss_material(st, "/World/Looks/Wax", "pxr", radius=(1.0, 0.6, 0.4), scale=1.0)
    scenes.add_sphere(st, "/World/Ball", 0.05, n_lat=48, n_lon=96, material=mat)
    scenes.add_distant_light(st, "/World/Sun", direction=(-1.0, 0.0, -0.3), intensity=3.0)
    scenes.add_camera(st, "/World/Camera", position=(0.0, 0.0, 1.0), clipping_range=(0.01, 100.0))
    settings = UsdRender.Settings.Define(st, "/Render/Settings")
    settings.CreateCameraRel().SetTargets([Sdf.Path("/World/Camera")])
    settings.CreateResolutionAttr(Gf.Vec2i(320, 320))
    st.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    assert UsdGeom.GetStageMetersPerUnit(st) == 1.0
    st.GetRootLayer().Save()
    return path


def build_shader_ball(path: Path) -> Path:
    """The shader ball that today's default refuses: r 5.5 (m), mfp 0.325 mm, 320x320 from 40 m."""
    from pxr import Gf, Sdf, UsdRender

    import scenes

    st = scenes.make_stage(path, meters_per_unit=1.0)
    mat = scenes.add_sss_material(st, "/World/Looks/Skin", "pxr", radius=(1.0, 1.0, 1.0), scale=0.325)
    scenes.add_sphere(st, "/World/Ball", 5.5, n_lat=48, n_lon=96, material=mat)
    scenes.add_distant_light(st, "/World/Sun", direction=(-1.0, 0.0, -1.0))
    scenes.add_camera(st, "/World/Camera", position=(0.0, 0.0, 40.0))
    settings = UsdRender.Settings.Define(st, "/Render/Settings")
    settings.CreateCameraRel().SetTargets([Sdf.Path("/World/Camera")])
    settings.CreateResolutionAttr(Gf.Vec2i(320, 320))
    st.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    st.GetRootLayer().Save()
    return path


SHOTS = ("lit_plane", "shadow_edge", "sphere", "multi_group", "far_sphere", "shader_ball")


def _shot(name: str, work: Path) -> Path:
    if name == "far_sphere":
        return build_far_sphere(work / "far_sphere.usda")
    if name == "shader_ball":
        return build_shader_ball(work / "shader_ball.usda")
    return ROOT / "examples" / f"{name}.usda"


def _render(stage: Path, out: Path, **bake_kw) -> dict:
    import time

    from pointsss.bake import bake
    from pointsss.errors import InputError
    from pointsss.evaluate import evaluate_tile
    from pointsss.stats.images import read_exr_channels

    max_solid_angle = bake_kw.pop("max_solid_angle", None)
    t0 = time.perf_counter()
    try:
        res = bake(str(stage), 1, out, **bake_kw)
    except InputError as e:
        return {"refused": str(e)}
    bake_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    evaluate_tile(str(stage), 1, out, 0, (1, 1), out.with_suffix(".exr"), max_solid_angle=max_solid_angle)
    eval_s = time.perf_counter() - t0
    rgba, _ = read_exr_channels(out.with_suffix(".exr"), ("R", "G", "B", "A"))
    shutil.rmtree(out, ignore_errors=True)
    froms = sorted({g["density"]["from"] for g in res.manifest["groups"]})
    return {"rgba": rgba, "bake_s": bake_s, "eval_s": eval_s, "points": res.manifest["counts"]["points"],
            "spacing": res.manifest["settings"]["spacing"], "mfp_min": res.manifest["settings"]["mfp_min"],
            "from": "+".join(froms)}


def error(args: argparse.Namespace) -> None:
    from _machine import machine

    from pointsss.bake import density
    from pointsss.shot.study import error_summary, sss_mask

    work = Path(tempfile.mkdtemp(prefix="bench_density_err_"))
    print(f"# machine: {machine()}")
    print("# command: python bench/bench_density.py error"
          + (f" --shots {' '.join(args.shots)}" if args.shots else "")
          + f" --cap-pixels {' '.join(f'{c:g}' for c in args.cap_pixels)}")
    print("# reference: --spacing mfp_min/2 (4x today's samples), max_solid_angle 0.005; error over its SSS pixels")
    print("| shot | bake | spacing (finest) | from | points | bake s | evaluate s | rel RMSE | p99 |")
    print("|---|---|---|---|---|---|---|---|---|")
    try:
        for name in args.shots or SHOTS:
            stage = _shot(name, work)
            rows = []
            for cap in args.cap_pixels:
                density.CAMERA_CAP_PIXELS = float(cap)
                rows.append((f"default, cap {cap:g} px", _render(stage, work / f"{name}_cap{cap:g}")))
            density.CAMERA_CAP_PIXELS = 0.5
            mfp_min = rows[0][1]["mfp_min"]
            today = _render(stage, work / f"{name}_today", spacing=mfp_min)
            rows.insert(0, ("today: --spacing mfp_min", today))
            ref = None if "refused" in today else _render(stage, work / f"{name}_ref", spacing=mfp_min / 2,
                                                          max_solid_angle=0.005)
            for label, r in rows:
                if "refused" in r:
                    print(f"| {name} | {label} | | | refused: {r['refused'][:60]}... | | | | |")
                    continue
                if ref is not None:
                    e = error_summary(r["rgba"][..., :3], ref["rgba"][..., :3], sss_mask(ref["rgba"]))
                    err = f"{100 * e['rel_rmse']:.2f} % | {100 * e['p99']:.2f} %"
                else:
                    err = "n/a (no reference fits) | "
                print(f"| {name} | {label} | {r['spacing']:.3g} | {r['from']} | {r['points']:,} | {r['bake_s']:.1f} | "
                      f"{r['eval_s']:.1f} | {err} |", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
