"""Hostile and broken input, fuzzed with hypothesis: the manifest and stats
parsers, the cloud reader (flipped bytes, truncated shards, wrong dtypes and
shapes, absurd counts), the report over damaged stats, and the job and tile
arguments. Every failure must be a PointsssError with a message; nothing
crashes, hangs or allocates without bound.

Budget: each property runs a fixed number of examples (EXAMPLES) with no
per-example deadline; the whole file stays well under a minute on 2 cores.
Inputs that once crashed are kept in tests/regressions/ and replayed first.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, example, given, settings, strategies as st

from pointsss.cloud.manifest import MANIFEST_NAME, load_manifest, manifest_id, new_manifest
from pointsss.cloud.store import open_cloud, write_cloud
from pointsss.errors import PointsssError

EXAMPLES = int(os.environ.get("POINTSSS_FUZZ_EXAMPLES", "60"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
REGRESSIONS = Path(__file__).resolve().parent / "regressions"

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)


# --------------------------------------------------------------------------- a small multi-chunk store

@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    from pointsss import PointCloud

    rng = np.random.default_rng(5)
    n = 700
    pos = rng.uniform(-1, 1, (n, 3))
    nrm = np.tile(np.float32([0, 0, 1]), (n, 1))
    area = rng.uniform(0.001, 0.01, n).astype(np.float32)
    irr = rng.uniform(0, 5, (n, 3)).astype(np.float32)
    cloud = PointCloud(pos, nrm, area, irr, chunk_size=64, leaf_size=8)
    path = tmp_path_factory.mktemp("fuzz_store") / "cloud"
    write_cloud(path, cloud, new_manifest(stage_path="shot.usda", frame=1), chunks_per_shard=2)
    return path


@pytest.fixture(scope="module")
def reference_arrays(store_dir):
    return open_cloud(store_dir).read_arrays()


def _copy(store_dir: Path) -> Path:
    work = Path(tempfile.mkdtemp(prefix="fuzz-", dir=store_dir.parent))
    dst = work / "cloud"
    shutil.copytree(store_dir, dst)
    return dst


def _read_all(path: Path) -> dict[str, np.ndarray]:
    store = open_cloud(path)
    arrays = store.read_arrays()
    store.load(range(min(2, store.n_chunks)))
    store.verify()
    return arrays


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _store_files(store_dir: Path) -> list[str]:
    return sorted(p.relative_to(store_dir).as_posix() for p in store_dir.rglob("*") if p.is_file())


def _clear_error(err: BaseException) -> None:
    assert isinstance(err, PointsssError), f"{type(err).__name__}: {err}"
    text = str(err)
    assert text and "Traceback" not in text and len(text) < 2000


# --------------------------------------------------------------------------- cloud reader

@FUZZ
@given(data=st.data())
def test_flipped_bytes_in_any_store_file_are_caught_or_harmless(store_dir, reference_arrays, data):
    files = _store_files(store_dir)
    rel = data.draw(st.sampled_from(files), label="file")
    path = _copy(store_dir)
    try:
        target = path / rel
        raw = bytearray(target.read_bytes())
        assume(raw)
        for _ in range(data.draw(st.integers(1, 4), label="flips")):
            at = data.draw(st.integers(0, len(raw) - 1), label="offset")
            raw[at] ^= data.draw(st.integers(1, 255), label="xor")
        target.write_bytes(bytes(raw))
        try:
            got = _read_all(path)
        except Exception as err:  # noqa: BLE001 - judged below
            _clear_error(err)
            event("flip caught")
        else:
            event("flip harmless")
            # a flip that changed nothing the reader relies on (JSON whitespace,
            # an attribute zarr ignores) must give exactly the original arrays
            assert _same(got, reference_arrays), f"flip in {rel} went undetected and changed the data"
    finally:
        shutil.rmtree(path.parent)


@FUZZ
@given(data=st.data())
def test_truncated_or_removed_store_files_are_named(store_dir, data):
    files = _store_files(store_dir)
    rel = data.draw(st.sampled_from(files), label="file")
    path = _copy(store_dir)
    try:
        target = path / rel
        size = target.stat().st_size
        cut = data.draw(st.integers(-1, max(size - 1, 0)), label="keep")
        if cut < 0:
            target.unlink()
        else:
            with open(target, "r+b") as fh:
                fh.truncate(cut)
        with pytest.raises(PointsssError) as info:
            _read_all(path)
        _clear_error(info.value)
        if rel != MANIFEST_NAME and "/c/" in rel:
            assert rel.split("/", 1)[0] in str(info.value)
    finally:
        shutil.rmtree(path.parent)


def _rewrite_manifest(path: Path, rec: dict) -> None:
    rec["id"] = manifest_id(rec)
    (path / MANIFEST_NAME).write_text(json.dumps(rec))


@FUZZ
@given(data=st.data())
def test_wrong_dtypes_shapes_and_counts_in_a_consistent_manifest_are_refused(store_dir, data):
    """The manifest is re-signed (its id recomputed), so only the reader's own checks stand in the way."""
    path = _copy(store_dir)
    try:
        rec = json.loads((path / MANIFEST_NAME).read_text())
        arrays = sorted(rec["store"]["arrays"])
        name = data.draw(st.sampled_from(arrays), label="array")
        what = data.draw(st.sampled_from(["dtype", "shape", "rows", "count", "chunk_size", "encoding"]), label="what")
        spec = rec["store"]["arrays"][name]
        if what == "dtype":
            spec["dtype"] = data.draw(st.sampled_from(["float64", "int8", "uint16", "float32", "int32", "bool", "<U4"])
                                      .filter(lambda d: d != spec["dtype"]))
        elif what == "shape":
            spec["shape"] = data.draw(st.lists(st.integers(0, 2**40), min_size=0, max_size=3)
                                      .filter(lambda s: s != spec["shape"]))
        elif what == "rows":
            spec["shape"] = [spec["shape"][0] + data.draw(st.integers(1, 10**9))] + spec["shape"][1:] if spec["shape"] else [1]
        elif what == "count":
            rec["counts"]["points"] = data.draw(st.integers(0, 2**40).filter(lambda v: v != rec["counts"]["points"]))
        elif what == "chunk_size":
            rec["counts"]["chunk_size"] = data.draw(st.integers(1, 2**31).filter(lambda v: v != rec["counts"]["chunk_size"]))
        else:
            spec["encoding"] = data.draw(st.sampled_from(["raw", "chunk_uint16", "octahedral_uint16", "log_uint16"])
                                         .filter(lambda e: e != spec["encoding"]))
        _rewrite_manifest(path, rec)
        tracemalloc.start()
        try:
            try:
                _read_all(path)
            except Exception as err:  # noqa: BLE001 - judged below
                _clear_error(err)
            else:
                # only a change the reader can honour may pass (e.g. an encoding
                # on an array that has none); it must not have mis-decoded
                assert what == "encoding" and name not in ("position", "normal", "area", "irradiance")
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert peak < 64 * 2**20, f"reading a manifest with a wrong {what} of {name} allocated {peak} bytes"
    finally:
        shutil.rmtree(path.parent)


