"""Cloud store at the level of tree arrays: codecs, integrity, manifest, atomic writes.

The arrays here are built in numpy in the layout of docs/architecture.md
("Tree arrays"), so the store is tested on its own; tests/test_store_cloud.py
repeats the round trip through the core's PointCloud.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pointsss.cloud import store as st
from pointsss.cloud.manifest import load_manifest, manifest_id, new_manifest
from pointsss.errors import CloudError, InputError, NotFoundError, OutputError


def synthetic_arrays(n: int, *, chunk_size: int = 64, leaf_size: int = 8, seed: int = 0,
                     offset: float = 0.0) -> dict[str, np.ndarray]:
    """Points on a sphere, sorted by a Morton code, with the top tree's chunk leaves (the store keeps no
    chunk trees: a load rebuilds them from the points)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    pos = v * 2.0 + offset
    origin = pos.mean(axis=0) if n else np.zeros(3)
    groups = (v[:, 0] > 0.3).astype(np.int32)
    # (group, Morton) order
    g = ((pos - pos.min(0)) / max(np.ptp(pos), 1e-9) * 1023).astype(np.int64) if n else np.zeros((0, 3), np.int64)
    code = np.zeros(n, np.int64)
    for bit in range(10):
        for ax in range(3):
            code |= ((g[:, ax] >> bit) & 1) << (3 * bit + ax)
    order = np.lexsort((code, groups))
    pos, v, groups = pos[order], v[order], groups[order]
    rel = (pos - origin).astype(np.float32)
    normal = st.encode_octahedral(v.astype(np.float32))
    area = rng.uniform(0.01, 0.02, n).astype(np.float32)
    irr = (np.abs(rng.normal(size=(n, 3))) * 50 + np.where(rng.random((n, 1)) < 0.1, 0, 1)).astype(np.float32)
    irr[rng.random(n) < 0.05] = 0.0  # some points in full shadow
    n_chunks = math.ceil(n / chunk_size) if n else 0

    def aggregate(lo_i: int, hi_i: int):
        p, a, e, gg = rel[lo_i:hi_i], area[lo_i:hi_i], irr[lo_i:hi_i], groups[lo_i:hi_i]
        w = a * e.sum(1) + 1e-30
        return (p.min(0), p.max(0), (p * w[:, None]).sum(0) / w.sum(), a.sum(), (e * a[:, None]).sum(0) / a.sum(),
                int(gg[0]) if (gg == gg[0]).all() else -1)

    roots = [aggregate(c * chunk_size, min((c + 1) * chunk_size, n)) for c in range(n_chunks)]
    out = {
        "origin": np.asarray(origin, np.float64), "meta": np.array([n, chunk_size, leaf_size, n_chunks], np.int64),
        "position": rel, "normal": normal, "area": area, "irradiance": irr, "group": groups,
    }
    # top tree: one node per chunk root, then parents (enough for the store, which does not interpret it)
    leaves = 1 << max(0, math.ceil(math.log2(max(n_chunks, 1))))
    for f, name in enumerate(st.TOP_ARRAYS):
        dtype, tail = st.LAYOUT[name]
        out[name] = np.zeros((2 * leaves - 1, *tail), dtype)
        if n_chunks:
            out[name][leaves - 1:leaves - 1 + n_chunks] = np.asarray([r[f] for r in roots], dtype).reshape(-1, *tail)
    return out


def manifest(**kw):
    return new_manifest(stage_path="shot.usda", stage_hash="0" * 64, frame=1012, **kw)


@pytest.fixture(scope="module")
def arrays():
    return synthetic_arrays(1000, chunk_size=64, seed=3)


def test_lossless_round_trip_is_bit_exact(tmp_path, arrays):
    rec = st.write_cloud(tmp_path / "c", arrays, manifest(), codec="lossless")
    assert rec["counts"]["points"] == 1000 and rec["counts"]["chunks"] == 16
    back = st.open_cloud(tmp_path / "c").read_arrays()
    for name, a in arrays.items():
        assert back[name].dtype == a.dtype, name
        assert back[name].tobytes() == a.tobytes(), name


