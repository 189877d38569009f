"""The disk-corrected global term is unbiased when samples lie inside the disk.

A sample's own-disk mean of Rd (used so that coincident points stay finite)
is dominated by r ~ 0, where the disk weight w is ~ 0; applying it inside the
local term's disk overcounted w Rd by several per cent at low densities.
"""

from __future__ import annotations

import numpy as np

import pointsss

# skin1 (Jensen et al. 2001), per mm
SIGMA_A = (0.032, 0.17, 0.48)
SIGMA_S_PRIME = (0.74, 0.88, 1.01)


def _jittered_plane(spacing: float, half: float, seed: int) -> pointsss.PointCloud:
    rng = np.random.default_rng(seed)
    g = np.arange(-half, half, spacing)
    x, y = np.meshgrid(g, g)
    pos = np.c_[x.ravel() + rng.uniform(0, spacing, x.size), y.ravel() + rng.uniform(0, spacing, x.size),
                np.zeros(x.size)]
    n = len(pos)
    return pointsss.PointCloud(pos, np.tile([0.0, 0.0, 1.0], (n, 1)), np.full(n, spacing * spacing),
                               np.ones((n, 3), np.float32))


def _relative_error(cloud, profile, queries, **kw) -> np.ndarray:
    m = len(queries)
    got = pointsss.Integrator(cloud, profile, **kw).exitance(queries, np.tile([0.0, 0.0, 1.0], (m, 1)),
                                                            np.ones((m, 3)))
    return got / profile.total_reflectance() - 1.0


def test_disk_method_is_unbiased_at_low_density_under_uniform_light():
    profile = pointsss.Dipole(SIGMA_A, SIGMA_S_PRIME, 1.3)
    blue_mfp = 1.0 / np.sqrt(3 * SIGMA_A[2] * (SIGMA_A[2] + SIGMA_S_PRIME[2]))
    spacing = 3.5 * blue_mfp  # the blue channel badly undersampled
    cloud = _jittered_plane(spacing, 48.0, seed=1)
    rng = np.random.default_rng(2)
    queries = np.c_[rng.uniform(-2, 2, (3000, 2)), np.zeros(3000)]
    for scale in (2.0, 3.0, 4.0):
        rel = _relative_error(cloud, profile, queries, disk=True, disk_scale=scale)
        # standard error of the mean is ~ rmse / sqrt(3000) < 0.1 %
        assert np.all(np.abs(rel.mean(axis=0)) < 0.003), (scale, rel.mean(axis=0))
    # and the disk at this density beats the plain method at 12x the density
    dense = _jittered_plane(spacing / np.sqrt(12.0), 40.0, seed=3)
    plain = _relative_error(dense, profile, queries[:1000] * 0.5, disk=False)
    disk = _relative_error(cloud, profile, queries, disk=True, disk_scale=4.0)
    rmse = lambda e: np.sqrt((e ** 2).mean(axis=0))  # noqa: E731
    assert np.all(rmse(disk) < rmse(plain)), (rmse(disk), rmse(plain))
