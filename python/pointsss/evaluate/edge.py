"""The local term across lighting edges.

Eq. (2) takes the irradiance inside the disk to be E(x), which is exact under
smooth light and wrong within α of a shadow edge. Where the cloud says that
the light inside the disk is not a plane through E(x), the evaluator, which
can light any point at full resolution, adds

    ΔL_c(x) = 2π ∫_0^α w̄(r/α) Rd_c(r) (E_c(x + r·u(φ)) − E_c(x)) r dr dφ / 2π

a control variate on the exact constant-E term: it is 0 where E is constant,
and it needs no cloud points, so it adds no sampling noise from the cloud.

Which points get it (``edge_flags``): a gradient of E integrates to zero
over the disk, so only what the cloud's irradiance inside the disk does
beyond the best plane through E(x) can change the local term (the core's
``residual_mean``, whose mean also cancels the cloud's sampling noise). A
point is corrected where that residual, times the local term, could move
its exitance by more than ``threshold`` of itself: a shadow's edge, a
terminator, not the cosine falloff of a lit sphere nor a noisy penumbra.

Three estimates of ΔL:

- ``step_edge_correction`` (the default): a straight step of the hard
  lights (``step_lights``: a sun, a point light; one shadow ray each, no
  sampling noise) along the cloud's gradient. x and the two ends of the
  chord x ± α·u are lit; where an end differs from x, bisection places the
  step, each round halving the weight of the disk still in doubt, and the
  disk beyond it is weighted in closed form (``half_plane_weight``). Its
  points are integrated again with a disk EDGE_DISK_FACTOR times wider
  first (tile.py), so that less of the step is left to the cloud's coarse
  sampling in the global term; ``step_kinds`` first finds, with no weight
  tables, the points whose chord over that disk shows a ramp (a
  terminator), which keep their own disk and take the line model. Points the flags pass over get the cloud's
  own offset of E over the disk (``cloud_offset_correction``, no rays)
  where the rig has sampled lights, whose noise in E(x) the disk averages.
- ``line_edge_correction``: the light taken to vary along one
  direction inside the disk, the cloud's gradient (the core's ``gradient``).
  It is read from the light model at points of that line, more of them where
  it jumps, and each point's strip of the disk is weighted exactly. There are
  no random numbers, and 14 points place a hard edge to α/256.
- ``local_edge_correction``: a Monte Carlo estimate over the whole disk, with
  no assumption on the light's shape. Radii are drawn from the mixture over
  channels of each channel's normalised 2π r Rd(r) on [0, α] (inverse CDF
  from the profile's cumulative table). Angles come from a rotated Hammersley
  set, seeded by the shading point's position on a fixed grid
  (``seed_quantum``).

Either way a point's correction depends on that point alone, so every
tiling, batch and frame gives the same pixel.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..lighting.qmc import position_hash, rotated_points, unit_floats

#: points whose exitance the cloud's irradiance, beyond a plane through E(x), could move by
#: more than this fraction of itself get the correction (edge_flags)
DEFAULT_EDGE_THRESHOLD = 0.02
#: light-model points per corrected shading point: on the line (method "line", of which
#: DEFAULT_LINE_REFINE placed where the light jumps) or on the disk (method "disk", a multiple of 3)
DEFAULT_EDGE_SAMPLES = 10
#: "line": the light as a function of one coordinate, along the cloud's gradient (line_edge_correction);
#: "disk": a Monte Carlo estimate over the whole disk (local_edge_correction);
#: "step": a straight step of the hard lights, placed by bisection, in closed form (step_edge_correction)
EDGE_METHODS = ("line", "disk", "step")
DEFAULT_EDGE_METHOD = "step"
#: light-model directions per area light, dome or wide distant light at each tangent-disk point
DEFAULT_EDGE_LIGHT_SAMPLES = 4
# points of the inverse-CDF table, log-spaced in radius
_TABLE_POINTS = 512
# grid (scene units) on which a shading point's position seeds its rotation, when the caller
# gives none: a fixed grid, so that a point's samples depend on nothing but the point
DEFAULT_SEED_QUANTUM = 1e-4

IrradianceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
#: surface_at(points (K,3), normals (K,3), heights (K,)) -> (points, normals, valid (K,) bool): the
#: surface point under each tangent-disk point (a ray down the normal from ``heights`` above it)
SurfaceFn = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def _wbar(t: np.ndarray, weight: str) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    if weight == "smootherstep":
        return 1.0 - t * t * t * (t * (6.0 * t - 15.0) + 10.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


def _tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    helper = np.where(np.abs(n[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t = np.cross(n, helper)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    return t, np.cross(n, t)


class _RadialTable:
    """Inverse of F_c(r) = 2π ∫_0^r Rd_c(s) s ds, per channel, on a log grid."""

    def __init__(self, profile) -> None:
        r_max = float(profile.max_radius)
        self.r = np.concatenate([[0.0], np.geomspace(r_max * 1e-7, r_max, _TABLE_POINTS)])
        self.F = np.vstack([np.zeros((1, 3)), np.asarray(profile.local_term(self.r[1:], weight="none"))])
        self.F = np.maximum.accumulate(self.F, axis=0)  # monotone for np.interp
        self.profile = profile

    def cdf(self, r: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(r, self.r, self.F[:, c]) for c in range(3)], axis=-1)

    def inverse(self, u: np.ndarray, c: int) -> np.ndarray:
        return np.interp(u, self.F[:, c], self.r)


def _by_channel_radius(fn: Callable, profile, alpha: np.ndarray, arrays: tuple, irradiance_at: IrradianceFn,
                       **kw) -> np.ndarray:
    """``fn`` (a correction taking one radius per point) for radii per channel, alpha (M,3): channel
    c's column of the call with its own radii; channels of a point that share a radius share its call."""
    m = len(alpha)
    out = np.zeros((m, 3))
    done = np.zeros((m, 3), bool)
    arrays = tuple(np.asarray(x) for x in arrays)
    for c in range(3):
        rows = np.flatnonzero(~done[:, c])
        if rows.size == 0:
            continue
        a = alpha[rows, c]
        sub = {k: (v[rows] if isinstance(v, np.ndarray) and v.shape[:1] == (m,) else v) for k, v in kw.items()}
        got = fn(profile, a, *(x[rows] for x in arrays), irradiance_at, **sub)
        same = (alpha[rows] == a[:, None]) & ~done[rows]
        out[rows] = np.where(same, got, out[rows])
        done[rows] |= same
    return out


