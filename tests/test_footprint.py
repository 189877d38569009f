"""The cloud's footprint: bytes per point in memory and on disk, and what the smaller encodings cost.

A 200 k point sphere baked as a shot would be: at most 48 bytes per point in memory (tree included)
and 12 on disk (scene included), with every quantisation error inside its closed-form bound.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import scenes
from pointsss import Integrator, PointCloud, profile_from_dict
from pointsss.bake import bake
from pointsss.cloud import store as st
from pointsss.cloud.manifest import manifest_id, new_manifest
from pointsss.cli.main import main as cli_main
from pointsss.cloud.octahedral import decode_octahedral, encode_octahedral
from pointsss.errors import CloudError, InputError
from pointsss.resume import cloud_verifies

MEMORY_BYTES_PER_POINT = 48
DISK_BYTES_PER_POINT = 12
POINTS = 200_000
# float32 rounding of a decoded value, relative
F32_ULP = 2.0 ** -23


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A 200 k point sphere, one distant light (half of it in shadow), baked with the default codec."""
    tmp = tmp_path_factory.mktemp("footprint")
    stage = scenes.make_sphere_stage(tmp / "sphere.usda", radius=1.0, n_lat=96, n_lon=192, camera=False)
    spacing = math.sqrt(4 * math.pi / POINTS)
    res = bake(stage, 1, tmp / "quantized", spacing=spacing)
    lossless = bake(stage, 1, tmp / "lossless", spacing=spacing, codec="lossless")
    return {"tmp": tmp, "quantized": res, "lossless": lossless, "spacing": spacing}


def test_memory_per_point_is_within_budget(baked):
    cloud = st.open_cloud(baked["quantized"].path).load()
    n = cloud.n_points
    assert n > 0.9 * POINTS
    assert cloud.nbytes / n <= MEMORY_BYTES_PER_POINT
    # a cloud built here, its input order kept, fits too; without the order it is 4 bytes smaller
    arrays = cloud.to_arrays()
    args = (cloud.positions, cloud.normals, cloud.areas, cloud.irradiance, cloud.groups)
    built = PointCloud(*args)
    lean = PointCloud(*args, keep_order=False)
    assert built.nbytes / n <= MEMORY_BYTES_PER_POINT
    assert built.nbytes - lean.nbytes == 4 * n
    assert arrays["normal"].dtype == np.uint16 and arrays["normal"].shape == (n, 2)
    with pytest.raises(InputError, match="keep_order=False"):
        lean.order


def test_disk_per_point_is_within_budget(baked):
    for which in ("quantized", "lossless"):
        rec = baked[which].manifest
        n = rec["counts"]["points"]
        names = set(rec["store"]["arrays"])
        assert not any(name.startswith("node_") for name in names), which  # the chunk trees are rebuilt
    rec = baked["quantized"].manifest
    n = rec["counts"]["points"]
    assert rec["store"]["version"] == st.STORE_VERSION
    # every file of the store, the baked scene included
    assert rec["store"]["bytes_on_disk"] / n <= DISK_BYTES_PER_POINT


def test_quantisation_errors_are_within_the_log_step_bound(baked):
    q = st.open_cloud(baked["quantized"].path)
    ref = st.open_cloud(baked["lossless"].path).load()
    back = q.load()
    assert back.n_points == ref.n_points
    for name, attr in (("irradiance", "irradiance"), ("area", "areas")):
        params = q.manifest["store"]["arrays"][name]["params"]
        step = params["log_step"]
        assert step <= st.LOG_STEP_MAX
        # a value rounds to the nearest point of a grid even in ln: |ln(x'/x)| <= step / 2
        bound = math.expm1(step / 2) + 2 * F32_ULP
        a, b = getattr(ref, attr).astype(np.float64), getattr(back, attr).astype(np.float64)
        assert np.array_equal(a == 0, b == 0), name
        nz = a > 0
        assert np.max(np.abs(b[nz] / a[nz] - 1)) <= bound, name
        assert bound < 1e-3  # the aim: under 0.1 %
    # positions: half a step of the chunk's box per axis
    box = q._small["chunk_box"].astype(np.float64)
    step = (box[:, 1] - box[:, 0]) / st.Q16
    chunk = np.arange(ref.n_points) // q.chunk_size
    err = np.abs(back.local_positions.astype(np.float64) - ref.local_positions)
    assert np.all(err <= step[chunk] * 0.5 + 4 * F32_ULP * np.abs(ref.local_positions).max())
    # normals and groups: the same codes in both codecs
    assert np.array_equal(back.to_arrays()["normal"], ref.to_arrays()["normal"])
    assert np.array_equal(back.groups, ref.groups)


