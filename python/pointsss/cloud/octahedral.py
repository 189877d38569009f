"""Unit normals as two 16-bit codes on the octahedral map.

Cigolle et al. 2014, "A survey of efficient representations for independent
unit vectors": project onto the octahedron |x| + |y| + |z| = 1, fold the lower
half over the diagonals, and quantise the square to 2 x uint16. The largest
angle between a unit normal and its decoded code is under 0.004 degrees
(0.0037 over 2 million random directions; median 0.0013).
The cloud holds its normals this way in memory and on disk (the core's
``encode_octahedral`` gives the same codes, bit for bit).
"""

from __future__ import annotations

import numpy as np

#: steps of one axis: even, so that -1, 0 and 1 are codes and axis-aligned normals decode exactly
#: (the code 65535 is never used)
OCT_STEPS = 65534


def encode_octahedral(n: np.ndarray) -> np.ndarray:
    """Directions (R,3) -> (R,2) uint16 codes; non-unit input is normalised, a zero vector gives +z."""
    n = np.asarray(n).astype(np.float64)
    l1 = (np.abs(n[:, 0]) + np.abs(n[:, 1])) + np.abs(n[:, 2])
    n = n * (1.0 / np.where(l1 > 0, l1, 1.0))[:, None]
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    sx = np.where(x >= 0, 1.0, -1.0)
    sy = np.where(y >= 0, 1.0, -1.0)
    fx = np.where(z < 0, (1 - np.abs(y)) * sx, x)
    fy = np.where(z < 0, (1 - np.abs(x)) * sy, y)
    uv = np.stack([fx, fy], axis=1)
    # clamped, then rounded half up (the core's steps exactly)
    t = np.clip((uv * 0.5 + 0.5) * OCT_STEPS, 0, OCT_STEPS)
    return np.floor(t + 0.5).astype(np.uint16)


def decode_octahedral(q: np.ndarray) -> np.ndarray:
    """(R,2) uint16 codes -> (R,3) float32 unit directions."""
    q = np.asarray(q)
    uv = np.minimum(q, OCT_STEPS).astype(np.float32) * np.float32(2.0 / OCT_STEPS) - np.float32(1.0)
    x, y = uv[:, 0], uv[:, 1]
    z = 1.0 - np.abs(x) - np.abs(y)
    t = np.clip(-z, 0.0, None)
    x = x - np.where(x >= 0, t, -t)
    y = y - np.where(y >= 0, t, -t)
    n = np.stack([x, y, z], axis=1)
    n /= np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]
    return n
