"""Memory of an instanced shot: a prototype is kept once, with a transform per placement, through the
scene reader, the cloud's scene arrays and the ray scene; its placements make world copies only when
something looks at them closely (an SSS mesh sampled, lit or hit by a camera ray), and frames stay
the same bytes whichever way the meshes come."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from script_module import load_script

import pointsss
from pointsss.cloud.scene_cache import POINTS, RECORDS, TRIANGLES, read_scene
from pointsss.cloud.store import open_cloud
from pointsss.evaluate.exr import read_exr
from pointsss.evaluate.tile import SCENE_CACHE, evaluate_tile
from pointsss.lighting import RayScene
from pointsss.scene import load_scene, open_stage
from pointsss.scene.mesh import PlacedMesh

ROOT = Path(__file__).resolve().parents[1]
RES = (96, 54)


def _bench():
    return load_script(ROOT / "bench" / "bench_shot.py", "pointsss_bench_shot_memory")


def _chess(directory: Path, *, captured: int = 4) -> dict:
    """The bench's chess shot, small: 16 instanceable subdivision pieces behind payloads (4 in marble),
    a PointInstancer of ``captured`` pieces, a subdivision table, lights and a camera."""
    return _bench().build_shot(directory, kind="chess", pieces=16, segments=6, sss_pieces=4, captured=captured,
                               resolution=RES)


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("full_shot_memory")
    info = _chess(d / "shot")
    res = pointsss.bake(info["path"], 1, d / "cloud", samples_per_mfp=0.25)
    return d, info, res


def _body(store) -> dict:
    return json.loads(zlib.decompress(store.read_extra(RECORDS).tobytes()))


def test_the_store_keeps_each_prototype_once_and_a_transform_per_placement(shot):
    d, info, res = shot
    store = open_cloud(res.path)
    section = store.manifest["scene"]
    body = _body(store)
    placed = [r for r in body["meshes"] if r.get("prototype") is not None]
    own = [r for r in body["meshes"] if r.get("prototype") is None]
    assert section["prototypes"] == len(body["prototypes"]) >= 2
    # the 8 ebony pawns share one prototype, the 2 captured marble pawns another (the back rank's pieces
    # differ in kind or look, and are meshes of their own)
    assert len(placed) >= 10
    uses = np.bincount([r["prototype"] for r in placed], minlength=section["prototypes"])
    assert (uses >= 2).all()
    # rows: the meshes of their own plus each prototype once, whatever the number of its placements
    stored = sum(r["triangles"] for r in own) + sum(p["triangles"] for p in body["prototypes"])
    assert len(store.read_extra(TRIANGLES)) == section["stored_triangles"] == stored
    assert len(store.read_extra(POINTS)) == section["stored_vertices"]
    traced = sum(r["triangles"] for r in own) + sum(body["prototypes"][r["prototype"]]["triangles"] for r in placed)
    assert section["triangles"] == traced > section["stored_triangles"]
    assert all(len(r["transform"]) == 16 and "vertices" not in r for r in placed)


def test_more_placements_of_the_same_prototypes_store_no_more_triangles(tmp_path):
    sizes = {}
    for n in (4, 12):
        info = _chess(tmp_path / f"shot{n}", captured=n)
        res = pointsss.bake(info["path"], 1, tmp_path / f"cloud{n}", samples_per_mfp=0.25, camera_cap=False)
        sizes[n] = res.manifest["scene"]
    assert sizes[12]["triangles"] > sizes[4]["triangles"]
    assert sizes[12]["stored_triangles"] == sizes[4]["stored_triangles"]
    assert sizes[12]["stored_vertices"] == sizes[4]["stored_vertices"]


def test_placements_share_the_prototype_and_make_the_world_arrays_the_reader_made_before(shot):
    d, info, res = shot
    settings = res.manifest["settings"]["scene"]
    meshes = load_scene(open_stage(info["path"]), 1.0, purposes=tuple(settings["purposes"]),
                        spacing=settings["spacing"], subdiv_levels=settings.get("subdiv_levels")).meshes
    placed = [m for m in meshes if isinstance(m, PlacedMesh)]
    assert len(placed) == info["instances"] + 3  # every piece and the board's 3 meshes: similar placements
    uses = np.bincount([m.prototype for m in placed])
    shared = [m for m in placed if uses[m.prototype] >= 2]
    assert len(shared) >= 10
    rs = RayScene(meshes)
    rs.commit()
    # the ray scene takes the shared ones as Embree instances of their prototypes, the others as their
    # own triangles: no world copy kept either way
    assert not any(m.world_arrays_made for m in placed)
    assert rs._embree.n_prototypes == len({m.prototype for m in shared})
    for m in placed:
        a, t = m.transform[:3, :3], m.transform[3, :3]
        # the expressions the reader used for every placement before: the same bits
        assert m.points.tobytes() == (m.local_points @ a + t).tobytes()
        rotation = (a / abs(np.linalg.det(a)) ** (1.0 / 3.0)).astype(np.float32)
        assert m.normals.dtype == np.float32 and m.normals.shape == (len(m.triangles), 3, 3)
        np.testing.assert_allclose(m.normals, (m.local_normals.reshape(-1, 3) @ rotation).reshape(-1, 3, 3))
        np.testing.assert_allclose(np.linalg.norm(m.normals, axis=2), 1.0, atol=1e-5)
    same = [m for m in placed if m.prototype == shared[0].prototype]
    assert len(same) >= 2
    assert all(m.local_points is same[0].local_points and m.triangles is same[0].triangles for m in same)


def test_the_scene_from_the_store_is_the_scene_from_the_stage(shot):
    d, info, res = shot
    settings = res.manifest["settings"]["scene"]
    want = load_scene(open_stage(info["path"]), 1.0, purposes=tuple(settings["purposes"]),
                      spacing=settings["spacing"], subdiv_levels=settings.get("subdiv_levels")).meshes
    got = read_scene(open_cloud(res.path))
    assert [m.prim_path for m in got] == [m.prim_path for m in want]
    for a, b in zip(got, want, strict=True):
        if a.prototype is not None:  # a placement of one of the store's prototypes (a lone one is a mesh of its own)
            assert isinstance(a, PlacedMesh) and isinstance(b, PlacedMesh)
            assert a.transform.tobytes() == b.transform.tobytes()
            assert a.local_points.tobytes() == b.local_points.tobytes()
        for field in ("points", "triangles", "normals"):
            x, y = getattr(a, field), getattr(b, field)
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), (a.prim_path, field)
    # the placements of one prototype share its arrays, as the reader's do
    placed = [m for m in got if isinstance(m, PlacedMesh)]
    assert len(placed) >= 10
    same = [m for m in placed if m.prototype == placed[0].prototype]
    assert len(same) >= 2
    assert all(m.local_points is same[0].local_points and m.triangles is same[0].triangles for m in same)


def _tile(stage: str, cloud: Path, out: Path, **kw) -> dict:
    SCENE_CACHE.clear()  # each tile as a fresh process sees it
    return evaluate_tile(stage, 1, cloud, 0, (1, 1), out, time_metadata=False, **kw)


def test_an_instanced_tile_from_the_store_is_byte_identical_to_one_from_the_stage(shot, tmp_path):
    d, info, res = shot
    a = _tile(info["path"], res.path, tmp_path / "cloud.exr")
    assert a["settings"]["scene_from"] == "cloud"
    # the occluding placements never made world copies in the tile: only what camera rays hit did
    (meshes, _rig, _ray_scene), = SCENE_CACHE._entries.values()
    occluders = [m for m in meshes if isinstance(m, PlacedMesh) and not m.is_sss]
    assert occluders and not any(m.world_arrays_made for m in occluders)
    b = _tile(info["path"], res.path, tmp_path / "stage.exr", scene_from="stage")
    assert b["settings"]["scene_from"] == "stage"
    assert a["counts"]["shading_points"] > 60 and a["counts"]["scene_triangles"] == b["counts"]["scene_triangles"]
    assert (tmp_path / "cloud.exr").read_bytes() == (tmp_path / "stage.exr").read_bytes()
    x = read_exr(tmp_path / "cloud.exr")
    assert float(np.nanmax(x.channels["A"])) > 0.0 and float(np.nanmax(x.channels["R"])) > 0.0


def test_the_refinement_follows_the_sample_spacing_and_occluders_follow_their_shadows(tmp_path):
    from pointsss.bake.density import OCCLUDER_MAX_LEVEL

    info = _chess(tmp_path / "shot")
    levels = {}
    for k in (0.25, 4.0):
        res = pointsss.bake(info["path"], 1, tmp_path / f"cloud{k}", samples_per_mfp=k, camera_cap=False)
        levels[k] = res.manifest["settings"]["refinement"]
    coarse, fine = levels[0.25], levels[4.0]
    top = lambda summary: max(int(lvl) for lvl in summary)  # noqa: E731
    assert top(fine["sss"]) > top(coarse["sss"])  # finer samples, finer SSS surfaces
    assert top(fine["occluders"]) <= OCCLUDER_MAX_LEVEL
    assert top(coarse["occluders"]) <= top(fine["occluders"])


def test_placed_bounds_and_partial_placements_are_the_bits_of_the_whole_placement():
    from pointsss.scene.mesh import place_normals, place_points, placed_bounds

    rng = np.random.default_rng(5)
    local = rng.normal(size=(20000, 3)) * [3.0, 1.0, 0.2]
    local[:500, 2] = 0.0  # a flat bottom: many points tie for the lowest
    normals = rng.normal(size=(3000, 3, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    for k in range(6):
        a = np.linalg.qr(rng.normal(size=(3, 3)))[0] * (0.5 + k)  # rotation (or mirror) times a scale
        m = np.eye(4)
        m[:3, :3] = a
        m[3, :3] = rng.normal(size=3) * 10.0 ** k  # up to 1e5 from the origin
        world = place_points(local, m)
        lo, hi = placed_bounds(local, m)
        assert lo.tobytes() == world.min(axis=0).tobytes() and hi.tobytes() == world.max(axis=0).tobytes()
        mesh = PlacedMesh(prim_path="/P", prototype=0, local_points=local, triangles=np.zeros((3000, 3), np.int32),
                          local_normals=normals, transform=m)
        ids = rng.integers(0, len(local), (257, 3))
        tri = rng.integers(0, len(normals), 311)
        got_p, got_n = mesh.points_at(ids), mesh.normals_at(tri)
        assert not mesh.world_arrays_made  # only the rows asked for were placed
        assert got_p.tobytes() == world[ids].tobytes()
        assert got_n.tobytes() == place_normals(normals, m)[tri].tobytes() == mesh.normals[tri].tobytes()


def test_the_bake_reads_what_it_needs_of_an_sss_placement_without_keeping_world_copies(shot):
    from pointsss.bake.density import mesh_bounds
    from pointsss.bake.sampling import sample_surface
    from pointsss.lighting.terminator import mesh_shadow_origins
    from pointsss.scene.mesh import MeshInstance

    d, info, res = shot
    settings = res.manifest["settings"]["scene"]
    meshes = load_scene(open_stage(info["path"]), 1.0, purposes=tuple(settings["purposes"]),
                        spacing=settings["spacing"], subdiv_levels=settings.get("subdiv_levels")).meshes
    sss = [m for m in meshes if isinstance(m, PlacedMesh) and m.is_sss]
    assert len(sss) >= 4
    # the same meshes with their world arrays made up front, as the reader made every mesh before
    flat = [MeshInstance(prim_path=m.prim_path, points=m.world_points(), triangles=m.triangles,
                         normals=m.world_normals(), material=m.material, group=m.group) for m in sss]
    for a, b in zip(sss, flat, strict=True):
        assert [x.tobytes() for x in mesh_bounds(a)] == [x.tobytes() for x in mesh_bounds(b)]
        assert a.triangle_areas().tobytes() == b.triangle_areas().tobytes()
    got = sample_surface(sss, 0.3, 7)
    want = sample_surface(flat, 0.3, 7)
    assert got.positions.tobytes() == want.positions.tobytes() and got.normals.tobytes() == want.normals.tobytes()
    args = (got.mesh_index, got.triangle, got.positions, got.barycentric)
    assert mesh_shadow_origins(sss, *args).tobytes() == mesh_shadow_origins(flat, *args).tobytes()
    assert not any(m.world_arrays_made for m in sss)


def test_a_mesh_that_only_names_a_prototype_is_stored_with_its_own_normals(tmp_path):
    """A MeshInstance (not a PlacedMesh) with prototype, local points and transform keeps the world
    normals it was given: the store writes it as a mesh of its own."""
    from pointsss.cloud.scene_cache import write_scene
    from pointsss.scene.mesh import MeshInstance

    local = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    tris = np.array([[0, 1, 2]], np.int32)
    meshes = []
    for k in range(2):
        xf = np.eye(4)
        xf[3, 0] = 3.0 * k
        meshes.append(MeshInstance(prim_path=f"/M{k}", points=local + xf[3, :3], triangles=tris,
                                   normals=np.full((1, 3, 3), [0, 0, 1], np.float32), prototype=0,
                                   local_points=local, transform=xf))
    written = {}
    section = write_scene(lambda name, a, rows: written.__setitem__(name, a), meshes,
                          {"stage_hash": None, "frame": 1.0, "time_code": 1.0, "settings": {}, "variants": {}})
    assert section["prototypes"] == 0 and section["stored_triangles"] == 2
    assert written["scene/vertex_normals"].tolist() == [[0.0, 0.0, 1.0]] * 6
