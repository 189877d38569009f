"""Cloud store through the core: PointCloud -> store -> PointCloud, full and partial."""

from __future__ import annotations

import numpy as np
import pytest

from pointsss import Dipole, Integrator, PointCloud
from pointsss.cloud import store as st
from pointsss.cloud.manifest import new_manifest


def plane_cloud(n_side: int = 120, spacing: float = 0.05, seed: int = 0) -> PointCloud:
    """A jittered grid on z = 0 with a smooth irradiance ramp and a shadowed strip."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    xy = (np.stack([i.ravel(), j.ravel()], 1) + rng.uniform(-0.3, 0.3, (n_side * n_side, 2))) * spacing
    pos = np.concatenate([xy, np.zeros((len(xy), 1))], 1) + [1000.0, -50.0, 3.0]
    n = len(pos)
    normals = np.tile(np.float32([0, 0, 1]), (n, 1))
    areas = np.full(n, spacing**2, np.float32)
    ramp = 1.0 + xy[:, :1] / (n_side * spacing)
    irr = (ramp * [3.0, 2.0, 1.0]).astype(np.float32)
    irr[(xy[:, 1] > 2.0) & (xy[:, 1] < 2.5)] = 0.0
    return PointCloud(pos, normals, areas, irr, chunk_size=512)


@pytest.fixture(scope="module")
def cloud():
    return plane_cloud()


@pytest.fixture(scope="module")
def profile():
    return Dipole.from_albedo_mfp([0.8, 0.6, 0.4], [0.1, 0.07, 0.05], 1.3)


def test_lossless_store_round_trip_through_the_core(tmp_path, cloud, profile):
    st.write_cloud(tmp_path / "c", cloud, new_manifest(frame=1), codec="lossless")
    cs = st.open_cloud(tmp_path / "c")
    back = cs.load()
    assert back.n_points == cloud.n_points and back.n_chunks == cloud.n_chunks
    for name, a in cloud.to_arrays().items():
        assert back.to_arrays()[name].tobytes() == np.asarray(a).tobytes(), name
    assert np.array_equal(cs.chunk_bounds, cloud.chunk_bounds)
    q = cloud.positions[::97]
    nq = cloud.normals[::97]
    eq = cloud.irradiance[::97]
    m0 = Integrator(cloud, profile).exitance(q, nq, eq)
    m1 = Integrator(back, profile).exitance(q, nq, eq)
    assert np.array_equal(m0, m1)


def test_quantized_store_exitance_within_tolerance(tmp_path, cloud, profile):
    rec = st.write_cloud(tmp_path / "c", cloud, new_manifest(frame=1), codec="quantized")
    back = st.open_cloud(tmp_path / "c").load()
    e0, e1 = cloud.irradiance, back.irradiance
    nz = e0 > 0
    assert np.array_equal(e1 > 0, nz)
    assert np.abs(e1[nz] / e0[nz] - 1).max() < 1e-3
    q, nq, eq = cloud.positions[::97], cloud.normals[::97], cloud.irradiance[::97]
    m0 = Integrator(cloud, profile).exitance(q, nq, eq)
    m1 = Integrator(back, profile).exitance(q, nq, eq)
    assert np.abs(m1 - m0).max() <= 2e-3 * np.abs(m0).max()
    # shard files only: on a cloud this small the zarr.json metadata (~1 kB per array) would dominate
    shard_bytes = sum(f["bytes"] for k, f in rec["store"]["files"].items() if "/c/" in k)
    assert shard_bytes / cloud.n_points < 16


def test_partial_load_matches_full_load_inside_the_loaded_region(tmp_path, cloud, profile):
    st.write_cloud(tmp_path / "c", cloud, new_manifest(frame=1), codec="quantized", chunks_per_shard=4)
    cs = st.open_cloud(tmp_path / "c")
    full = cs.load()
    bytes_full = cs.bytes_read
    # shading points in a small square; load the chunks within the profile radius of it
    radius = float(profile.max_radius)
    lo = np.array([1002.0, -48.0, 3.0])
    hi = lo + [0.6, 0.6, 0.0]
    ids = cs.select_chunks(lo, hi, margin=radius)
    assert 0 < len(ids) < cs.n_chunks
    before = cs.bytes_read
    part = cs.load(ids)
    assert part.is_partial and part.n_points < full.n_points
    assert cs.bytes_read - before < 0.8 * bytes_full
    inside = np.all((full.positions >= lo) & (full.positions <= hi), axis=1)
    q, nq, eq = full.positions[inside], full.normals[inside], full.irradiance[inside]
    assert len(q) > 20
    m_full = Integrator(full, profile, max_solid_angle=0.0).exitance(q, nq, eq)
    m_part = Integrator(part, profile, max_solid_angle=0.0).exitance(q, nq, eq)
    np.testing.assert_allclose(m_part, m_full, rtol=1e-5, atol=1e-7)