@pytest.mark.parametrize("name,encoding", [("area", "chunk_uint16"), ("irradiance", "octahedral_uint16"),
                                           ("normal", "log_uint16"), ("group", "log_uint16")])
def test_kept_regression_an_encoding_foreign_to_its_array_is_refused(store_dir, name, encoding):
    """Found by the fuzzer: a re-signed manifest giving ``area`` the position
    encoding made the decoder raise a numpy broadcast ValueError."""
    path = _copy(store_dir)
    try:
        rec = json.loads((path / MANIFEST_NAME).read_text())
        rec["store"]["arrays"][name]["encoding"] = encoding
        _rewrite_manifest(path, rec)
        with pytest.raises(PointsssError) as info:
            _read_all(path)
        _clear_error(info.value)
        assert name in str(info.value)
    finally:
        shutil.rmtree(path.parent)


@pytest.mark.parametrize("points,chunk_size", [(10**12, None), (2**32 + 1, None), (2**31, None), (2**32, 4096),
                                               (10**9, 2**20)])
def test_absurd_point_counts_are_refused_before_any_allocation(store_dir, points, chunk_size):
    """Counts re-signed into the manifest, consistent with each other (chunks =
    ceil(points / chunk_size), per-point array shapes), but not with the files."""
    path = _copy(store_dir)
    try:
        rec = json.loads((path / MANIFEST_NAME).read_text())
        if chunk_size is not None:
            rec["counts"]["chunk_size"] = chunk_size
        s = rec["counts"]["chunk_size"]
        rec["counts"]["points"] = points
        rec["counts"]["chunks"] = -(-points // s)
        for name, spec in rec["store"]["arrays"].items():
            if name in ("position", "normal", "area", "irradiance", "group"):
                spec["shape"][0] = points
        rec["groups"] = []
        _rewrite_manifest(path, rec)
        tracemalloc.start()
        try:
            with pytest.raises(PointsssError) as info:
                open_cloud(path).load()
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        _clear_error(info.value)
        assert peak < 16 * 2**20, f"a manifest claiming {points} points made the reader allocate {peak} bytes"
        print(f"\n{points} points claimed: refused with peak traced allocation {peak / 2**20:.2f} MiB: {info.value}")
    finally:
        shutil.rmtree(path.parent)


# --------------------------------------------------------------------------- manifest and stats parsers

@FUZZ
@given(raw=st.binary(max_size=512))
@example(raw=b"")
@example(raw=b"\xff\xfe")
@example(raw=b'{"schema": "PointCloud.1"}')
@example(raw=b"[" * 100000)
@example(raw=b'{"a": 1e999}')
@example(raw=b"NaN")
@example(raw=b'{"settings": {"codec": Infinity}}')
def test_manifest_parser_on_arbitrary_bytes(tmp_path, raw):
    p = tmp_path / "manifest.json"
    p.write_bytes(raw)
    with pytest.raises(PointsssError) as info:
        load_manifest(p)
    _clear_error(info.value)


def _mutate(rec: dict, data: st.DataObject) -> dict:
    """Replace, delete or add one value somewhere in a nested JSON record."""
    out = copy.deepcopy(rec)
    node = out
    for _ in range(data.draw(st.integers(0, 3), label="depth")):
        keys = [k for k, v in node.items() if isinstance(v, dict) and v] if isinstance(node, dict) else []
        if not keys:
            break
        node = node[data.draw(st.sampled_from(sorted(keys)), label="down")]
    op = data.draw(st.sampled_from(["replace", "delete", "add"]), label="op")
    if op == "add" or not node:
        node[data.draw(st.text(max_size=8), label="key")] = data.draw(json_values, label="value")
    else:
        key = data.draw(st.sampled_from(sorted(node)), label="key")
        if op == "delete":
            del node[key]
        else:
            node[key] = data.draw(json_values, label="value")
    return out


@FUZZ
@given(data=st.data())
def test_manifest_parser_on_mutated_manifests(store_dir, tmp_path, data):
    rec = json.loads((store_dir / MANIFEST_NAME).read_text())
    bad = _mutate(rec, data)
    resign = data.draw(st.booleans(), label="resign")
    try:
        if resign:
            bad["id"] = manifest_id(bad)
    except (TypeError, ValueError):
        pass  # not canonical JSON (e.g. an unorderable key): left unsigned
    p = tmp_path / "manifest.json"
    p.write_text(json.dumps(bad))
    try:
        got = load_manifest(p)
    except Exception as err:  # noqa: BLE001 - judged below
        _clear_error(err)
    else:
        # an unsigned edit passes only where the id does not reach (id, created, timings)
        unhashed = ("id", "created", "timings")
        assert resign or {k: v for k, v in got.items() if k not in unhashed} == \
            {k: v for k, v in rec.items() if k not in unhashed}


@pytest.fixture(scope="module")
def stats_record(tmp_path_factory):
    from pointsss.stats.record import StatsRecorder

    rec = StatsRecorder("frame", "shot.usda", 1001.0, settings={"spp": 1})
    with rec.phase("assemble"):
        pass
    rec.counts["samples"] = 10
    rec.disk["bytes_on_disk"] = 100
    return rec.record()


@FUZZ
@given(raw=st.binary(max_size=512))
@example(raw=b"{}")
@example(raw=b'{"schema": "Stats.1"}')
def test_stats_parser_on_arbitrary_bytes(tmp_path, raw):
    from pointsss.stats.record import load_stats

    p = tmp_path / "x.stats.json"
    p.write_bytes(raw)
    with pytest.raises(PointsssError) as info:
        load_stats(p)
    _clear_error(info.value)


@FUZZ
@given(data=st.data())
def test_report_over_a_mutated_stats_record_is_a_report_or_a_clear_error(stats_record, tmp_path_factory, data):
    from pointsss.stats.report import build_report
    from pointsss.stats.report_format import render_csv, render_md, render_table

    root = tmp_path_factory.mktemp("report")
    sdir = root / "stats" / "1001"
    sdir.mkdir(parents=True)
    bad = _mutate(stats_record, data)
    (sdir / "frame.stats.json").write_text(json.dumps(bad))
    try:
        report = build_report(root)
        render_table(report, rich_terminal=False)
        render_csv(report)
        render_md(report)
    except Exception as err:  # noqa: BLE001 - judged below
        _clear_error(err)


def test_kept_regression_inputs_replay(tmp_path, stats_record):
    """Every input kept in tests/regressions/ (a crash once) is now a clear error or a report:
    manifests and stats records, and damaged stages (a bake of each is a StageError)."""
    from pointsss.stats.record import load_stats
    from pointsss.stats.report import build_report
    from pointsss.stats.report_format import render_csv

    cases = sorted(REGRESSIONS.glob("*.json"))
    assert cases, "tests/regressions/ holds the kept inputs"
    for case in cases:
        kind = case.name.split(".", 1)[0]
        if kind == "stats":
            root = tmp_path / case.stem
            sdir = root / "stats" / "1001"
            sdir.mkdir(parents=True)
            shutil.copy(case, sdir / "frame.stats.json")
            try:
                load_stats(sdir / "frame.stats.json")
                render_csv(build_report(root))
            except Exception as err:  # noqa: BLE001
                _clear_error(err)
        elif kind == "manifest":
            try:
                load_manifest(case)
            except Exception as err:  # noqa: BLE001
                _clear_error(err)

    stages = sorted(REGRESSIONS.glob("stage.*.usda"))
    assert stages
    import pointsss

    for case in stages:
        with pytest.raises(PointsssError) as info:
            pointsss.bake(case, 1, tmp_path / f"cloud-{case.stem}", spacing=0.2, camera="/World/Camera")
        _clear_error(info.value)


# --------------------------------------------------------------------------- job and tile arguments

@FUZZ
@given(text=st.one_of(st.text(max_size=30), st.from_regex(r"\A-?\d{1,12}(-\-?\d{1,12}(x-?\d{1,6})?)?(,\d{1,5})*\Z")))
@example(text="1-99999999999")
@example(text="1-9x0")
@example(text="5-1")
@example(text="1001-1010x-2")
@example(text="١٢٣")  # non-ASCII digits
def test_frame_ranges(text):
    from pointsss.limits import MAX_FRAMES, parse_frames

    try:
        frames = parse_frames(text)
    except Exception as err:  # noqa: BLE001
        _clear_error(err)
    else:
        assert 0 < len(frames) <= MAX_FRAMES
        assert frames == sorted(set(frames)) and all(isinstance(f, int) for f in frames)


@FUZZ
@given(text=st.one_of(st.text(max_size=20), st.from_regex(r"\A-?\d{1,20}[xX]-?\d{1,20}\Z")),
       index=st.one_of(st.integers(-2**63, 2**63), st.floats(), st.booleans(), st.text(max_size=3)),
       width=st.integers(-5, 5000), height=st.integers(-5, 5000))
@example(text="99999999999999999999x1", index=0, width=1920, height=1080)
@example(text="0x4", index=0, width=10, height=10)
@example(text="4x2", index=8, width=10, height=10)
@example(text="4x2", index=True, width=10, height=10)
def test_tiles_and_tile_index(text, index, width, height):
    from pointsss.scene.camera import parse_tiles, tile_window

    try:
        grid = parse_tiles(text)
    except Exception as err:  # noqa: BLE001
        _clear_error(err)
        return
    assert grid[0] >= 1 and grid[1] >= 1
    try:
        x0, y0, x1, y1 = tile_window(index, grid, (width, height))
    except Exception as err:  # noqa: BLE001
        _clear_error(err)
    else:
        assert 0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height


@FUZZ
@given(tiles=st.one_of(st.text(max_size=12), st.from_regex(r"\A-?\d{1,12}x-?\d{1,12}\Z")),
       tile=st.one_of(st.integers(-2**40, 2**40).map(str), st.text(max_size=6)),
       frames=st.one_of(st.text(max_size=12), st.from_regex(r"\A-?\d{1,12}(-\d{1,12})?\Z")))
@example(tiles="1x1", tile="0", frames="1")
def test_cli_job_and_tile_arguments_never_trace_back(tmp_path, capsys, tiles, tile, frames):
    """`pointsss evaluate` and `pointsss submit` with hostile --tiles, --tile and
    --frames: a usage error (exit 2) or one error line and a non-zero exit code."""
    from pointsss.cli.main import EXIT_INTERNAL, main

    runs = [["evaluate", str(tmp_path / "none.usda"), "--frame", "1", "--cloud", str(tmp_path / "c"),
             "--tile", tile, "--tiles", tiles, "--out", str(tmp_path / "t.exr")],
            ["submit", str(tmp_path / "none.usda"), "--frames", frames, "--tiles", tiles, "--farm", "openjd",
             "--out", str(tmp_path / "job")]]
    for argv in runs:
        try:
            code = main(argv)
        except SystemExit as stop:  # argparse usage errors
            code = stop.code
        err = capsys.readouterr().err
        assert code not in (0, EXIT_INTERNAL, None), (argv, code, err)
        assert "Traceback" not in err
        assert err.strip(), argv


# --------------------------------------------------------------------------- service path roots

@FUZZ
@given(parts=st.lists(st.sampled_from(["..", ".", "a", "b", "link-out", "link-in", "", "/", "x..y", "..."]),
                      min_size=1, max_size=8),
       absolute=st.booleans())
def test_roots_confine_every_path(tmp_path_factory, parts, absolute):
    from pointsss.errors import InputError, PermissionDeniedError
    from pointsss.services.limits import Roots

    base = tmp_path_factory.getbasetemp() / "roots_fuzz"
    root = base / "root"
    if not root.exists():
        (root / "a" / "b").mkdir(parents=True)
        (base / "outside").mkdir()
        (root / "link-out").symlink_to(base / "outside", target_is_directory=True)
        (root / "a" / "link-in").symlink_to(root / "a" / "b", target_is_directory=True)
    roots = Roots([root])
    text = "/".join(parts)
    if absolute:
        text = str(root) + "/" + text
    try:
        real = roots.resolve(text, "stage")
    except PermissionDeniedError as err:
        assert "outside the roots" in str(err)
        real_given = Path(os.path.realpath(text if absolute else root / text))
        assert not real_given.is_relative_to(root.resolve())
    except InputError:
        assert text == ""
    else:
        assert real.is_relative_to(root.resolve())
        assert "outside" not in real.parts


# --------------------------------------------------------------------------- tiles and service arrays

@pytest.fixture(scope="module")
def rendered_tiles(tmp_path_factory):
    import pointsss
    from pointsss.evaluate import assemble, evaluate_tile
    from pointsss.evaluate.exr import read_exr

    from scenes import make_plane_stage

    base = tmp_path_factory.mktemp("fuzz_tiles")
    stage = make_plane_stage(base / "plane.usda", size=2.0)
    pointsss.bake(stage, 1, base / "cloud", spacing=0.2, seed=1, camera="/World/Camera")
    tiles = []
    for i in range(4):
        tiles.append(base / f"tile.{i}.exr")
        evaluate_tile(stage, 1, base / "cloud", i, (2, 2), tiles[-1], camera="/World/Camera", resolution=(16, 16),
                      time_metadata=False)
    assemble(tiles, base / "frame.exr", time_metadata=False)
    return tiles, read_exr(base / "frame.exr")


@FUZZ
@given(data=st.data())
def test_damaged_tiles_are_refused_by_assemble_or_change_no_pixel(rendered_tiles, data):
    """A tile flipped or truncated on its way to the assembler: a clear error,
    or (a flip in a part of the header nothing reads) the very same frame —
    never a wrong image."""
    from pointsss.evaluate import assemble
    from pointsss.evaluate.exr import read_exr

    tiles, ref = rendered_tiles
    work = Path(tempfile.mkdtemp(prefix="fuzz-tiles-", dir=tiles[0].parent))
    try:
        paths = [shutil.copy(t, work / t.name) for t in tiles]
        victim = Path(paths[data.draw(st.integers(0, 3), label="tile")])
        raw = bytearray(victim.read_bytes())
        if data.draw(st.booleans(), label="truncate"):
            raw = raw[:data.draw(st.integers(0, len(raw) - 1), label="keep")]
        else:
            for _ in range(data.draw(st.integers(1, 3), label="flips")):
                raw[data.draw(st.integers(0, len(raw) - 1), label="offset")] ^= data.draw(st.integers(1, 255))
        victim.write_bytes(bytes(raw))
        try:
            assemble(paths, work / "frame.exr", time_metadata=False)
        except Exception as err:  # noqa: BLE001 - judged below
            _clear_error(err)
            assert not (work / "frame.exr").exists()
            event("damaged tile refused")
        else:
            event("damaged tile assembled")
            got = read_exr(work / "frame.exr")
            for name, plane in ref.channels.items():
                assert np.array_equal(got.channels[name], plane, equal_nan=True), f"{name} changed silently"
    finally:
        shutil.rmtree(work)


@FUZZ
@given(dtype=st.sampled_from(["<f8", "<f4", "<i4", "<i8", "|u1", ">f8", "float64", "", "<U8", "O"]),
       shape=st.lists(st.one_of(st.integers(0, 8), st.integers(0, 2**64 - 1)), max_size=3),
       data=st.binary(max_size=200))
@example(dtype="<f8", shape=[6148914691236517206, 3], data=b"\0" * 16)  # 3·that wraps to 2 in 64 bits
@example(dtype="<f8", shape=[2**63, 3], data=b"")
@example(dtype="<f8", shape=[0, 3], data=b"")
def test_service_array_messages_decode_or_are_invalid_argument(dtype, shape, data):
    """The Array message (dtype, shape, raw bytes) every gRPC request carries:
    decoded to exactly the shape asked for, or an InputError (INVALID_ARGUMENT)."""
    from pointsss.errors import InputError
    from pointsss.services._rpc import common_pb2
    from pointsss.services.arrays import from_message

    msg = common_pb2.Array(dtype=dtype, shape=shape, data=data)
    try:
        a = from_message(msg, "positions", dtype="<f8", shape=(None, 3))
    except Exception as err:  # noqa: BLE001 - judged below
        _clear_error(err)
        assert isinstance(err, InputError) and "positions" in str(err)
    else:
        assert a.ndim == 2 and a.shape[1] == 3 and a.dtype == np.float64
        assert a.nbytes <= 8 * len(data)


@pytest.mark.parametrize("change", [{"spp": 10**9}, {"spp": 0}, {"k": 2**31}, {"k": 2**40}, {"k": 0},
                                    {"resolution": (200000, 200000)}, {"resolution": (0, 16)},
                                    {"resolution": (-4, 4)}, {"tiles": (2**20, 1)}, {"tile_index": 2**40},
                                    {"tile_index": -1}, {"disk_scale": float("nan")}, {"max_solid_angle": -1.0}])
def test_hostile_tile_arguments_are_refused_before_allocating(rendered_tiles, tmp_path, change):
    """Found by this suite: spp = 1e9, k = 2^30 or a 200000² one-tile frame
    went on to allocate 7–300 GiB (MemoryError); k >= 2^31 reached the core
    binding as a TypeError."""
    from pointsss.errors import InputError
    from pointsss.evaluate import evaluate_tile

    base = rendered_tiles[0][0].parent
    args = {"tile_index": 0, "tiles": (1, 1), "spp": 1, "resolution": (16, 16), **change}
    tracemalloc.start()
    try:
        with pytest.raises(InputError) as info:
            evaluate_tile(base / "plane.usda", 1, base / "cloud", args.pop("tile_index"), args.pop("tiles"),
                          tmp_path / "tile.exr", camera="/World/Camera", time_metadata=False, **args)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    _clear_error(info.value)
    assert peak < 64 * 2**20, peak
    assert not (tmp_path / "tile.exr").exists()


def test_hostile_integrator_settings_through_the_service_are_invalid_argument(rendered_tiles):
    from pointsss.errors import InputError
    from pointsss.services.client import EvaluateClient
    from pointsss.services.local import spawn

    base = rendered_tiles[0][0].parent
    m = 4
    pts = (np.zeros((m, 3)), np.tile(np.float32([0, 0, 1]), (m, 1)), np.ones((m, 3), np.float32))
    with spawn("evaluate", roots=[base]) as server, EvaluateClient(server.address, token="", retries=0) as client:
        for bad in ({"k": 2**32 - 1}, {"k": 2**30}, {"disk_scale": -1.0}, {"max_solid_angle": float("nan")},
                    {"weight": "no-such-weight"}):
            with pytest.raises(InputError) as info:
                client.evaluate_points("cloud", *pts, **bad)
            _clear_error(info.value)
            assert "internal error" not in str(info.value)
        assert client.evaluate_points("cloud", *pts).shape == (m, 3)  # and it still serves


@settings(FUZZ, max_examples=max(10, EXAMPLES // 3))
@given(cut=st.floats(0.0, 1.0, exclude_max=True) | st.none(),
       changes=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 255)), min_size=1,
                        max_size=3))
def test_damaged_stages_are_a_clear_error_or_bake(rendered_tiles, tmp_path_factory, cut, changes):
    """A shot layer damaged on its way to the farm (cut short, or up to three
    bytes replaced): the bake fails with a pointsss error, or bakes what is left."""
    import pointsss

    raw = bytearray((rendered_tiles[0][0].parent / "plane.usda").read_bytes())
    if cut is not None:
        raw = raw[:int(cut * len(raw))]
    else:
        for where, byte in changes:
            raw[int(where * len(raw))] = byte
    work = tmp_path_factory.mktemp("stage")
    (work / "shot.usda").write_bytes(bytes(raw))
    try:
        pointsss.bake(work / "shot.usda", 1, work / "cloud", spacing=0.2, camera="/World/Camera")
    except Exception as err:  # noqa: BLE001 - judged below
        _clear_error(err)
        event(type(err).__name__)
        assert not (work / "cloud").exists()
    else:
        event("baked")
        open_cloud(work / "cloud").verify()
