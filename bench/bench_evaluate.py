"""Benchmark of the evaluation worker: shading points per second per tile and
per frame at 1, 2 and 4 spp, peak memory per tile, the time split between
camera rays, E(x), k-NN and traversal, the integrator's error against brute
force, and a tile's peak memory as the cloud grows 10x where the tile does not
look.

Scene: a closed UV sphere of >= 100 k triangles (radius 1) filling a 1080p
frame, SSS (standard_surface, mean free paths 0.02 / 0.01 / 0.005), one sun
from the side, baked at one sample per smallest mean free path.

Each tile runs in its own process (as on a farm), so its peak RSS is the
tile's own. Run:

    .venv/bin/python bench/bench_evaluate.py [--resolution 1920x1080] [--tiles 4x4] [--spp 1,2,4]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from _machine import machine  # noqa: E402 - bench/ is the script's own folder

TILE_RUNNER = r"""
import json, sys
from pointsss.evaluate.tile import evaluate_tile
a = json.loads(sys.argv[1])
rec = evaluate_tile(a["stage"], 1, a["cloud"], a["index"], tuple(a["tiles"]), a["out"], spp=a["spp"],
                    camera="/World/Camera", resolution=tuple(a["resolution"]), time_knn=True, threads=a["threads"])
# ru_maxrss carries the launching process's peak across fork and exec; VmHWM is this process's own
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM:")]
if hwm:
    rec["memory"]["peak_rss_bytes"] = int(hwm[0].split()[1]) * 1024
print(json.dumps(rec))
"""




def sphere_lat_lon(triangles: int) -> tuple[int, int]:
    # a UV sphere of n_lat rings and n_lon segments has 2·n_lon·(n_lat − 1) triangles
    n_lat = max(8, int(math.ceil(math.sqrt(triangles / 4.0))) + 1)
    n_lon = 2 * n_lat
    while 2 * n_lon * (n_lat - 1) < triangles:
        n_lat += 1
        n_lon = 2 * n_lat
    return n_lat, n_lon


def build_stage(path: Path, triangles: int, extra_area: float = 0.0) -> int:
    """The sphere shot; ``extra_area`` adds an SSS plane of that area behind
    the camera (out of every tile's view, 2 triangles). Returns the triangle count."""
    from scenes import add_camera, add_distant_light, add_plane, add_sphere, add_sss_material, make_stage

    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/Skin", "standard_surface", color=(0.8, 0.5, 0.3),
                           radius=(1.0, 0.5, 0.25), scale=0.02)
    n_lat, n_lon = sphere_lat_lon(triangles)
    add_sphere(stage, "/World/Sphere", 1.0, (0.0, 0.0, 0.0), n_lat=n_lat, n_lon=n_lon, material=mat)
    if extra_area > 0:
        side = math.sqrt(extra_area)
        add_plane(stage, "/World/Backdrop", side, 1, center=(0.0, 0.0, 30.0), material=mat, group="backdrop")
    add_distant_light(stage, "/World/Sun", direction=(-1.0, -0.3, -0.5), intensity=3.0)
    # 50 mm lens, 24-unit vertical back: the sphere's diameter is 90 % of the frame height
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 1.0 / 0.9 * 50.0 / 12.0), focal_length=50.0,
               horizontal_aperture=24.0 * 16 / 9, vertical_aperture=24.0)
    stage.GetRootLayer().Save()
    return 2 * n_lon * (n_lat - 1)


def count_hits(stage: Path, resolution) -> int:
    """Pixels whose centre ray hits an SSS mesh (the frame's shading points at 1 spp)."""
    from pointsss.lighting import RayScene
    from pointsss.scene import load_scene, open_stage
    from pointsss.scene.camera import resolve_camera

    st = open_stage(str(stage))
    scene = load_scene(st, 1.0)
    cam = resolve_camera(st, 1.0, "/World/Camera", resolution)
    o, d, _, _ = cam.generate_rays(None, 1)
    hit = RayScene(scene.meshes).intersect(o, d, tfar=cam.ray_tfar(d))
    sss = np.array([m.is_sss for m in scene.meshes] + [False])
    return int(sss[hit["mesh"]].sum())


