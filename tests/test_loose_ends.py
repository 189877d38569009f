"""Small user-facing fixes: the render's result line printed once wherever stdout goes; Embree's
scene-build errors as clear pointsss errors; edge-correction probes lit by their own mesh's
light links."""

from __future__ import annotations

import os
import pty
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scenes import make_plane_stage

EXE = str(Path(sys.executable).with_name("pointsss"))
RENDER = ["--frames", "1", "--tiles", "1x1", "--resolution", "16x12", "--spacing", "0.5", "--jobs", "1"]


@pytest.fixture(scope="module")
def plane_shot(tmp_path_factory) -> str:
    # no render settings and one camera: the render says which camera it takes, in a notice
    return make_plane_stage(tmp_path_factory.mktemp("shot") / "plane.usda", size=4.0)


def test_render_to_a_file_prints_its_result_line_and_notice_once(plane_shot, tmp_path):
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(out, "w") as fo, open(err, "w") as fe:
        proc = subprocess.run([EXE, "render", plane_shot, "--out", str(tmp_path / "r"), *RENDER], stdout=fo,
                              stderr=fe, stdin=subprocess.DEVNULL, timeout=600)
    text, errors = out.read_text(), err.read_text()
    assert proc.returncode == 0, errors
    result = [line for line in text.splitlines() if "rendered 1 frame in" in line]
    assert len(result) == 1, text
    assert result[0].endswith(f"-> {tmp_path / 'r'}")
    assert text.splitlines().count(str(tmp_path / "r" / "plane.0001.exr")) == 1
    notices = [line for line in errors.splitlines() if "has no render settings" in line]
    assert len(notices) == 1, errors  # the render's and not again its worker's


def test_render_on_a_terminal_prints_its_result_line_once(plane_shot, tmp_path):
    main, child = pty.openpty()
    proc = subprocess.Popen([EXE, "render", plane_shot, "--out", str(tmp_path / "r"), *RENDER], stdout=child,
                            stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, env={**os.environ, "COLUMNS": "200"})
    os.close(child)
    chunks = []
    while True:
        try:
            data = os.read(main, 65536)
        except OSError:  # the terminal closed with the process
            break
        if not data:
            break
        chunks.append(data)
    os.close(main)
    assert proc.wait(timeout=600) == 0
    text = b"".join(chunks).decode(errors="replace")
    assert text.count("rendered 1 frame in") == 1, text



# -- Embree's scene-build errors -----------------------------------------------------------------------


def grid_mesh(path: str, n: int = 64, z: float = 0.0):
    """A flat n x n grid of 2 n^2 triangles at height z (a real mesh, big enough for a BVH of its own)."""
    from pointsss.scene.mesh import MeshInstance
    from scenes import plane_arrays

    pts, counts, idx = plane_arrays(10.0, n)
    pts = np.asarray(pts, np.float64) + [0.0, 0.0, z]
    quads = np.asarray(idx, np.int32).reshape(-1, 4)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return MeshInstance(path, pts, tris, np.tile([0.0, 0.0, 1.0], (len(tris), 3, 1)).astype(np.float32))


def test_embree_out_of_memory_is_a_resource_error_naming_the_scene():
    """Embree's memory monitor refuses what the build asks for past the limit: Embree's own out-of-memory
    error, as a full machine gives it, comes back as ResourceError (exit 9), not an internal error."""
    from pointsss.errors import ResourceError
    from pointsss.lighting import RayScene

    meshes = [grid_mesh("/World/Small", 4), grid_mesh("/World/Hero/Body", 96, z=1.0)]
    scene = RayScene(meshes, memory_limit_bytes=64 * 1024)
    with pytest.raises(ResourceError) as err:
        scene.commit()
    text = str(err.value)
    assert "out of memory building the ray scene of 2 meshes, 18,464 triangles" in text, text
    assert "the largest /World/Hero/Body, 18,432 triangles" in text and "node with more memory" in text
    assert err.value.exit_code == 9 and isinstance(err.value, MemoryError)
    # a query that builds the scene on first use says the same
    lazy = RayScene(meshes, memory_limit_bytes=64 * 1024)
    with pytest.raises(ResourceError, match="out of memory building the ray scene"):
        lazy.occluded(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))
    # within the limit the same scene builds and answers
    roomy = RayScene(meshes, memory_limit_bytes=1 << 30)
    assert roomy.occluded(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])).tolist() == [True]