def _local_share(profile, alpha: np.ndarray, weight: str) -> np.ndarray:
    """Mean over channels of T_c(α_c), alpha (M,) or per channel (M,3)."""
    if alpha.ndim == 1:
        return np.mean(np.asarray(profile.local_term(alpha, weight=weight), np.float64), axis=1)
    return np.mean([np.asarray(profile.local_term(alpha[:, c], weight=weight), np.float64)[:, c]
                    for c in range(3)], axis=0)


def edge_flags(profile, alpha: np.ndarray, residual: np.ndarray, exitance: np.ndarray,
               threshold: float = DEFAULT_EDGE_THRESHOLD, weight: str = "smoothstep") -> np.ndarray:
    """Which shading points need the correction: (M,) bool.

    alpha (M,) disk radii or (M,3) per channel (the core's), residual (M,) the core's ``residual_mean``: the
    mean, weighted by the local term's share 1 − w(r/α), of the summed cloud
    irradiance inside the disk less the plane through E(x) that fits it best;
    exitance (M,3) the uncorrected M(x). A gradient cancels over the disk, and
    so does the cloud's sampling noise in the mean; what is left, times the
    local term T_c(α), estimates how far the correction moves the summed
    exitance. A point is flagged where that exceeds ``threshold`` of the
    exitance itself.
    """
    alpha = np.asarray(alpha, np.float64)
    residual = np.abs(np.asarray(residual, np.float64))
    out = np.zeros(len(alpha), bool)
    live = np.flatnonzero((residual > 0) & (alpha.reshape(len(alpha), -1).max(axis=1) > 0))
    if live.size == 0:
        return out
    share = _local_share(profile, alpha[live], weight)
    change = share * residual[live]
    total = np.sum(np.asarray(exitance, np.float64)[live], axis=1)
    out[live] = change > float(threshold) * total
    return out


def local_edge_correction(profile, alpha: np.ndarray, points: np.ndarray, normals: np.ndarray,
                          e_x: np.ndarray, irradiance_at: IrradianceFn, *, samples: int = DEFAULT_EDGE_SAMPLES,
                          weight: str = "smoothstep", surface_at: SurfaceFn | None = None,
                          seed_quantum: float = DEFAULT_SEED_QUANTUM) -> np.ndarray:
    """ΔL (M,3) to add to the local term at shading points with disk radius alpha (M,), or (M,3) per channel.

    irradiance_at(points (K,3), normals (K,3)) -> (K,3) must be the same light
    model that gave e_x (M,3) at ``points``. surface_at, when given, moves each
    tangent-disk sample onto the surface (with its own normal) before it is
    lit: on a curved or faceted mesh a tangent-plane point can lie under the
    surface, where its shadow ray would hit the mesh itself. Samples it
    cannot place count as lit like x. seed_quantum (scene units) is the grid
    on which a point's position seeds its samples' rotation.
    """
    m = len(alpha)
    out = np.zeros((m, 3))
    if m == 0 or samples <= 0:
        return out
    if np.ndim(alpha) == 2:
        return _by_channel_radius(local_edge_correction, profile, np.asarray(alpha, np.float64),
                                  (points, normals, e_x), irradiance_at, samples=samples, weight=weight,
                                  surface_at=surface_at, seed_quantum=seed_quantum)
    n_s = max(3, int(samples) - int(samples) % 3)
    table = _RadialTable(profile)
    alpha = np.asarray(alpha, np.float64)
    f_alpha = table.cdf(alpha)  # (M,3) energy of each channel inside the disk
    ok = np.all(f_alpha > 0, axis=1) & (alpha > 0)
    if not np.any(ok):
        return out
    idx = np.flatnonzero(ok)
    a, fa = alpha[idx], f_alpha[idx]
    seeds = position_hash(np.asarray(points, np.float64)[idx], quantum=float(seed_quantum), salt=0x5EED)
    shift = np.column_stack([unit_floats(seeds), unit_floats(seeds ^ np.uint64(0x9E3779B97F4A7C15))])
    uv = rotated_points(n_s, shift)  # (K, n_s, 2)
    radii = np.empty((len(idx), n_s))
    for j in range(n_s):  # sample j follows channel j % 3's radial density
        c = j % 3
        radii[:, j] = table.inverse(uv[:, j, 0] * fa[:, c], c)
    phi = 2.0 * np.pi * uv[:, :, 1]
    t, b = _tangent_frames(np.asarray(normals, np.float64)[idx])
    offs = radii[..., None] * (np.cos(phi)[..., None] * t[:, None, :] + np.sin(phi)[..., None] * b[:, None, :])
    xs = (np.asarray(points, np.float64)[idx][:, None, :] + offs).reshape(-1, 3)
    ns = np.repeat(np.asarray(normals, np.float64)[idx], n_s, axis=0)
    valid = np.ones(len(xs), bool)
    if surface_at is not None:
        xs, ns, valid = surface_at(xs, ns, np.maximum(radii.ravel(), 1e-12))
    e_s = np.asarray(irradiance_at(xs, ns), np.float64).reshape(len(idx), n_s, 3)
    e_s = np.where(valid.reshape(len(idx), n_s, 1), e_s, np.asarray(e_x, np.float64)[idx][:, None, :])
    # mixture pdf of r: (1/3) Σ_c f_c(r) / F_c(α), with f_c = 2π r Rd_c(r)
    rd = np.asarray(profile.rd(radii.ravel()), np.float64).reshape(len(idx), n_s, 3)
    f = 2.0 * np.pi * radii[..., None] * rd
    pdf = np.mean(f / fa[:, None, :], axis=2)
    wb = _wbar(radii / a[:, None], weight)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(pdf[..., None] > 0, f / pdf[..., None], 0.0)
    de = e_s - np.asarray(e_x, np.float64)[idx][:, None, :]
    out[idx] = np.sum(wb[..., None] * ratio * de, axis=1) / n_s
    return np.where(np.isfinite(out), out, 0.0)