def run_tile(stage: Path, cloud: Path, index: int, tiles, resolution, spp: int, out: Path, threads: int) -> dict:
    arg = json.dumps({"stage": str(stage), "cloud": str(cloud), "index": index, "tiles": list(tiles),
                      "resolution": list(resolution), "spp": spp, "out": str(out), "threads": threads})
    proc = subprocess.run([sys.executable, "-c", TILE_RUNNER, arg], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"tile {index} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def wall(rec: dict, phase: str) -> float:
    return float(rec["phases"].get(phase, {}).get("wall_s", 0.0))


def tile_seconds(rec: dict) -> float:
    """The tile's cost: the sum of its phases. With time_knn, ``knn`` and
    ``traversal`` split the integrator's one call, so the sum counts the k-NN
    search once (process start-up and imports are not counted)."""
    return sum(v["wall_s"] for v in rec["phases"].values())


def integrator_error(stage: Path, cloud_path: Path, resolution, *, refine: int = 4, n_check: int = 300,
                     patch: float = 0.15) -> dict:
    """Disk and plain at the bench's density against a dense brute-force
    reference, at pixel-centre hits in two patches of the sphere (one lit at
    about 45°, one across the terminator).

    The reference sums a cloud ``refine``² times denser, sampled and lit like
    the bake (same sampler, same lighting) but only on the triangles within
    the profile's reach of each patch, so that brute force stays affordable.
    Also reports the tree's own error (plain against brute force on the
    bench cloud)."""
    from pointsss.bake.sampling import sample_surface
    from pointsss.cloud.pointcloud import PointCloud
    from pointsss.cloud.store import open_cloud
    from pointsss.evaluate.shading import hit_positions_on_triangles, shading_normals
    from pointsss.integrator import Integrator, brute_force_exitance
    from pointsss.lighting import LightRig, RayScene
    from pointsss.scene import load_scene, open_stage
    from pointsss.scene.camera import resolve_camera
    from pointsss.scene.mesh import MeshInstance

    st = open_stage(str(stage))
    scene = load_scene(st, 1.0)
    cam = resolve_camera(st, 1.0, "/World/Camera", resolution)
    rs = RayScene(scene.meshes)
    rig = LightRig.from_stage(st, 1.0)
    sphere = next(m for m in scene.sss_meshes if m.prim_path == "/World/Sphere")
    mat = sphere.material
    prof = mat.make_profile()
    store = open_cloud(cloud_path)
    cloud = store.load()
    spacing = float(store.manifest["settings"]["spacing"])
    gid = next(int(g["id"]) for g in store.manifest["groups"] if "/World/Sphere" in g["prims"])
    sun = -np.array([-1.0, -0.3, -0.5]) / np.linalg.norm([-1.0, -0.3, -0.5])  # towards the light
    view = -cam.view_axis
    centres = {"lit": sun + view, "terminator": np.cross(np.cross(sun, view), sun) + 0.05 * sun}
    out: dict = {"dense_factor": refine * refine}
    for name, c in centres.items():
        c = c / np.linalg.norm(c)
        # pixel-centre hits within the patch
        rng = np.random.default_rng(1)
        q = c + rng.uniform(-patch, patch, (40 * n_check, 3))
        xy, _ = cam.project(q)
        px, py = np.floor(xy[:, 0]) + 0.5, np.floor(xy[:, 1]) + 0.5
        o, d = cam.rays_through(px, py)
        hit = rs.intersect(o, d)
        ok = np.flatnonzero(hit["mesh"] >= 0)
        mi, pr, u, v = hit["mesh"][ok], hit["prim"][ok], hit["u"][ok], hit["v"][ok]
        pos = hit_positions_on_triangles(scene.meshes, mi, pr, u, v)
        near = np.linalg.norm(pos - c, axis=1) < patch
        sel = np.flatnonzero(near)[:n_check]
        pos = pos[sel]
        nrm = shading_normals(scene.meshes, mi[sel], pr[sel], u[sel], v[sel], hit["ng"][ok][sel]).astype(np.float32)
        E = rig.irradiance(pos, nrm, mat.eta, rs)
        groups = np.full(len(pos), gid, np.int32)
        # the dense reference cloud, on the triangles within reach of the patch
        reach = patch + float(prof.max_radius) + 4 * spacing
        tri_c = sphere.points[sphere.triangles].mean(axis=1)
        keep = np.linalg.norm(tri_c - c, axis=1) < reach
        sub = MeshInstance(prim_path=sphere.prim_path, points=sphere.points, triangles=sphere.triangles[keep],
                           normals=sphere.normals[keep], material=mat, group=sphere.group)
        smp = sample_surface([sub], spacing / refine, seed=7)
        sp = np.asarray(smp.positions, np.float64)
        sn = np.asarray(smp.normals, np.float32)
        se = rig.irradiance(sp, sn, mat.eta, rs)
        dense = PointCloud(sp, sn, np.asarray(smp.areas, np.float32), se, np.full(len(sp), gid, np.int32))
        ref = brute_force_exitance(dense, prof, pos, groups)
        lum = ref.sum(axis=1) > 1e-3 * ref.sum(axis=1).max()

        def stats(m, r):
            rel = np.abs(m - r)[lum] / r[lum]
            return {"rel_rmse_pct": (100 * np.sqrt(np.mean(rel**2, axis=0))).round(2).tolist(),
                    "p99_pct": (100 * np.percentile(rel, 99, axis=0)).round(2).tolist()}

        res = {"points": int(lum.sum()), "dense_points": int(len(sp))}
        for disk in (True, False):
            res["disk" if disk else "plain"] = stats(Integrator(cloud, prof, disk=disk).exitance(pos, nrm, E, groups),
                                                     ref)
        bf = brute_force_exitance(cloud, prof, pos, groups)
        res["tree"] = stats(Integrator(cloud, prof, disk=False).exitance(pos, nrm, E, groups), bf)
        out[name] = res
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", default="1920x1080")
    ap.add_argument("--tiles", default="4x4")
    ap.add_argument("--spp", default="1,2,4")
    ap.add_argument("--triangles", type=int, default=100_000)
    ap.add_argument("--growth", type=float, default=10.0, help="cloud growth factor for the memory run")
    ap.add_argument("--memory-tile", type=int, default=None, help="tile of the memory run (default: a central one)")
    ap.add_argument("--threads", type=int, default=0, help="integrator threads per tile (0 = all cores)")
    ap.add_argument("--tiles-per-spp", default="0",
                    help="how many tiles (centre first) to run at each spp, e.g. 4,2,1; 0 = every tile")
    ap.add_argument("--refine", type=int, default=4, help="reference spacing = bench spacing / REFINE")
    ap.add_argument("--render-spp", default="", help="also time pointsss.render of the whole frame at these spp, "
                                                     "e.g. 1 (bake + every tile in --jobs workers + assembly)")
    ap.add_argument("--jobs", type=int, default=None, help="render workers (default: the CPUs allotted to this process)")
    ap.add_argument("--skip-tiles", action="store_true", help="skip the per-tile runs, error and memory parts")
    ap.add_argument("--out", default=None, help="work directory (default: a temporary one)")
    args = ap.parse_args()

    from pointsss.bake.bake import bake
    from pointsss.scene.camera import parse_resolution, parse_tiles

    res = parse_resolution(args.resolution)
    tiles = parse_tiles(args.tiles)
    spps = [int(s) for s in args.spp.split(",")]
    work = Path(args.out or tempfile.mkdtemp(prefix="bench_evaluate_"))
    work.mkdir(parents=True, exist_ok=True)
    cmd = " ".join(shlex.quote(a) for a in [Path(sys.executable).name, "bench/bench_evaluate.py", *sys.argv[1:]])
    print(f"# bench_evaluate\nmachine: {machine()}\ncommand: {cmd}\n")

    stage = work / "sphere.usda"
    n_tri = build_stage(stage, args.triangles)
    t0 = time.perf_counter()
    b = bake(stage, 1, work / "cloud", camera="/World/Camera", resolution=res)
    bake_s = time.perf_counter() - t0
    n_points = int(b.stats["counts"]["samples"])
    print(f"scene: UV sphere, {n_tri} triangles; frame {res[0]}x{res[1]}, tiles {tiles[0]}x{tiles[1]}")
    print(f"cloud: {n_points} points, {b.manifest['counts']['chunks']} chunks, "
          f"{b.stats['disk']['bytes_on_disk'] / 1e6:.1f} MB on disk, bake {bake_s:.1f} s\n")

    if args.render_spp:
        from pointsss.shot.render import render
        from pointsss.resources import allotted_cpus

        print("| spp | frame shading points | render wall s (bake + tiles + assembly) | points/s | tiles, jobs |")
        print("|---|---|---|---|---|")
        for spp in (int(v) for v in args.render_spp.split(",")):
            t0 = time.perf_counter()
            (frame,) = render(stage, "1", work / f"render{spp}", tiles=tiles, spp=spp, camera="/World/Camera",
                              resolution=res, jobs=args.jobs)
            secs = time.perf_counter() - t0
            rec = json.loads((work / f"render{spp}" / "stats" / "0001" / "frame.stats.json").read_text())
            pts = rec["counts"]["shading_points"]
            print(f"| {spp} | {pts} | {secs:.0f} | {pts / secs / 1e3:.1f} k | {tiles[0]}x{tiles[1]}, "
                  f"{args.jobs or allotted_cpus()} |")
        print()
    if args.skip_tiles:
        return

    n_tiles = tiles[0] * tiles[1]
    frame_hits = count_hits(stage, res)
    counts = [int(c) for c in args.tiles_per_spp.split(",")]
    counts += [counts[-1]] * (len(spps) - len(counts))
    # the frame's centre tiles carry most of the sphere: take those first
    centre = sorted(range(n_tiles), key=lambda i: (abs(i % tiles[0] - (tiles[0] - 1) / 2)
                                                   + abs(i // tiles[0] - (tiles[1] - 1) / 2), i))
    print(f"frame: {frame_hits} pixels see the sphere (shading points = that x spp)\n")
    print("| spp | tiles run | shading points | points/s over the tiles run | tile points/s min / max "
          "| frame s (est.) | peak RSS per tile MB | rays % | E(x) % | kNN % | traversal % | store read % | other % |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for spp, n_run in zip(spps, counts):
        which = sorted(centre[:n_run]) if 0 < n_run < n_tiles else list(range(n_tiles))
        recs = [run_tile(stage, work / "cloud", i, tiles, res, spp, work / f"t{spp}_{i}.exr", args.threads)
                for i in which]
        pts = sum(r["counts"]["shading_points"] for r in recs)
        secs = sum(tile_seconds(r) for r in recs)
        rates = [r["counts"]["shading_points"] / tile_seconds(r) for r in recs if r["counts"]["shading_points"]]
        split = {ph: sum(wall(r, ph) for r in recs) for ph in ("camera_rays", "irradiance", "knn", "traversal",
                                                               "store_read")}
        peak = max(r["memory"]["peak_rss_bytes"] for r in recs) / 1e6
        pct = {k: 100 * v / secs for k, v in split.items()}
        rate = pts / secs
        print(f"| {spp} | {len(which)} of {n_tiles} | {pts} | {rate / 1e3:.1f} k | {min(rates) / 1e3:.1f} k / "
              f"{max(rates) / 1e3:.1f} k | {frame_hits * spp / rate:.0f} | {peak:.0f} | {pct['camera_rays']:.0f} | "
              f"{pct['irradiance']:.0f} | {pct['knn']:.0f} | {pct['traversal']:.0f} | {pct['store_read']:.0f} | "
              f"{100 - sum(pct.values()):.0f} |")
    print("(frame s (est.) = the frame's shading points / the rate over the tiles run, one tile after another on "
          "this machine; 'other' = scene reading and EXR writing)")

    t0 = time.perf_counter()
    err = integrator_error(stage, work / "cloud", res, refine=args.refine)
    print(f"\nerror of M(x) per channel R/G/B at pixel-centre hits (the same at every spp), against brute force "
          f"over a cloud {err['dense_factor']}x denser ({time.perf_counter() - t0:.0f} s):")
    for patch in ("lit", "terminator"):
        e = err[patch]
        print(f"  {patch} patch, {e['points']} points, reference {e['dense_points']} points:")
        for name in ("disk", "plain"):
            print(f"    {name:5s}: rel. RMSE {e[name]['rel_rmse_pct']} %, p99 {e[name]['p99_pct']} %")
        print(f"    tree error alone (plain against brute force on the bench cloud): rel. RMSE "
              f"{e['tree']['rel_rmse_pct']} %, p99 {e['tree']['p99_pct']} %")

    # memory: grow the cloud 10x out of view; the tile's memory should not follow
    tile = args.memory_tile if args.memory_tile is not None else (tiles[1] // 2) * tiles[0] + tiles[0] // 2
    sphere_area = 4 * math.pi
    big = work / "sphere_big.usda"
    build_stage(big, args.triangles, extra_area=(args.growth - 1.0) * sphere_area)
    bake(big, 1, work / "cloud_big", camera="/World/Camera", resolution=res, cull=False)
    print(f"\nmemory, tile {tile} at 1 spp, cloud grown out of view:")
    print("| cloud points | chunks read / total | MB read | cloud in memory MB | peak RSS MB |")
    print("|---|---|---|---|---|")
    for st, cl in ((stage, work / "cloud"), (big, work / "cloud_big")):
        from pointsss.cloud.store import open_cloud

        r = run_tile(st, cl, tile, tiles, res, 1, work / "mem.exr", args.threads)
        n = open_cloud(cl).n_points
        print(f"| {n} | {r['disk']['chunks_read']} / {r['disk']['chunks_total']} | {r['disk']['bytes_read'] / 1e6:.2f} "
              f"| {r['memory'].get('cloud_bytes', 0) / 1e6:.2f} | {r['memory']['peak_rss_bytes'] / 1e6:.0f} |")
    print(f"\nwork directory: {work}")


if __name__ == "__main__":
    main()
