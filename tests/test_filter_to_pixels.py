"""evaluate.shading.filter_to_pixels: the camera-order path gives the bits of np.bincount's sums,
for one and many samples per pixel, signed zeros, NaN and infinities, and any other order still sums
by pixel."""

from __future__ import annotations

import numpy as np
import pytest

from pointsss.evaluate.shading import filter_to_pixels


def _bincount(pixel, weights, values, n):
    vals = np.asarray(values, np.float64).reshape(len(pixel), -1)
    return np.stack([np.bincount(pixel, weights=weights * vals[:, c], minlength=n) for c in range(vals.shape[1])],
                    axis=1)


@pytest.mark.parametrize("spp", [1, 2, 3, 4, 9])
def test_camera_order_sums_are_bincounts_bits(spp):
    rng = np.random.default_rng(spp)
    n = 997
    pixel = np.repeat(np.arange(n, dtype=np.int64), spp)
    weights = np.full(len(pixel), 1.0 / spp)
    values = rng.normal(size=(len(pixel), 5)) * 10.0 ** rng.integers(-30, 30, size=(len(pixel), 1))
    values[::7, 1] = -0.0  # a signed zero: bincount's sum starts at +0.0
    values[3, 2], values[5, 3], values[8, 4] = np.nan, np.inf, -np.inf
    got, want = filter_to_pixels(pixel, weights, values, n), _bincount(pixel, weights, values, n)
    assert got.shape == (n, 5)
    assert got.tobytes() == want.tobytes()


def test_one_channel_and_coverage():
    pixel = np.arange(6)
    got = filter_to_pixels(pixel, np.ones(6), np.array([1.0, 0.0, 1.0, 1.0, 0.0, 0.0]), 6)
    assert got[:, 0].tolist() == [1.0, 0.0, 1.0, 1.0, 0.0, 0.0]


def test_other_orders_still_sum_by_pixel():
    rng = np.random.default_rng(3)
    pixel = rng.permutation(np.repeat(np.arange(50), 4))
    values = rng.random((200, 3))
    got = filter_to_pixels(pixel, np.full(200, 0.25), values, 50)
    assert got.tobytes() == _bincount(pixel, np.full(200, 0.25), values, 50).tobytes()
    # fewer samples than pixels (a pixel with none is 0)
    got = filter_to_pixels(np.array([0, 2, 2]), np.ones(3), np.ones(3), 4)
    assert got[:, 0].tolist() == [1.0, 0.0, 2.0, 0.0]
    assert filter_to_pixels(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2)), 0).shape == (0, 2)