# -- the line model ------------------------------------------------------------------------------

#: light-model points on the line through x along the cloud's gradient
DEFAULT_LINE_PROBES = 8
#: extra points, one per round, where the line's light jumps across the heaviest interval
DEFAULT_LINE_REFINE = 6
# the strip-mass table: radial cells of the disk, geometric in r/α (the weight 2π r Rd peaks near
# x), and points t = s/α = v|v| of the line, v evenly spaced (dense near x, as the strips' weight is)
_LINE_CELLS = np.concatenate([[0.0], np.geomspace(1e-4, 1.0, 48)])
_LINE_NODES = 0.5 * (_LINE_CELLS[1:] + _LINE_CELLS[:-1])
_LINE_GRID = 65
_LINE_V = np.linspace(-1.0, 1.0, _LINE_GRID)
# share of the circle of radius node·α whose coordinate along the line is below t·α: (grid, nodes)
_LINE_BELOW = 1.0 - np.arccos(np.clip((_LINE_V * np.abs(_LINE_V))[:, None] / _LINE_NODES[None, :],
                                       -1.0, 1.0)) / np.pi
#: the points t = s / α of line_tables' grid (dense near x)
LINE_GRID_T = _LINE_V * np.abs(_LINE_V)


def _strip_table(table: _RadialTable, profile, alpha: np.ndarray, weight: str,
                 channel: int | None = None) -> np.ndarray:
    """C_c(s) (M, _LINE_GRID, 3): the local term's weight 2π w̄ Rd r over the part of the disk
    whose coordinate along a line through x is below s, on the grid of s/α over [-1, 1]; with
    ``channel``, that channel's alone, (M, _LINE_GRID, 1)."""
    m = len(alpha)
    r = (alpha[:, None] * _LINE_CELLS[None, :]).ravel()
    if channel is None:
        cum = table.cdf(r).reshape(m, len(_LINE_CELLS), 3)
    else:
        cum = np.interp(r, table.r, table.F[:, channel]).reshape(m, len(_LINE_CELLS), 1)
    mass = np.diff(cum, axis=1) * _wbar(_LINE_NODES, weight)[None, :, None]  # (M, cells, C)
    total = np.asarray(profile.local_term(alpha, weight=weight), np.float64)
    if channel is not None:
        total = total[:, channel:channel + 1]
    have = mass.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        mass *= np.where(have > 0, total / have, 0.0)[:, None, :]
    return np.matmul(_LINE_BELOW, mass)  # (grid, cells) @ (M, cells, C)


def _strip_below(c_table: np.ndarray, t: np.ndarray) -> np.ndarray:
    """C(s) (M, P, 3) at t = s / α (M, P) in [-1, 1], by linear interpolation of the table in v."""
    t = np.clip(t, -1.0, 1.0)
    x = (np.sign(t) * np.sqrt(np.abs(t)) + 1.0) * 0.5 * (_LINE_GRID - 1)
    i = np.minimum(np.floor(x).astype(np.int64), _LINE_GRID - 2)
    f = (x - i)[..., None]
    rows = np.arange(len(c_table))[:, None]
    return c_table[rows, i] * (1.0 - f) + c_table[rows, i + 1] * f


def _line_directions(normals: np.ndarray, gradient: np.ndarray | None) -> np.ndarray:
    """Unit tangent directions along the cloud's gradient (a tangent of the frame where it has none)."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    t, _ = _tangent_frames(n)
    if gradient is None:
        return t
    g = np.asarray(gradient, np.float64)
    g = g - np.einsum("ij,ij->i", g, n)[:, None] * n
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    return np.where(norm > 0, g / np.maximum(norm, 1e-300), t)


def _chord_frames(points: np.ndarray, normals: np.ndarray, gradient: np.ndarray | None,
                  idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The positions, unit normals and line directions u (each (K,3) float64, u along the gradient where one
    is given) of the shading points idx, for a line or chord x + t·α·u through each."""
    nrm = np.asarray(normals, np.float64)[idx]
    u = _line_directions(nrm, None if gradient is None else np.asarray(gradient, np.float64)[idx])
    return np.asarray(points, np.float64)[idx], nrm, u