def test_quantized_round_trip_within_tolerance(tmp_path, arrays):
    rec = st.write_cloud(tmp_path / "c", arrays, manifest(), codec="quantized")
    back = st.open_cloud(tmp_path / "c").read_arrays()
    # irradiance and areas: relative error under 0.1 % (we promise 0.05 %); zeros stay exactly zero
    for name in ("irradiance", "area"):
        a, b = arrays[name], back[name]
        assert np.array_equal(a == 0, b == 0), name
        nz = a > 0
        assert np.max(np.abs(b[nz] / a[nz] - 1)) < 5e-4, name
    # positions: within half a step of the chunk's box
    box = st.chunk_boxes(arrays["position"], 64)
    step = (box[:, 1] - box[:, 0]) / 65535
    chunk = np.arange(1000) // 64
    err = np.abs(back["position"] - arrays["position"])
    assert np.all(err <= step[chunk] * 0.5 + 1e-6)
    # normals (octahedral codes already), groups and top tree are exact
    for name in ("normal", "group", *st.TOP_ARRAYS, "origin", "meta"):
        assert back[name].tobytes() == arrays[name].tobytes(), name
    lossless = st.write_cloud(tmp_path / "l", arrays, manifest(), codec="lossless")
    def data_bytes(r):
        return sum(r["store"]["arrays"][n]["bytes"] for n in st.POINT_ARRAYS)

    assert data_bytes(rec) < 0.75 * data_bytes(lossless)


def test_partial_read_gives_the_selected_chunks_in_order(tmp_path, arrays):
    st.write_cloud(tmp_path / "c", arrays, manifest(), codec="lossless", chunks_per_shard=4)
    cs = st.open_cloud(tmp_path / "c")
    before = cs.bytes_read
    part = cs.read_arrays([9, 2, 3])
    rows = np.r_[9 * 64:10 * 64, 2 * 64:4 * 64]
    assert np.array_equal(part["position"], arrays["position"][rows])
    assert np.array_equal(part["top_area"], arrays["top_area"])
    assert cs.chunks_read == 3
    partial_bytes = cs.bytes_read - before
    cs.read_arrays()
    full_bytes = cs.bytes_read - before - partial_bytes
    assert 0 < partial_bytes < 0.5 * full_bytes


def test_select_chunks_by_box(tmp_path, arrays):
    st.write_cloud(tmp_path / "c", arrays, manifest(), codec="quantized")
    cs = st.open_cloud(tmp_path / "c")
    b = cs.chunk_bounds
    assert b.shape == (16, 2, 3)
    ids = cs.select_chunks([1.9, -0.2, -0.2], [2.1, 0.2, 0.2], margin=0.0)
    assert 0 < len(ids) < 16
    for c in range(16):
        overlaps = np.all(b[c, 0] <= [2.1, 0.2, 0.2]) and np.all(b[c, 1] >= [1.9, -0.2, -0.2])
        assert (c in ids) == overlaps
    assert len(cs.select_chunks([0, 0, 0], [0, 0, 0], margin=10.0)) == 16


def _shard_of(store_dir, name="irradiance", shard=1):
    return store_dir / name / "c" / str(shard) / "0"


