"""Requests whose answer cannot be held are refused before any allocation."""

from __future__ import annotations

import numpy as np
import pytest

from pointsss import PointCloud
from pointsss.cloud.pointcloud import MAX_KNN_ENTRIES
from pointsss.errors import InputError


def test_knn_refuses_an_answer_beyond_the_limit_and_names_it() -> None:
    cloud = PointCloud(np.random.default_rng(0).random((20, 3)), np.tile([0.0, 0.0, 1.0], (20, 1)),
                       np.ones(20), np.ones((20, 3)))
    dist, index = cloud.knn(np.zeros((4, 3)), 25)  # k > N: padded, not refused
    assert dist.shape == (4, 25) and np.isinf(dist[:, 20:]).all() and (index[:, 20:] == -1).all()
    with pytest.raises(InputError, match=r"k = 1073741824 .*limit 268435456"):
        cloud.knn(np.zeros((1, 3)), MAX_KNN_ENTRIES * 4)