def line_edge_correction(profile, alpha: np.ndarray, points: np.ndarray, normals: np.ndarray,
                         e_x: np.ndarray, irradiance_at: IrradianceFn, *, gradient: np.ndarray | None = None,
                         probes: int = DEFAULT_LINE_PROBES, refine: int = DEFAULT_LINE_REFINE,
                         weight: str = "smoothstep", surface_at: SurfaceFn | None = None) -> np.ndarray:
    """ΔL (M,3) as local_edge_correction (alpha (M,) or (M,3) per channel), with the light taken to vary
    only along one line.

    The light inside the disk is modelled as a function of the coordinate s
    along the cloud's gradient (``gradient`` (M,3), the core's): a straight
    shadow edge, a terminator, a smooth falloff. E is read from the light
    model at ``probes`` points of that line (midpoints of equal steps over
    [-α, α]) and at x, and ``refine`` more, one per round, inside the
    interval whose jump of E times strip weight is largest; between them E is
    the nearest point's. Each point stands for the strip of the disk nearest
    it, whose weight ∫ w̄ Rd dA comes from a table of the disk's strips, so
    ΔL = Σ_j (E_j − E(x)) · weight of strip j. No random numbers: the result
    depends on the shading point alone.
    """
    m = len(alpha)
    out = np.zeros((m, 3))
    if m == 0:
        return out
    if np.ndim(alpha) == 2:
        return _by_channel_radius(line_edge_correction, profile, np.asarray(alpha, np.float64),
                                  (points, normals, e_x), irradiance_at,
                                  gradient=None if gradient is None else np.asarray(gradient),
                                  probes=probes, refine=refine, weight=weight, surface_at=surface_at)
    alpha = np.asarray(alpha, np.float64)
    table = _RadialTable(profile)
    ok = np.all(table.cdf(alpha) > 0, axis=1) & (alpha > 0)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    a = alpha[idx]
    p, nrm, u = _chord_frames(points, normals, gradient, idx)
    ex = np.asarray(e_x, np.float64)[idx]
    c_table = _strip_table(table, profile, a, weight)
    # the same light along the line as line_rows_correction's, for functions that take no shading rows
    light = _chord_light(a, p, nrm, u, idx, ex, lambda xs, ns, _rows: irradiance_at(xs, ns),
                         None if surface_at is None else lambda xs, ns, h, _rows: surface_at(xs, ns, h), None)
    out[idx] = _line_sum(c_table, ex, light, probes, refine)
    return np.where(np.isfinite(out), out, 0.0)


def _line_sum(c_table: np.ndarray, ex: np.ndarray, light: Callable[[np.ndarray, np.ndarray], np.ndarray],
              probes: int, refine: int) -> np.ndarray:
    """ΔL (K,3) of the line model: E(x) ex (K,3), light(t (J,), rows (J,)) -> E (J,3) at x + t·α·u, the strip
    table c_table (K, _LINE_GRID, 3) on the grid of t; ``probes`` points at the midpoints of equal steps over
    [-1, 1] and ``refine`` more, one per round, where the jump of E times the strip weight is largest."""
    k = len(ex)
    n_p = max(2, int(probes))
    t0 = -1.0 + (2.0 * np.arange(n_p) + 1.0) / n_p
    ts = np.concatenate([t0, [0.0]])
    t_all = np.tile(ts, (k, 1))
    rows = np.repeat(np.arange(k), n_p)
    e_all = np.empty((k, n_p + 1, 3))
    e_all[:, :n_p] = light(np.tile(t0, k), rows).reshape(k, n_p, 3)
    e_all[:, n_p] = ex
    c_sum = c_table.sum(axis=2, keepdims=True) if refine > 0 else None  # the channels' weights together
    for _ in range(max(0, int(refine))):
        order = np.argsort(t_all, axis=1, kind="stable")
        t_sorted = np.take_along_axis(t_all, order, axis=1)
        e_sum = np.take_along_axis(e_all.sum(axis=2), order, axis=1)
        jump = np.abs(np.diff(e_sum, axis=1))
        weight_between = np.diff(_strip_below(c_sum, t_sorted)[..., 0], axis=1)
        score = jump * weight_between
        j = np.argmax(score, axis=1)
        live = np.flatnonzero(score[np.arange(k), j] > 0)
        t_new = np.zeros(k)
        e_new = ex.copy()
        if live.size:
            t_new[live] = 0.5 * (t_sorted[live, j[live]] + t_sorted[live, j[live] + 1])
            e_new[live] = light(t_new[live], live)
        # points with nothing to refine get a copy of x (weightless: it shares x's place)
        t_all = np.concatenate([t_all, t_new[:, None]], axis=1)
        e_all = np.concatenate([e_all, e_new[:, None, :]], axis=1)
    order = np.argsort(t_all, axis=1, kind="stable")
    t_sorted = np.take_along_axis(t_all, order, axis=1)
    e_sorted = np.take_along_axis(e_all, order[..., None], axis=1)
    bounds = np.concatenate([np.full((k, 1), -1.0), 0.5 * (t_sorted[:, 1:] + t_sorted[:, :-1]),
                             np.full((k, 1), 1.0)], axis=1)
    strip = np.diff(_strip_below(c_table, bounds), axis=1)  # (k, P, 3)
    return np.sum((e_sorted - ex[:, None, :]) * strip, axis=1)


