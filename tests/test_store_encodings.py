"""Property tests of the quantized encodings' error bounds (hypothesis)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as hs
from hypothesis.extra import numpy as hnp

from pointsss.cloud import store as st

finite_pos = hs.floats(min_value=2.0**-100, max_value=2.0**127, allow_nan=False, allow_infinity=False, width=32)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float32, hs.integers(1, 200), elements=hs.one_of(hs.just(0.0), finite_pos)))
def test_log_uint16_relative_error_and_exact_zeros(x):
    params = st.log_params(x)
    q = st.encode_log_uint16(x, params)
    y = st.decode_log_uint16(q, params)
    assert np.array_equal(y == 0, x == 0)
    nz = x > 0
    if nz.any():
        top = x[nz].max()
        # values the range keeps (within e^65 of the maximum) come back within half a step
        kept = nz & (np.log(x.astype(np.float64), where=nz, out=np.zeros(x.shape)) >= params["log_min"])
        rel = np.abs(y[kept].astype(np.float64) / x[kept] - 1)
        assert rel.max(initial=0) <= params["log_step"] / 2 + 1e-6
        assert params["log_step"] <= st.LOG_STEP_MAX
        # flushed values are tiny against the maximum
        assert np.all(y[nz & ~kept] <= top * np.exp(-60))
    assert np.isfinite(y).all()


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float64, hs.tuples(hs.integers(1, 100), hs.just(3)),
                  elements=hs.floats(-1, 1, allow_nan=False)))
def test_octahedral_angle_error(v):
    norm = np.linalg.norm(v, axis=1)
    v = v[norm > 1e-3] / norm[norm > 1e-3, None]
    if len(v) == 0:
        return
    y = st.decode_octahedral(st.encode_octahedral(v.astype(np.float32))).astype(np.float64)
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(y, v), axis=1), np.sum(y * v, axis=1)))
    assert ang.max() < 0.01
    assert np.allclose(np.linalg.norm(y, axis=1), 1, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(hs.integers(1, 5), hs.floats(-1e5, 1e5, allow_nan=False), hs.floats(1e-3, 1e3), hs.integers(0, 2**31))
def test_chunk_uint16_error_and_box_containment(n_chunks, offset, size, seed):
    rng = np.random.default_rng(seed)
    rows = 16
    x = (offset + rng.uniform(0, size, (n_chunks * rows, 3))).astype(np.float32)
    chunk = np.arange(len(x)) // rows
    box = np.stack([np.stack([x[chunk == c].min(0), x[chunk == c].max(0)]) for c in range(n_chunks)])
    q = st.encode_chunk_uint16(x, box, chunk)
    y = st.decode_chunk_uint16(q, box, chunk)
    step = (box[:, 1].astype(np.float64) - box[:, 0]) / 65535
    ulp = np.spacing(np.abs(x).max()).astype(np.float64) * 4
    assert np.all(np.abs(y.astype(np.float64) - x) <= step[chunk] * 0.5 + ulp)
    # a box of the first 8 rows, floored/ceiled, holds its decoded points
    lo = st.decode_chunk_uint16(st.encode_chunk_uint16(x[:8].min(0, keepdims=True), box, chunk[:1], "floor"), box, chunk[:1])
    hi = st.decode_chunk_uint16(st.encode_chunk_uint16(x[:8].max(0, keepdims=True), box, chunk[:1], "ceil"), box, chunk[:1])
    assert np.all(y[:8] >= lo) and np.all(y[:8] <= hi)