def test_log_quantisation_bound_holds_over_many_decades():
    rng = np.random.default_rng(7)
    x = np.exp(rng.uniform(-30, 30, 100_000)).astype(np.float32)
    x[::97] = 0.0
    params = st.log_params(x)
    # 60 decades need a step of 60 ln(10) / 65534 < LOG_STEP_MAX: nothing is clamped
    assert params["log_step"] <= st.LOG_STEP_MAX
    y = st.decode_log_uint16(st.encode_log_uint16(x, params), params).astype(np.float64)
    nz = x > 0
    assert np.all(y[~nz] == 0)
    rel = np.abs(y[nz] / x[nz].astype(np.float64) - 1)
    assert rel.max() <= math.expm1(params["log_step"] / 2) + 2 * F32_ULP


def test_octahedral_normals_agree_with_the_core_and_stay_close():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(50_000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:6] = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    v = v.astype(np.float32)
    cloud = PointCloud(rng.uniform(-1, 1, (v.shape[0], 3)), v, np.full(v.shape[0], 0.01), np.ones((v.shape[0], 3)))
    codes = encode_octahedral(v)
    # the core's codes are numpy's, bit for bit (in the cloud's order)
    assert np.array_equal(cloud.to_arrays()["normal"], codes[cloud.order])
    back = decode_octahedral(codes).astype(np.float64)
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(back, v), axis=1), np.sum(back * v, axis=1)))
    assert angle.max() < 0.005
    assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-6)


