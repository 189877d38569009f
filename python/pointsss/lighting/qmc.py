"""Deterministic low-discrepancy sampling shared by lighting and surface sampling.

Every random number in pointsss comes from a hash of something that does not
change between frames (a quantised world position, a prim path and triangle
index, a seed), so a static point is lit and placed identically in every frame,
in the bake and in the evaluation.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

_M1 = np.uint64(0xBF58476D1CE4E5B9)  # splitmix64 finaliser constants
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_TO_UNIT = 1.0 / 2.0**53


def mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 array (wrapping arithmetic)."""
    x = np.asarray(x, dtype=np.uint64).copy()
    with np.errstate(over="ignore"):
        x ^= x >> np.uint64(30)
        x *= _M1
        x ^= x >> np.uint64(27)
        x *= _M2
        x ^= x >> np.uint64(31)
    return x


def hash_combine(h: np.ndarray, v: Any) -> np.ndarray:
    """Fold the uint64 values v into the hashes h."""
    with np.errstate(over="ignore"):
        return mix64(np.asarray(h, np.uint64) ^ (np.asarray(v).astype(np.uint64) + _GOLDEN))


def string_hash(s: str) -> int:
    """A stable 64-bit hash of a string (Python's hash() changes per process)."""
    return int.from_bytes(hashlib.blake2b(s.encode("utf-8"), digest_size=8).digest(), "little")


def unit_floats(h: np.ndarray) -> np.ndarray:
    """Map uint64 hashes to floats in [0, 1) with 53 random bits."""
    return (np.asarray(h, np.uint64) >> np.uint64(11)).astype(np.float64) * _TO_UNIT


def position_hash(points: np.ndarray, quantum: float, salt: int = 0) -> np.ndarray:
    """Hash of positions quantised to a grid of `quantum` scene units. (M,) uint64."""
    with np.errstate(invalid="ignore", over="ignore"):  # absurd magnitudes hash to something, never raise
        q = np.floor(np.asarray(points, dtype=np.float64) / quantum).astype(np.int64).view(np.uint64)
    h = np.full(q.shape[0], np.uint64(salt & 0xFFFFFFFFFFFFFFFF), dtype=np.uint64)
    for axis in range(3):
        h = hash_combine(h, q[:, axis])
    return h


def radical_inverse_base2(i: np.ndarray) -> np.ndarray:
    """Van der Corput radical inverse in base 2 of 32-bit indices."""
    x = np.asarray(i, dtype=np.uint64) & np.uint64(0xFFFFFFFF)
    x = ((x & np.uint64(0x55555555)) << np.uint64(1)) | ((x & np.uint64(0xAAAAAAAA)) >> np.uint64(1))
    x = ((x & np.uint64(0x33333333)) << np.uint64(2)) | ((x & np.uint64(0xCCCCCCCC)) >> np.uint64(2))
    x = ((x & np.uint64(0x0F0F0F0F)) << np.uint64(4)) | ((x & np.uint64(0xF0F0F0F0)) >> np.uint64(4))
    x = ((x & np.uint64(0x00FF00FF)) << np.uint64(8)) | ((x & np.uint64(0xFF00FF00)) >> np.uint64(8))
    x = ((x & np.uint64(0x0000FFFF)) << np.uint64(16)) | ((x & np.uint64(0xFFFF0000)) >> np.uint64(16))
    return x.astype(np.float64) / 2.0**32


def hammersley(n: int) -> np.ndarray:
    """The n-point 2D Hammersley set ((i+½)/n, radical inverse of i). (n,2) float64."""
    i = np.arange(n)
    return np.column_stack([(i + 0.5) / n, radical_inverse_base2(i)])


def rotated_points(n: int, shifts: np.ndarray) -> np.ndarray:
    """Hammersley set under a Cranley–Patterson rotation per row of shifts (M,2). (M,n,2)."""
    base = hammersley(n)
    out = base[None, :, :] + np.asarray(shifts, dtype=np.float64)[:, None, :]
    return out - np.floor(out)