def test_flipped_byte_names_the_damaged_chunk(tmp_path, arrays):
    st.write_cloud(tmp_path / "c", arrays, manifest(), codec="quantized", chunks_per_shard=4)
    p = _shard_of(tmp_path / "c")
    b = bytearray(p.read_bytes())
    b[len(b) // 3] ^= 0x5A
    p.write_bytes(bytes(b))
    cs = st.open_cloud(tmp_path / "c")  # opening reads no chunk data: still fine
    # chunks far from the damage load
    cs.read_arrays([0, 1])
    with pytest.raises(CloudError, match=r"cloud chunk irradiance/c/1/0 .*checksum: re-run the bake for frame 1012"):
        cs.read_arrays([4, 5, 6, 7])
    with pytest.raises(CloudError, match="irradiance/c/1/0"):
        cs.verify()
    problems = cs.check()
    assert problems and "irradiance/c/1/0" in problems[0]


def test_truncated_and_missing_shards(tmp_path, arrays):
    st.write_cloud(tmp_path / "c", arrays, manifest(), codec="quantized", chunks_per_shard=4)
    p = _shard_of(tmp_path / "c", "position", 2)
    p.write_bytes(p.read_bytes()[:10])
    with pytest.raises(CloudError, match=r"cloud chunk position/c/2/0 is truncated.*re-run the bake for frame 1012"):
        st.open_cloud(tmp_path / "c")
    # opened without the up-front size check (as inspect does), the read itself catches it
    lenient = st.open_cloud(tmp_path / "c", strict=False)
    lenient.read_arrays([0, 1])
    with pytest.raises(CloudError, match=r"cloud chunk position/c/2/0 is truncated"):
        lenient.read_arrays([8])
    assert any("position/c/2/0 is truncated" in p for p in lenient.check())
    p.unlink()
    with pytest.raises(CloudError, match=r"position/c/2/0 is missing"):
        st.open_cloud(tmp_path / "c")
    with pytest.raises(CloudError, match=r"position/c/2/0 is missing"):
        st.open_cloud(tmp_path / "c", strict=False).read_arrays([9])


def test_edited_manifest_and_absurd_counts_are_refused(tmp_path, arrays):
    st.write_cloud(tmp_path / "c", arrays, manifest(), codec="quantized")
    mpath = tmp_path / "c" / "manifest.json"
    rec = json.loads(mpath.read_text())
    # absurd count: refused by the manifest check before any array is touched
    bad = dict(rec, counts=dict(rec["counts"], points=10**12, chunks=math.ceil(10**12 / 64)))
    mpath.write_text(json.dumps(bad))
    with pytest.raises(CloudError, match="claims 1000000000000 points"):
        st.open_cloud(tmp_path / "c")
    # a consistent-looking edit is caught by the content id
    edited = dict(rec, frame=1013)
    mpath.write_text(json.dumps(edited))
    with pytest.raises(CloudError, match="does not match its id"):
        st.open_cloud(tmp_path / "c")
    # an edit that recomputes the id but disagrees with the arrays
    edited = dict(rec, counts=dict(rec["counts"], points=960, chunks=15))
    edited["groups"] = []
    edited["id"] = manifest_id(edited)
    mpath.write_text(json.dumps(edited))
    with pytest.raises(CloudError, match="manifest implies 960"):
        st.open_cloud(tmp_path / "c")


@pytest.mark.parametrize("mutate, match", [
    (lambda r: r.pop("stage"), "'stage' is a required property"),
    (lambda r: r.update(schema="PointCloud.2"), "at schema"),
    (lambda r: r["counts"].update(points=-1), "at counts/points"),
    (lambda r: r["store"].update(codec="jpeg"), "at store/codec"),
    (lambda r: r.update(units={"meters_per_unit": 0}), "at units/meters_per_unit"),
    (lambda r: r["counts"].update(chunks=3), "make 16 chunks, not 3"),
])
def test_manifest_validation_rejects_malformed(tmp_path, arrays, mutate, match):
    st.write_cloud(tmp_path / "c", arrays, manifest(), codec="lossless")
    mpath = tmp_path / "c" / "manifest.json"
    rec = json.loads(mpath.read_text())
    mutate(rec)
    mpath.write_text(json.dumps(rec))
    with pytest.raises(CloudError, match=match):
        load_manifest(tmp_path / "c")
    mpath.write_text("{not json")
    with pytest.raises(CloudError, match="not valid JSON"):
        load_manifest(tmp_path / "c")


def test_atomic_write_leaves_nothing_under_the_final_name(tmp_path, arrays, monkeypatch):
    calls = {"n": 0}
    real = st._encode

    def failing(*a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("disk on fire")
        return real(*a, **k)

    monkeypatch.setattr(st, "_encode", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        st.write_cloud(tmp_path / "c", arrays, manifest(), codec="quantized")
    assert not (tmp_path / "c").exists()
    assert list(tmp_path.iterdir()) == []
    # an existing store survives a failed overwrite
    monkeypatch.setattr(st, "_encode", real)
    first = st.write_cloud(tmp_path / "c", arrays, manifest(), codec="quantized")
    calls["n"] = 0
    monkeypatch.setattr(st, "_encode", failing)
    with pytest.raises(RuntimeError):
        st.write_cloud(tmp_path / "c", arrays, manifest(), codec="lossless")
    assert st.open_cloud(tmp_path / "c").manifest["id"] == first["id"]
    assert [p.name for p in tmp_path.iterdir()] == ["c"]


def test_same_input_same_bytes_and_id(tmp_path, arrays):
    a = st.write_cloud(tmp_path / "a", arrays, manifest(), codec="quantized")
    b = st.write_cloud(tmp_path / "b", arrays, manifest(), codec="quantized")
    assert a["id"] == b["id"]
    assert a["store"]["files"] == b["store"]["files"]


def test_far_from_origin_and_degenerate_clouds(tmp_path):
    far = synthetic_arrays(300, offset=1e5, seed=1)
    st.write_cloud(tmp_path / "far", far, manifest(), codec="quantized")
    back = st.open_cloud(tmp_path / "far").read_arrays()
    assert np.abs(back["position"] - far["position"]).max() < 1e-3
    one = synthetic_arrays(1, seed=2)
    st.write_cloud(tmp_path / "one", one, manifest(), codec="quantized")
    b1 = st.open_cloud(tmp_path / "one").read_arrays()
    assert np.array_equal(b1["position"], one["position"])  # a point box of zero extent
    empty = synthetic_arrays(0)
    rec = st.write_cloud(tmp_path / "empty", empty, manifest(), codec="quantized")
    assert rec["counts"]["points"] == 0
    assert st.open_cloud(tmp_path / "empty").read_arrays()["position"].shape == (0, 3)


def test_bad_arguments(tmp_path, arrays):
    with pytest.raises(InputError, match="unknown cloud codec 'zip'"):
        st.write_cloud(tmp_path / "c", arrays, manifest(), codec="zip")
    broken = dict(arrays, area=arrays["area"].astype(np.float64))
    with pytest.raises(InputError, match="tree array 'area'"):
        st.write_cloud(tmp_path / "c", broken, manifest())
    with pytest.raises(NotFoundError, match="does not exist"):
        st.open_cloud(tmp_path / "nothing")
    (tmp_path / "f").write_text("x")
    with pytest.raises(CloudError, match="not a cloud store"):
        st.open_cloud(tmp_path / "f")
    (tmp_path / "d").mkdir()
    with pytest.raises(NotFoundError, match="manifest .* does not exist"):
        st.open_cloud(tmp_path / "d")
    with pytest.raises(OutputError, match="cannot write"):
        st.write_cloud(tmp_path / "f" / "c", arrays, manifest())


@pytest.mark.parametrize("codec", ["lossless", "quantized"])
def test_the_store_is_plain_zarr_v3(tmp_path, arrays, codec):
    """Any zarr v3 reader gets the same arrays as the store's own reader (the shards follow the spec)."""
    import zarr

    st.write_cloud(tmp_path / "c", arrays, manifest(), codec=codec, chunks_per_shard=3, compressor="lz4")
    ours = st.open_cloud(tmp_path / "c")
    group = zarr.open_group(str(tmp_path / "c"), mode="r")
    for name in st.POINT_ARRAYS:
        raw = ours._read_rows(name, np.arange(16), 64)
        assert np.array_equal(np.asarray(group[name][...]), raw), name
        assert group[name].attrs["encoding"] == ours.manifest["store"]["arrays"][name]["encoding"]