@pytest.mark.parametrize("codec", ["lossless", "quantized"])
def test_every_array_round_trips(tmp_path, codec):
    rng = np.random.default_rng(11)
    n = 30_000
    p = rng.uniform(-5, 5, (n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    e = rng.uniform(0, 3, (n, 3))
    e[rng.random(n) < 0.1] = 0
    cloud = PointCloud(p, nrm, rng.uniform(0.01, 0.02, n), e, rng.integers(0, 3, n), chunk_size=1024, leaf_size=8)
    ref = cloud.to_arrays()
    st.write_cloud(tmp_path / "c", cloud, new_manifest(frame=1), codec=codec, chunks_per_shard=4)
    back = st.open_cloud(tmp_path / "c").load().to_arrays()
    assert set(back) == set(ref)
    exact = set(ref) if codec == "lossless" else {"origin", "meta", "normal", "group", "node_group", *st.TOP_ARRAYS}
    for name in sorted(ref):
        assert back[name].dtype == ref[name].dtype and back[name].shape == ref[name].shape, name
        if name in exact:
            assert back[name].tobytes() == ref[name].tobytes(), name
    if codec == "quantized":
        for name in ("irradiance", "area", "node_irradiance", "node_area"):
            a, b = ref[name].astype(np.float64), back[name].astype(np.float64)
            assert np.array_equal(a == 0, b == 0), name
            nz = a > 0
            assert np.max(np.abs(b[nz] / a[nz] - 1)) < 1e-3, name
        # rebuilt from the decoded points, every node box holds its points exactly
        k = 2 * (1024 // 8) - 1
        first_leaf = (k + 1) // 2 - 1
        pos = back["position"]
        for c in (0, cloud.n_chunks - 1):
            for leaf in range(0, (k + 1) // 2, 17):
                lo_i = c * 1024 + leaf * 8
                pts = pos[lo_i:min(lo_i + 8, n, (c + 1) * 1024)]
                if len(pts):
                    j = c * k + first_leaf + leaf
                    assert np.all(pts >= back["node_lo"][j]) and np.all(pts <= back["node_hi"][j])


def test_from_arrays_takes_float_normals_and_refuses_other_shapes():
    rng = np.random.default_rng(8)
    n = 3000
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    cloud = PointCloud(rng.uniform(-1, 1, (n, 3)), nrm, np.full(n, 0.01), np.ones((n, 3)))
    arrays = dict(cloud.to_arrays())
    as_float = PointCloud.from_arrays(dict(arrays, normal=cloud.normals))
    assert np.array_equal(as_float.to_arrays()["normal"], arrays["normal"])
    with pytest.raises(InputError, match=r"tree array normal must be \(N,2\) uint16 .* got \(3000, 3\) float64"):
        PointCloud.from_arrays(dict(arrays, normal=cloud.normals.astype(np.float64)))


def test_partial_load_rebuilds_the_same_chunk_trees(tmp_path):
    rng = np.random.default_rng(5)
    n = 20_000
    cloud = PointCloud(rng.uniform(-5, 5, (n, 3)), np.tile([0, 0, 1.0], (n, 1)), rng.uniform(0.01, 0.02, n),
                       rng.uniform(0, 2, (n, 3)), chunk_size=1024)
    st.write_cloud(tmp_path / "c", cloud, new_manifest(frame=1), codec="quantized")
    cs = st.open_cloud(tmp_path / "c")
    full = cs.load().to_arrays()
    ids = [7, 2, 13]
    part = cs.load(ids).to_arrays()
    k = full["node_area"].shape[0] // cloud.n_chunks
    rows = np.concatenate([np.arange(c * k, (c + 1) * k) for c in ids])
    for name in ("node_lo", "node_hi", "node_centroid", "node_area", "node_irradiance", "node_group"):
        assert part[name].tobytes() == full[name][rows].tobytes(), name


def _rewrite_manifest(path, edit):
    mpath = path / "manifest.json"
    rec = json.loads(mpath.read_text())
    edit(rec)
    rec["id"] = manifest_id(rec)
    mpath.write_text(json.dumps(rec))


@pytest.mark.parametrize("version, label", [(None, "1"), (3, "3")])
def test_store_of_another_format_is_refused_naming_it(tmp_path, version, label):
    rng = np.random.default_rng(2)
    n = 2000
    cloud = PointCloud(rng.uniform(-1, 1, (n, 3)), np.tile([0, 0, 1.0], (n, 1)), np.full(n, 0.01),
                       np.ones((n, 3)))
    st.write_cloud(tmp_path / "c", cloud, new_manifest(frame=1012), codec="quantized")
    rec = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert cloud_verifies(tmp_path / "c", rec["id"])
    # a store of the first layout carries no version; a later one a higher number
    _rewrite_manifest(tmp_path / "c", lambda r: r["store"].pop("version") if version is None
                      else r["store"].update(version=version))
    want = rf"cloud store .*c is in store format {label}; pointsss \S+ reads format 2 only: re-run the bake for frame 1012"
    with pytest.raises(CloudError, match=want):
        st.open_cloud(tmp_path / "c")
    # a resumed bake does not take it for a finished one
    new_id = json.loads((tmp_path / "c" / "manifest.json").read_text())["id"]
    assert not cloud_verifies(tmp_path / "c", new_id)


def test_cli_names_the_format_of_an_old_store(tmp_path, capsys):
    rng = np.random.default_rng(4)
    n = 500
    cloud = PointCloud(rng.uniform(-1, 1, (n, 3)), np.tile([0, 0, 1.0], (n, 1)), np.full(n, 0.01), np.ones((n, 3)))
    st.write_cloud(tmp_path / "c", cloud, new_manifest(frame=7), codec="lossless")
    _rewrite_manifest(tmp_path / "c", lambda r: r["store"].pop("version"))
    code = cli_main(["inspect", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 5
    assert "store format 1" in err and "re-run the bake for frame 7" in err
    assert len(err.strip().splitlines()) == 1


def test_integrator_results_match_the_lossless_cloud(baked):
    """The default (quantized) store against the lossless one of the same bake: the exitance moves by
    less than the quantisation aim (0.1 %)."""
    ref = st.open_cloud(baked["lossless"].path).load()
    back = st.open_cloud(baked["quantized"].path).load()
    profile = profile_from_dict(baked["lossless"].manifest["groups"][0]["profile"])
    idx = np.linspace(0, ref.n_points - 1, 500).astype(np.int64)
    q, nq = ref.positions[idx], ref.normals[idx]
    for rule in ("scale", "channel"):
        m_ref = Integrator(ref, profile, alpha_rule=rule).exitance(q, nq, ref.irradiance[idx])
        m = Integrator(back, profile, alpha_rule=rule).exitance(q, nq, back.irradiance[idx])
        lit = np.abs(m_ref) > 1e-3 * np.abs(m_ref).max()
        rel = np.abs(m[lit] - m_ref[lit]) / np.abs(m_ref[lit])
        assert np.median(rel) < 1e-4, rule
        if rule == "scale":
            assert rel.max() < 1e-3
        else:
            # the per-channel rule picks one of four radii per channel: a quantisation step can tip a
            # point whose candidates' error estimates are close to the next radius (measured: one value
            # of 1500 moves 0.34 %, the rest under 5e-5)
            assert np.quantile(rel, 0.999) < 1e-3 and rel.max() < 1e-2