def line_tables(profile, alpha: np.ndarray, weight: str = "smoothstep") -> np.ndarray:
    """(M, _LINE_GRID, 3): each channel's strip weight C_c(s) of its own disk α_c (alpha (M,), or (M,3) a radius
    per channel) on the grid of s / max_c α_c, the table that line_rows_correction reads: one line model over
    the widest disk serves every channel. A channel whose disk is narrower reads its own table at
    s / α_c (constant beyond its disk); a disk without weight gives 0."""
    alpha = np.asarray(alpha, np.float64)
    table = _RadialTable(profile)
    per = alpha.reshape(len(alpha), -1)
    widest = per.max(axis=1)

    def own(a: np.ndarray, channel: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        ok = (a > 0) & np.all(table.cdf(a) > 0, axis=1)
        return _strip_table(table, profile, np.where(ok, a, 1.0), weight, channel), ok

    shared = np.all(per == widest[:, None], axis=1)
    out = np.zeros((len(alpha), _LINE_GRID, 3))
    if shared.any():  # one radius for every channel: the table itself
        got, ok = own(widest[shared])
        out[shared] = np.where(ok[:, None, None], got, 0.0)
    rest = np.flatnonzero(~shared)
    if rest.size:
        t = LINE_GRID_T[None, :]
        for c in range(3):
            ac = per[rest, c]
            got, ok = own(ac, c)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(ok, widest[rest] / np.where(ok, ac, 1.0), 0.0)
            vals = _strip_below(got, t * ratio[:, None])[..., 0]
            out[rest, :, c] = np.where(ok[:, None], vals, 0.0)
    return out


def line_rows_correction(tables: np.ndarray, alpha: np.ndarray, points: np.ndarray, normals: np.ndarray,
                         e_x: np.ndarray, light_at: "RowLightFn", *, gradient: np.ndarray | None = None,
                         probes: int = DEFAULT_LINE_PROBES, refine: int = DEFAULT_LINE_REFINE,
                         surface_at: "RowSurfaceFn | None" = None) -> np.ndarray:
    """ΔL (M,3) of line_edge_correction's model with the strip tables of ``line_tables`` (one call per
    profile; the points of several profiles and etas go through one call here, so that each round of
    probes is one batch of rays), one line over the widest disk (alpha (M,) or (M,3)) for every channel.
    light_at(points, normals, rows) and surface_at(points, normals, heights, rows) as step_edge_correction's
    (rows: the shading points the probes stand for). No random numbers: the result depends on the shading
    point alone."""
    alpha = np.asarray(alpha, np.float64)
    widest = alpha.reshape(len(alpha), -1).max(axis=1)
    out = np.zeros((len(widest), 3))
    idx = np.flatnonzero((widest > 0) & (np.asarray(tables)[:, -1].sum(axis=1) > 0))
    if idx.size == 0:
        return out
    a = widest[idx]
    p, nrm, u = _chord_frames(points, normals, gradient, idx)
    ex = np.asarray(e_x, np.float64)[idx]
    light = _chord_light(a, p, nrm, u, idx, ex, light_at, surface_at, None)
    out[idx] = _line_sum(np.asarray(tables, np.float64)[idx], ex, light, probes, refine)
    return np.where(np.isfinite(out), out, 0.0)


# -- the step model ------------------------------------------------------------------------------

#: the step model's disk: flagged points are integrated again with disk_scale times this (3 -> 5 by default)
EDGE_DISK_FACTOR = 2.0
#: a chord point whose light lies between x's and the end's by more than this share of the jump shows a
#: ramp, not a step (step_edge_correction's ramps)
RAMP_TOLERANCE = 0.25
#: light-model points of the line model where the step model meets a ramp, LINE_EDGE_REFINE of them placed
#: where the light jumps most: a terminator's smooth cosine needs fewer than a step (bench_edge 1.050 % with
#: 12 / 4 as with 14 / 6, 1.055 % with 10 / 2; the sphere study at 1/12 3.92 % with each)
LINE_EDGE_SAMPLES = 12
LINE_EDGE_REFINE = 4
#: bisections of the chord x ± α·u that place each side's step (to α / 2^(n+1))
DEFAULT_STEP_BISECTIONS = 9
# radial cells of the half-plane weight: geometric in r/α, as the weight 2π r Rd peaks near x
_STEP_CELLS = np.concatenate([[0.0], np.geomspace(1e-5, 1.0, 96)])
_STEP_NODES = np.concatenate([[0.5e-5], np.sqrt(_STEP_CELLS[2:] * _STEP_CELLS[1:-1])])
# each cell's share beyond the line is averaged over these points of it (even in log r)
_STEP_SUB = np.concatenate([[[0.5e-5] * 4], np.exp(np.log(_STEP_CELLS[1:-1])[:, None] + np.log(
    _STEP_CELLS[2:] / _STEP_CELLS[1:-1])[:, None] * (np.arange(4) + 0.5)[None, :] / 4)])


#: the points t = |d| / α of the weight table (step_tables) that the step model's bisection inverts
STEP_T = np.linspace(0.0, 1.0, 129) ** 2


def _ring_mass(profile, alpha: np.ndarray, weight: str, table: _RadialTable) -> np.ndarray:
    """(M, cells, 3): the local term's weight in each ring of _STEP_CELLS, summing to T(α)."""
    m = len(alpha)
    cum = table.cdf((alpha[:, None] * _STEP_CELLS[None, :]).ravel()).reshape(m, len(_STEP_CELLS), 3)
    mass = np.diff(cum, axis=1) * _wbar(_STEP_NODES, weight)[None, :, None]
    total = np.asarray(profile.local_term(alpha, weight=weight), np.float64)
    have = mass.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return mass * np.where(have > 0, total / have, 0.0)[:, None, :]


def _share_beyond(t: np.ndarray) -> np.ndarray:
    """(..., cells): the share of each ring of _STEP_CELLS beyond a line at t = d/α ≥ 0."""
    return np.arccos(np.clip(np.asarray(t)[..., None, None] / _STEP_SUB, -1.0, 1.0)).mean(axis=-1) / np.pi


_STEP_SHARE = _share_beyond(STEP_T)  # (grid, cells)


def _beyond_table(profile, alpha: np.ndarray, weight: str, table: _RadialTable) -> np.ndarray:
    """(M, grid, 3): half_plane_weight at d = STEP_T · α."""
    return np.matmul(_STEP_SHARE, _ring_mass(profile, alpha, weight, table))  # (grid, cells) @ (M, cells, 3)


def _t_of_weight(wsum: np.ndarray, w: np.ndarray) -> np.ndarray:
    """t (M,) where the decreasing table wsum (M, grid) at STEP_T falls to w (M,), linearly between points."""
    i = np.clip((wsum > w[:, None]).sum(axis=1), 1, wsum.shape[1] - 1)
    rows = np.arange(len(w))
    w0, w1 = wsum[rows, i - 1], wsum[rows, i]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.clip(np.where(w0 > w1, (w0 - w) / (w0 - w1), 0.0), 0.0, 1.0)
    return STEP_T[i - 1] + f * (STEP_T[i] - STEP_T[i - 1])


def _table_at(tw: np.ndarray, t: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """(M, 3): the table tw (M, grid, 3) at t (M,), linearly between its points; with ``rows`` (M,),
    the tables tw[rows] (tw then holds any number of tables)."""
    i = np.clip(np.searchsorted(STEP_T, t, side="right"), 1, len(STEP_T) - 1)
    rows = np.arange(len(t)) if rows is None else rows
    f = ((t - STEP_T[i - 1]) / (STEP_T[i] - STEP_T[i - 1]))[:, None]
    return tw[rows, i - 1] * (1.0 - f) + tw[rows, i] * f


def half_plane_weight(profile, alpha: np.ndarray, d: np.ndarray, weight: str = "smoothstep",
                      table: _RadialTable | None = None) -> np.ndarray:
    """W_c(d) (M,3): the local term's weight ∫ w̄(r/α) Rd_c(r) dA over the part of the disk of
    radius alpha (M,) beyond a straight line at signed distance d (M,) from its centre.

    d ≥ 0: the half-plane that does not hold x (a segment of the disk, 0 at d ≥ α);
    d < 0: the part beyond a line on the other side of x, T(α) − W(|d|). A ring of radius
    r lies beyond the line over the share arccos(d/r)/π of its circumference, so
    W(d) = ∫_d^α w̄(r/α) Rd(r) 2 arccos(d/r) r dr, summed here over rings whose energy
    comes from the profile's exact cumulative table, each at its geometric mid-radius.
    """
    alpha = np.asarray(alpha, np.float64)
    d = np.asarray(d, np.float64)
    mass = _ring_mass(profile, alpha, weight, table or _RadialTable(profile))
    total = mass.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.abs(d) / np.where(alpha > 0, alpha, 1.0)
    beyond = np.einsum("mnc,mn->mc", mass, _share_beyond(t))
    return np.where((d < 0)[:, None], total - beyond, beyond)


def step_tables(profile, alpha: np.ndarray, weight: str = "smoothstep") -> np.ndarray:
    """(M, grid, 3): half_plane_weight of each disk at d = STEP_T · α, the table that
    step_edge_correction bisects (0 for a disk without weight).

    alpha (M,3), a radius per channel: channel c's weight of its own disk α_c at d = STEP_T · max(α),
    so that one chord over the widest disk serves every channel (0 beyond α_c)."""
    alpha = np.asarray(alpha, np.float64)
    if alpha.ndim == 2:
        return _step_tables_per_channel(profile, alpha, weight)
    table = _RadialTable(profile)
    out = _beyond_table(profile, np.where(alpha > 0, alpha, 1.0), weight, table)
    return np.where(((alpha > 0) & np.all(table.cdf(alpha) > 0, axis=1))[:, None, None], out, 0.0)


def _step_tables_per_channel(profile, alpha: np.ndarray, weight: str) -> np.ndarray:
    widest = alpha.max(axis=1)
    shared = np.all(alpha == widest[:, None], axis=1)
    out = np.zeros((len(alpha), len(STEP_T), 3))
    if shared.any():  # one radius for every channel (alpha_rule "scale", the wider edge disk): one table
        out[shared] = step_tables(profile, widest[shared], weight)
    rest = np.flatnonzero(~shared)
    if rest.size == 0:
        return out
    alpha, widest = alpha[rest], widest[rest]
    part = np.zeros((len(rest), len(STEP_T), 3))
    for c in range(3):
        own = step_tables(profile, alpha[:, c], weight)[:, :, c]  # at d = STEP_T · α_c
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(alpha[:, c] > 0, widest / np.where(alpha[:, c] > 0, alpha[:, c], 1.0), np.inf)
        t = STEP_T[None, :] * ratio[:, None]  # d = STEP_T · max(α) in units of α_c
        i = np.clip(np.searchsorted(STEP_T, t, side="right"), 1, len(STEP_T) - 1)
        rows = np.arange(len(alpha))[:, None]
        f = np.clip((t - STEP_T[i - 1]) / (STEP_T[i] - STEP_T[i - 1]), 0.0, 1.0)
        val = own[rows, i - 1] * (1.0 - f) + own[rows, i] * f
        part[:, :, c] = np.where(t <= 1.0, val, 0.0)
    out[rest] = part
    return out


#: light_at(points (K,3), normals (K,3), rows (K,)) -> (K,3): the stepping light at points under the
#: shading points ``rows`` (their eta, their scatter group)
RowLightFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: surface_at(points, normals, heights, rows) -> (points, normals, valid): as SurfaceFn, for the shading points rows
RowSurfaceFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                        tuple[np.ndarray, np.ndarray, np.ndarray]]


#: probe_at(points, normals, heights, rows) -> (E (K,3), valid (K,) bool): the stepping light at the surface
#: within heights of each tangent-disk point (along its normal), for the shading points rows
RowProbeFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def step_edge_correction(tables: np.ndarray, alpha: np.ndarray, points: np.ndarray, normals: np.ndarray,
                         light_at: RowLightFn, *, gradient: np.ndarray | None = None,
                         bisections: int = DEFAULT_STEP_BISECTIONS,
                         surface_at: RowSurfaceFn | None = None, probe_at: RowProbeFn | None = None,
                         ramps: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """ΔL (M,3) of a straight step of the light inside the disk, in closed form.

    tables (M, grid, 3) from ``step_tables`` (one call per profile; the
    points of several profiles go through one call here). light_at is the
    part of the light that can step (the rig's hard lights: one shadow ray,
    no sampling noise). It is read at x and at the two ends of the chord
    x ± α·u, u along the cloud's gradient (``gradient`` (M,3), the core's).
    Where an end differs from x, ``bisections`` rounds place the step
    between x and that end, each round lighting one point where it halves
    the weight of the disk still in doubt (so the error of ΔL halves each
    round). The disk beyond the step has that end's light, x's side keeps
    x's, and the difference is weighted by the closed form of
    ``half_plane_weight``:

        ΔL = Σ_ends (E_end − E(x)) · W(d_end)

    ramps=True also returns which points (M,) bool saw a ramp rather than a
    step: a bisection point whose light lies between x's and the end's by
    more than RAMP_TOLERANCE of the jump (a terminator's cosine falloff);
    the step model does not hold there.

    probe_at, when given, lights the chord's points instead of surface_at
    and light_at: E at the surface near each point and whether it found one
    (one ray per hard light from the light's side, tile.py).

    alpha (M,3), a radius per channel: the chord spans the widest disk (``tables`` from step_tables
    with the same alpha).

    No random numbers: the result depends on the shading point alone.
    """
    alpha = np.asarray(alpha, np.float64)
    if alpha.ndim == 2:
        alpha = alpha.max(axis=1)
    m = len(alpha)
    out = np.zeros((m, 3))
    ramp = np.zeros(m, bool)
    tables = np.asarray(tables, np.float64)
    sides = _bisect_sides(tables.sum(axis=2), alpha, points, normals, light_at, gradient, bisections, surface_at,
                          probe_at, ramps)
    if sides is None:
        return (out, ramp) if ramps else out
    idx, rows, sign, e0, e_end, wsum, lo, hi, between = sides
    w = _table_at(tables, _t_of_weight(wsum, 0.5 * (lo + hi)), idx[rows])
    corr = np.zeros((len(idx), 3))
    np.add.at(corr, rows, (e_end - e0[rows]) * w)
    out[idx] = corr
    out = np.where(np.isfinite(out), out, 0.0)
    if not ramps:
        return out
    ramp[idx[rows[between > RAMP_TOLERANCE]]] = True
    return out, ramp


#: step_kinds: no step in reach of the chord (both ends lit like x), a step, a ramp
STEP_NONE, STEP_STEP, STEP_RAMP = 0, 1, 2
#: step_kinds' bisections in t of each chord side (a terminator's ramp shows in the first)
DEFAULT_KIND_ROUNDS = 3


def step_kinds(alpha: np.ndarray, points: np.ndarray, normals: np.ndarray, light_at: RowLightFn, *,
               gradient: np.ndarray | None = None, rounds: int = DEFAULT_KIND_ROUNDS,
               surface_at: RowSurfaceFn | None = None, probe_at: RowProbeFn | None = None) -> np.ndarray:
    """Whether the hard lights step or ramp along the chord x ± α·u of each point (M,) int8, before any
    weight is computed: STEP_NONE (both ends lit like x), STEP_RAMP (a point of the chord lit between
    x's and an end's light by more than RAMP_TOLERANCE of the jump: a terminator's falloff, where the
    step model does not hold) or STEP_STEP (no ramp seen in ``rounds`` bisections in t of each side
    whose end differs from x).

    alpha (M,) or (M,3) (the chord spans the widest disk); the light and surface functions and
    ``gradient`` as step_edge_correction's. No tables: each round lights the middle of the part of the
    side still in doubt, and a ramp ends its point's rounds, so a terminator costs x, its two ends and
    about one round. No random numbers: the kind depends on the shading point alone.
    """
    alpha = np.asarray(alpha, np.float64)
    if alpha.ndim == 2:
        alpha = alpha.max(axis=1)
    kind = np.zeros(len(alpha), np.int8)
    idx = np.flatnonzero(alpha > 0)
    if idx.size == 0:
        return kind
    p, nrm, u = _chord_frames(points, normals, gradient, idx)
    e0 = np.asarray(light_at(p, nrm, idx), np.float64)
    light = _chord_light(alpha[idx], p, nrm, u, idx, e0, light_at, surface_at, probe_at)
    rows, sign, e_end, jump = _chord_ends(len(idx), e0, light)
    between = np.zeros(len(rows))
    lo, hi = np.zeros(len(rows)), np.ones(len(rows))  # t of x's light and of the end's, either side of the step
    going = np.arange(len(rows))
    for _ in range(max(0, int(rounds))):
        if going.size == 0:
            break
        r, mid = rows[going], 0.5 * (lo[going] + hi[going])
        e_mid = light(sign[going] * mid, r)
        to_x, to_end = np.abs(e_mid - e0[r]).sum(axis=1), np.abs(e_mid - e_end[going]).sum(axis=1)
        between[going] = np.maximum(between[going], np.minimum(to_x, to_end) / jump[going])
        near_x = to_x <= to_end
        lo[going] = np.where(near_x, mid, lo[going])
        hi[going] = np.where(near_x, hi[going], mid)
        ramp_point = np.zeros(len(idx), bool)
        ramp_point[rows[between > RAMP_TOLERANCE]] = True
        going = going[~ramp_point[rows[going]]]
    kind[idx[rows]] = STEP_STEP
    kind[idx[rows[between > RAMP_TOLERANCE]]] = STEP_RAMP
    return kind


def _chord_light(a: np.ndarray, p: np.ndarray, nrm: np.ndarray, u: np.ndarray, idx: np.ndarray, e0: np.ndarray,
                 light_at: RowLightFn, surface_at: RowSurfaceFn | None,
                 probe_at: RowProbeFn | None) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """light(t (K,), rows (K,)) -> (K,3): the light (light_at, or probe_at where given) at the surface points
    under x + t·α·u of the chords (the step model) or lines (the line model) of the points idx (rows index
    into them; a point off the surface is lit like x, e0)."""

    def light(t: np.ndarray, rows: np.ndarray) -> np.ndarray:
        if rows.size == 0:
            return np.zeros((0, 3))
        s = t * a[rows]
        xs = p[rows] + s[:, None] * u[rows]
        ns = nrm[rows]
        if probe_at is not None:
            e, valid = probe_at(xs, ns, np.maximum(np.abs(s), 1e-12), idx[rows])
            return np.where(valid[:, None], np.asarray(e, np.float64), e0[rows])
        valid = np.ones(len(rows), bool)
        if surface_at is not None:
            xs, ns, valid = surface_at(xs, ns, np.maximum(np.abs(s), 1e-12), idx[rows])
        e = np.asarray(light_at(xs, ns, idx[rows]), np.float64)
        return np.where(valid[:, None], e, e0[rows])

    return light


def _chord_ends(k: int, e0: np.ndarray, light: Callable[[np.ndarray, np.ndarray], np.ndarray]):
    """The chord sides (rows (L,) into the k points, sign (L,) ∓1) whose end's light (e_end (L,3)) differs
    from x's (e0 (k,3)), and that difference summed over channels (jump (L,))."""
    rows = np.concatenate([np.arange(k), np.arange(k)])
    sign = np.concatenate([np.full(k, -1.0), np.full(k, 1.0)])
    e_end = light(sign, rows)
    jump = np.abs(e_end - e0[rows]).sum(axis=1)
    scale = np.abs(e_end).sum(axis=1) + np.abs(e0[rows]).sum(axis=1)
    live = np.flatnonzero(jump > 1e-6 * scale)
    return rows[live], sign[live], e_end[live], jump[live]


def _bisect_sides(wsum_all: np.ndarray, alpha: np.ndarray, points: np.ndarray, normals: np.ndarray,
                  light_at: RowLightFn, gradient: np.ndarray | None, bisections: int,
                  surface_at: RowSurfaceFn | None, probe_at: RowProbeFn | None, ramps: bool):
    """The chord's ends and bisections of step_edge_correction: wsum_all (M, grid) the summed weight
    table of each point, alpha (M,). None where no point has a disk with weight, else (idx (K,) the
    points with one, rows (L,) and sign (L,) the chord sides whose end differs from x (rows into idx),
    e0 (K,3), e_end (L,3), wsum (L, grid), lo, hi (L,) the summed weight beyond the step either side
    of it, between (L,) the most a bisection point's light lay between x's and the end's, per jump)."""
    idx = np.flatnonzero((alpha > 0) & (wsum_all[:, 0] > 0))
    if idx.size == 0:
        return None
    a = alpha[idx]
    p, nrm, u = _chord_frames(points, normals, gradient, idx)
    e0 = np.asarray(light_at(p, nrm, idx), np.float64)
    light = _chord_light(a, p, nrm, u, idx, e0, light_at, surface_at, probe_at)
    k = len(idx)
    rows, sign, e_end, jump = _chord_ends(k, e0, light)
    wsum = wsum_all[idx[rows]]  # (L, grid): the summed W at t = STEP_T
    lo, hi = wsum[:, 0].copy(), np.zeros(len(rows))  # summed W beyond the step: x's light at lo, the end's at hi
    between = np.zeros(len(rows))  # the most any point's light lay between x's and the end's, per jump
    going = np.arange(len(rows))  # the chord sides still bisected
    for _ in range(max(0, int(bisections))):
        if going.size == 0:
            break
        r = rows[going]
        mid = 0.5 * (lo[going] + hi[going])
        e_mid = light(sign[going] * _t_of_weight(wsum[going], mid), r)
        to_x, to_end = np.abs(e_mid - e0[r]).sum(axis=1), np.abs(e_mid - e_end[going]).sum(axis=1)
        between[going] = np.maximum(between[going], np.minimum(to_x, to_end) / jump[going])
        near_x = to_x <= to_end
        lo[going] = np.where(near_x, mid, lo[going])
        hi[going] = np.where(near_x, hi[going], mid)
        if ramps:  # a point that showed a ramp takes the line model, not this step: no more rays for it
            ramp_point = np.zeros(k, bool)
            ramp_point[rows[between > RAMP_TOLERANCE]] = True
            going = going[~ramp_point[rows[going]]]
    return idx, rows, sign, e0, e_end, wsum, lo, hi, between


def cloud_offset_correction(profile, alpha: np.ndarray, residual: np.ndarray, e_x: np.ndarray,
                            weight: str = "smoothstep") -> np.ndarray:
    """ΔL (M,3) of the light inside the disk as the cloud sees it, at points the flags pass over.

    The core's ``residual_mean`` (M,) is the weighted mean of the cloud's
    summed irradiance inside the disk less the plane through E(x): where no
    step is in reach, what the light samples of E(x) missed, which the
    disk's many cloud points average out. The step model takes it as a
    constant offset of E over the disk, in E(x)'s colour, so
    ΔL_c = T_c(α) · mean · E_c(x) / Σ E(x): no rays. Meant for the points
    that edge_flags passes over (at a flagged point the residual is a
    step's), and only where some light is sampled (without one, E(x) is
    exact and the residual is a step's below the flags' threshold).
    """
    e_x = np.asarray(e_x, np.float64)
    total = e_x.sum(axis=1)
    alpha = np.asarray(alpha, np.float64)
    if alpha.ndim == 2:  # each channel's own disk
        share = np.stack([np.asarray(profile.local_term(alpha[:, c], weight=weight), np.float64)[:, c]
                          for c in range(3)], axis=1)
    else:
        share = np.asarray(profile.local_term(alpha, weight=weight), np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = share * (np.asarray(residual, np.float64) / np.where(total > 0, total, 1.0))[:, None] * e_x
    return np.where(np.isfinite(out) & (total > 0)[:, None], out, 0.0)


def step_lights(rig):
    """The rig's lights whose shadow is a step (a LightRig, possibly empty): distant lights
    narrower than its narrow cone and point lights, each lit with one shadow ray and no
    sampling noise. Area lights, domes and wide distant lights cast penumbrae wider than a
    ray's jitter; the step model takes their light inside the disk as the plane through E(x)."""
    from ..lighting.lights import LightRig

    def hard(light) -> bool:
        if light.kind == "distant":
            return light.angle_deg <= 0.0 or light.angle_deg < rig.narrow_cone_deg
        return light.kind == "sphere" and (light.treat_as_point or light.radius == 0.0)

    out = LightRig([light for light in rig.lights if hard(light)], rig.meters_per_unit)
    out.seed_quantum, out.narrow_cone_deg = rig.seed_quantum, rig.narrow_cone_deg
    return out