def test_embree_error_texts_map_to_clear_errors():
    """The texts pointsss._core.EmbreeError carries, as the binding writes them ("Embree (<step>): <kind>:
    <message>"): refused geometry names the prim (StageError), out of memory the scene (ResourceError);
    anything else is left as it is (an internal error: a bug)."""
    from pointsss import _core
    from pointsss.errors import ResourceError, StageError
    from pointsss.lighting.rays import embree_error

    assert issubclass(_core.EmbreeError, RuntimeError)
    bad = embree_error(_core.EmbreeError("Embree (mesh geometry): invalid argument: invalid vertex buffer"),
                       scene="3 meshes", prim="/World/Broken")
    assert isinstance(bad, StageError)
    assert str(bad).startswith("mesh /World/Broken: Embree refuses its geometry (invalid argument "
                               "(invalid vertex buffer), while adding mesh geometry)")
    oom = embree_error(_core.EmbreeError("Embree (BVH build): out of memory"), scene="3 meshes")
    assert isinstance(oom, ResourceError) and "the ray scene of 3 meshes" in str(oom)
    assert isinstance(embree_error(MemoryError(), scene="3 meshes"), ResourceError)
    assert embree_error(RuntimeError("something else"), scene="3 meshes") is None
    assert embree_error(_core.EmbreeError("Embree (BVH build): unsupported CPU"), scene="3 meshes") is None


def test_the_exit_code_table_lists_out_of_memory(capsys):
    from pointsss.cli.main import main

    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "    9  out of memory" in out
    farm = (Path(__file__).parents[1] / "docs" / "farm.md").read_text()
    assert "| 9 | out of memory" in farm



def flattened_instances_stage(path: Path) -> str:
    """An SSS plane under a PointInstancer of boxes (not SSS) at z = 1: one box as modelled, one scaled
    nearly flat (a card), one scaled to almost nothing (a way to hide an instance); a sun from +Z."""
    from pxr import Gf, UsdGeom, Vt

    from scenes import add_box, add_distant_light, add_plane, add_sss_material, make_stage

    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/Skin", scale=0.05)
    add_plane(stage, "/World/Skin", 6.0, 4, material=mat)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    add_box(stage, "/World/Scatter/Protos/Box", size=1.0)
    inst.CreatePrototypesRel().SetTargets(["/World/Scatter/Protos/Box"])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0, 0, 0]))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(-2, 0, 1), Gf.Vec3f(0, 0, 1), Gf.Vec3f(2, 0, 1)]))
    inst.CreateScalesAttr(Vt.Vec3fArray([Gf.Vec3f(1, 1, 1), Gf.Vec3f(1, 1, 1e-20), Gf.Vec3f(1e-20, 1e-20, 1e-20)]))
    add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0))
    stage.GetRootLayer().Save()
    return str(path)


