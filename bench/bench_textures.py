"""Benchmark of textured materials: what reading the SSS inputs from textures
costs against the same plane with constant inputs, and how close a
half-textured plane comes to the constant planes of its two colours.

Scene (tests/test_textures.py's): a 10 x 8 plane with primvars:st, a
standard_surface (mean free path 0.1), a sun straight down, the camera 10
above. "constant": constant inputs; "colour": subsurface_color from a 256 x
256 noise EXR through UsdUVTexture; "colour+scale": subsurface_scale too,
from a noise EXR of 0.05 to 0.15 (the reach per point changes); "half": the
colour texture's left half (0.8, 0.5, 0.3), right half (0.3, 0.6, 0.2),
compared with the constant planes of those colours, column by column.

Run:

    .venv/bin/python bench/bench_textures.py [--resolution 480x320] [--spacing 0.02]
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from _machine import machine  # noqa: E402 - bench/ is the script's own folder


def noise_stage(base: Path, name: str) -> str:
    import scenes
    import test_textures as tt
    from pxr import Sdf, UsdShade

    rng = np.random.default_rng(7)
    stage = scenes.make_stage(base / f"{name}.usda")
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS", radius=(1.0, 1.0, 1.0), scale=tt.MFP)
    surf = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/SSS/Surface"))
    if name != "constant":
        colour = tt.write_image(base / "colour.exr", rng.uniform(0.2, 0.9, (256, 256, 3)).astype(np.float32))
        surf.GetInput("subsurface_color").ConnectToSource(tt.uv_texture(stage, "/World/Looks/SSS", "C", colour))
    if name == "colour+scale":
        scale = tt.write_image(base / "scale.exr", rng.uniform(0.05, 0.15, (256, 256, 1)).astype(np.float32))
        surf.GetInput("subsurface_scale").ConnectToSource(
            tt.uv_texture(stage, "/World/Looks/SSS", "S", scale, output="r", out_type=Sdf.ValueTypeNames.Float))
    mesh = scenes.add_plane(stage, "/World/Plane", tt.PLANE, 4, material=mat)
    tt.add_st(mesh)
    scenes.add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=1.0)
    scenes.add_camera(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    return str(stage.GetRootLayer().realPath)


def render(stage: str, out: Path, resolution: tuple[int, int], spacing: float) -> dict:
    import pointsss
    from pointsss.evaluate import read_exr

    t0 = time.perf_counter()
    (frame,) = pointsss.render(stage, 1, out, tiles=(1, 1), spacing=spacing, resolution=resolution,
                               time_metadata=False, jobs=1, edge_samples=0)
    wall = time.perf_counter() - t0
    tile = json.loads(next(out.rglob("tile.0.stats.json")).read_text())
    bake = json.loads(next(out.rglob("bake.stats.json")).read_text())
    img = read_exr(frame).channels
    return {"wall_s": wall, "tile": tile, "bake": bake, "rgb": np.stack([img[c] for c in "RGB"], axis=-1)}


def phases(rec: dict) -> dict[str, float]:
    return {k: round(v["wall_s"], 3) for k, v in rec["phases"].items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="480x320")
    ap.add_argument("--spacing", type=float, default=0.02)
    ap.add_argument("--repeats", type=int, default=3, help="runs of each material, interleaved; the fastest counts")
    args = ap.parse_args()
    res = tuple(int(v) for v in args.resolution.lower().split("x"))
    import test_textures as tt

    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        names = ("constant", "colour", "colour+scale")
        stages = {name: noise_stage(base, name) for name in names}
        runs: dict[str, dict] = {}
        for rep in range(max(1, args.repeats)):  # interleaved, so that a busy spell hits every material
            for name in names:
                r = render(stages[name], base / f"{name.replace('+', '_')}_{rep}", res, args.spacing)
                r["tile_s"] = sum(v["wall_s"] for v in r["tile"]["phases"].values())
                if name not in runs or r["tile_s"] < runs[name]["tile_s"]:
                    runs[name] = r
        print("# constant inputs; subsurface_color textured; subsurface_color and subsurface_scale textured "
              f"(scale 0.05-0.15 around the constant 0.1) (1 tile, 1 job, fastest of {max(1, args.repeats)})")
        for name, r in runs.items():
            sp = r["tile"]["counts"].get("shading_points", 0)
            ev = r["tile_s"]
            print(f"{name:12s} render {r['wall_s']:.2f} s, bake {sum(v['wall_s'] for v in r['bake']['phases'].values()):.2f} s "
                  f"({r['bake']['counts'].get('samples', 0)} points), tile {ev:.3f} s for {sp} shading points "
                  f"({1e6 * ev / max(sp, 1):.1f} us each); tile phases {phases(r['tile'])}")
        # the half-textured plane against the constant planes of its halves
        tex = tt.half_image(base / "half.exr")
        half = {}
        for name, file, colour in (("half", tex, tt.COLOUR_A), ("a", None, tt.COLOUR_A), ("b", None, tt.COLOUR_B)):
            stage = tt.textured_plane_stage(base / f"{name}.usda", file, colour=colour)
            half[name] = render(stage, base / f"r_{name}", res, args.spacing)["rgb"]
        w = res[0]
        x = (np.arange(w) + 0.5 - 0.5 * w) * (7.2 / w)  # scene units from the seam (7.2 visible)
        ref = np.where((x < 0)[None, :, None], half["a"], half["b"])
        err = np.max(np.abs(half["half"] / ref - 1.0), axis=(0, 2))
        print("# half-textured plane: max relative error against the constant plane of each half, by distance "
              "from the seam (mean free path 0.1)")
        for d in (0.1, 0.25, 0.5, 1.0, 2.0, 3.0):
            sel = np.abs(x) >= d
            print(f"|x| >= {d:4.2f}: {float(err[sel].max()):.2e}")
    print("machine:", machine())
    print("command:", " ".join(shlex.quote(a) for a in [".venv/bin/python", "bench/bench_textures.py", *sys.argv[1:]]))


if __name__ == "__main__":
    main()
