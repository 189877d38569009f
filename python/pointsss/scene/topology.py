"""Checking a mesh's authored topology face by face.

A damaged or hand-edited mesh may hold faces that cannot be drawn: fewer
than 3 vertices, a negative or absurd vertex count, counts that run past the
end of ``faceVertexIndices``, an index outside the points, or a point that is
NaN or infinite. ``check_faces`` finds them without allocating anything sized
by the authored counts (a count of 2^40 costs nothing), so that the scene
reader can drop those faces, keep the rest of the mesh and say what it dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: A face with more vertices than this is taken for damage (no modelling tool
#: writes one; triangulating it would take minutes).
MAX_FACE_VERTICES = 1 << 16

#: Points and face-vertex indices one mesh may hold. USD reads an array the
#: size its layer says; a layer damaged in transit can claim far more than any
#: shot holds, and this is where the reader stops before copying it.
MAX_MESH_POINTS = 1 << 28
MAX_MESH_FACE_VERTICES = 1 << 29

FEWER_THAN_3 = "fewer than 3 vertices"
NEGATIVE_COUNT = "a negative faceVertexCount"
NONFINITE_POINT = "a point that is not finite (NaN or inf)"


def too_many_vertices() -> str:
    return f"more than {MAX_FACE_VERTICES} vertices"


def past_the_end(total: int, n_indices: int) -> str:
    return (f"past the end of faceVertexIndices (faceVertexCounts sum to {total} but there are "
            f"{n_indices} faceVertexIndices)")


def index_outside(n_points: int) -> str:
    return f"a face-vertex index outside the {n_points} points"


@dataclass
class FaceCheck:
    """What check_faces found.

    keep: (F,) True for the faces that can be drawn.
    starts, ends: (F,) each face's span in faceVertexIndices (meaningful where keep).
    problems: reason -> number of faces dropped for it, in the order found.
    unused_indices: faceVertexIndices past the last face (counts summing short).
    """

    keep: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    problems: dict[str, int] = field(default_factory=dict)
    unused_indices: int = 0

    @property
    def dropped(self) -> int:
        return int(np.count_nonzero(~self.keep))

    def corner_mask(self, n_indices: int) -> np.ndarray:
        """(N,) True for the faceVertexIndices of the kept faces."""
        d = np.zeros(n_indices + 1, np.int64)
        np.add.at(d, self.starts[self.keep], 1)
        np.add.at(d, self.ends[self.keep], -1)
        return np.cumsum(d[:-1]) > 0


def check_faces(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> FaceCheck:
    """Which faces of (points (V,3), faceVertexCounts (F,), faceVertexIndices (N,))
    can be drawn. Each dropped face is counted under the first reason that
    applies: negative count, fewer than 3 vertices, absurd count, past the end
    of the indices, an index outside the points, a non-finite point."""
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    n_pts, n_idx = len(points), len(indices)
    used = np.maximum(counts, 0)  # a negative count consumes no index
    ends = np.cumsum(used)
    starts = ends - used
    total = int(ends[-1]) if len(ends) else 0
    bad_index = (indices < 0) | (indices >= n_pts)
    finite = np.isfinite(points).all(axis=1) if n_pts else np.zeros(0, bool)
    bad_point = np.zeros(n_idx, bool)
    ok = ~bad_index
    bad_point[ok] = ~finite[indices[ok]]
    lo, hi = np.minimum(starts, n_idx), np.minimum(ends, n_idx)

    def any_in_face(flags: np.ndarray) -> np.ndarray:
        cs = np.concatenate([[0], np.cumsum(flags, dtype=np.int64)])
        return (cs[hi] - cs[lo]) > 0

    tests = [
        (NEGATIVE_COUNT, counts < 0),
        (FEWER_THAN_3, counts < 3),
        (too_many_vertices(), counts > MAX_FACE_VERTICES),
        (past_the_end(total, n_idx), ends > n_idx),
        (index_outside(n_pts), any_in_face(bad_index)),
        (NONFINITE_POINT, any_in_face(bad_point)),
    ]
    keep = np.ones(len(counts), bool)
    problems: dict[str, int] = {}
    for reason, bad in tests:
        hit = keep & bad
        n = int(np.count_nonzero(hit))
        if n:
            problems[reason] = n
            keep &= ~hit
    return FaceCheck(keep=keep, starts=starts, ends=ends, problems=problems,
                     unused_indices=max(0, n_idx - total))


def describe(problems: dict[str, int]) -> str:
    """``"3 faces dropped (a point that is not finite (NaN or inf)); 1 face dropped (...)"``."""
    return "; ".join(f"{n} face{'s' if n != 1 else ''} dropped ({why})" for why, n in problems.items())