def test_instances_scaled_flat_or_to_nothing_go_in_as_plain_triangles(tmp_path):
    """Embree takes rays into an instance by its inverse transform: a placement that collapses an axis
    (a card scaled flat, an instance scaled to 1e-20 to hide it) would hand it rays it cannot transform
    (the core's own instance of such a transform aborted the process on Embree's ray check). Those
    placements go in as world-space triangles; the scene still answers as modelled."""
    from pointsss.lighting import RayScene
    from pointsss.scene import load_scene, open_stage

    scene = load_scene(open_stage(flattened_instances_stage(tmp_path / "cards.usda")), 1)
    boxes = [m for m in scene.meshes if m.prim_path.startswith("/World/Scatter")]
    assert boxes[0].prototype is not None and boxes[2].prototype == boxes[0].prototype  # one shared prototype
    rays = RayScene(scene.meshes)
    assert rays._embree.n_prototypes == 0  # one sound placement left: no instance at all
    up = np.array([[0.0, 0.0, 1.0]] * 3)
    hits = rays.occluded(np.array([[-1.9, 0.1, 0.5], [0.1, 0.1, 0.5], [2.1, 0.1, 0.5]]), up)
    assert hits.tolist() == [True, True, False]  # the box and the card block, the vanished one does not


# -- edge-correction probes take their own mesh's light links ------------------------------------------


def linked_group_stage(path: Path, fill: str) -> str:
    """Planes /World/A (x < 0) and /World/B (x > 0) in one scatter group, a bar above both that two
    hard suns shadow onto them (two shadow edges on each plane); the second sun, /World/Fill, lights
    ``fill``: "B" (linked to B alone), "all", or "none" (no fill light)."""
    from pxr import UsdLux

    from scenes import add_box, add_camera, add_distant_light, add_plane, add_sss_material, make_stage

    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/Skin", scale=0.05)
    add_plane(stage, "/World/A", 4.0, 8, center=(-4.0, 0.0, 0.0), material=mat, group="skin")
    add_plane(stage, "/World/B", 4.0, 8, center=(4.0, 0.0, 0.0), material=mat, group="skin")
    add_box(stage, "/World/Bar", size=(14.0, 1.0, 0.1), center=(0.0, 0.0, 1.0))
    add_distant_light(stage, "/World/Key", direction=(0.0, 0.5, -1.0), intensity=1.0)
    if fill != "none":
        sun = add_distant_light(stage, "/World/Fill", direction=(0.0, -0.5, -1.0), intensity=2.0)
        if fill == "B":
            link = UsdLux.LightAPI(sun).GetLightLinkCollectionAPI()
            link.GetIncludeRootAttr().Set(False)
            link.GetIncludesRel().AddTarget("/World/B")
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 20.0))
    stage.GetRootLayer().Save()
    return str(path)


def shade(tmp_path: Path, fill: str, method: str) -> tuple[np.ndarray, dict]:
    import pointsss
    from pointsss.evaluate import evaluate_tile, read_exr

    stage = linked_group_stage(tmp_path / f"{fill}.usda", fill)
    pointsss.bake(stage, 1, tmp_path / f"cloud_{fill}", spacing=0.05)
    rec = evaluate_tile(stage, 1, tmp_path / f"cloud_{fill}", 0, (1, 1), tmp_path / f"{fill}.exr",
                        resolution=(144, 96), edge_method=method, time_metadata=False)
    img = read_exr(tmp_path / f"{fill}.exr").channels
    return np.stack([img["R"], img["G"], img["B"]], axis=-1), rec


@pytest.mark.parametrize("method", ["step", "line"])
def test_edge_probes_of_each_mesh_take_that_meshs_light_links(tmp_path, method):
    linked, rec = shade(tmp_path, "B", method)
    alone, _ = shade(tmp_path, "none", method)
    lit_all, _ = shade(tmp_path, "all", method)
    assert rec["counts"]["edge_corrected_points"] > 0
    a, b = slice(0, 60), slice(84, 144)  # image columns over A and over B, away from the gap between them
    # the fill light reaches B and not A ...
    assert np.abs(linked[:, b] - alone[:, b]).max() > 0.05
    # ... so A's points (probes included) are lit as without it, B's as with it lighting everything
    np.testing.assert_allclose(linked[:, a], alone[:, a], rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(linked[:, b], lit_all[:, b], rtol=1e-3, atol=1e-5)
