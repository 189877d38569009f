"""The "mc" profile's table: Rd(r) over single-scattering albedo x r/mfp from our own random walk.

``make_table`` runs pointsss.random_walk at each node of ALPHAS (one seed for
all nodes: common random numbers keep neighbouring albedos' noise alike) and
turns the photon counts into ln Rd at fixed radii (RADII_LOG10, mean free
paths): below FIRST_RADIUS the photons are pooled under Rd = c / r (single
scattering's limit), the bins after it are taken as counted while they hold
at least RELIABLE_COUNT photons, and beyond that the tail C r^-p exp(-r/nu0)
(nu0 the exact diffusion length, pointsss.random_walk.diffusion_length) is
fitted to the last reliable bins. The values are then made non-increasing
in r (pool-adjacent-violators, weighted by the counts). The vendored file
(pointsss/data/) is written by tools/make_mc_profile_table.py and read by
``shapes_for``; the core interpolates it (pointsss/tabulated_profile.h).
"""

from __future__ import annotations

import functools
import json
import math
from importlib import resources
from typing import Any

import numpy as np

from pointsss import _core
from pointsss.errors import InputError
from pointsss.random_walk import DEFAULT_EDGES, WalkResult, diffusion_length, simulate

SCHEMA = "MonteCarloProfileTable.1"
#: single-scattering albedos tabulated: 1 - alpha falls geometrically towards 1, where the total reflectance
#: A(alpha) = 1 - H(1) sqrt(1 - alpha) (eta 1) changes fastest; the last gives A just above MAX_ALBEDO
ALPHAS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99, 0.995, 0.998,
          0.999, 0.9995, 0.9998, 0.9999, 0.99995, 0.99998, 0.99999, 0.999995, 0.999998, 0.999999,
          1.0 - 3e-7, 1.0 - 1e-7)
#: photons each node walks: enough that EXITS_PER_NODE of them leave (at least MIN_PHOTONS)
EXITS_PER_NODE = 400_000
MIN_PHOTONS = 400_000
DEFAULT_SEED = 20261215
#: the table's radii: the bin centres of DEFAULT_EDGES from 0.01 mean free paths
FIRST_RADIUS = 0.01
RELIABLE_COUNT = 200
TAIL_FIT_BINS = 8
ANGLE_BINS = 10
#: tables vendored with the package, by eta
VENDORED = {1.0: "mc_profile_eta1.json"}


def _bins_from(edges: np.ndarray, r0: float) -> int:
    """The first bin whose lower edge is r0."""
    i = int(np.argmin(np.abs(edges - r0)))
    if not math.isclose(edges[i], r0, rel_tol=1e-9):
        raise InputError(f"the radial edges must contain {r0}")
    return i


def _pava(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The non-increasing sequence nearest y in weighted least squares (pool-adjacent-violators)."""
    vals: list[float] = []
    wts: list[float] = []
    lens: list[int] = []
    for yi, wi in zip(y.tolist(), w.tolist()):
        vals.append(yi)
        wts.append(wi)
        lens.append(1)
        while len(vals) > 1 and vals[-2] < vals[-1]:
            v, ww, n = vals.pop(), wts.pop(), lens.pop()
            vals[-1] = (vals[-1] * wts[-1] + v * ww) / (wts[-1] + ww)
            wts[-1] += ww
            lens[-1] += n
    return np.repeat(vals, lens)


def node_from_walk(w: WalkResult) -> dict[str, Any]:
    """One node's row of the table from its photon counts (see the module)."""
    edges = w.edges
    i0 = _bins_from(edges, FIRST_RADIUS)
    counts = (w.single + w.multiple).astype(np.float64)
    rd = w.rd
    centres = np.sqrt(edges[i0:-1] * edges[i0 + 1:])
    radii = np.concatenate([[FIRST_RADIUS], centres])
    # pooled below the first radius: Int_0^r0 c / r 2 pi r dr = 2 pi c r0 photons per photon
    inner = counts[:i0].sum()
    c = inner / (w.photons * 2.0 * math.pi * FIRST_RADIUS)
    val = np.concatenate([[c / FIRST_RADIUS], rd[i0:]])
    cnt = np.concatenate([[inner], counts[i0:]])
    # the last reliable bin: past the profile's peak of counts, the first one under RELIABLE_COUNT ends them
    peak = int(np.argmax(cnt))
    low = np.flatnonzero(cnt[peak:] < RELIABLE_COUNT)
    last = peak + (int(low[0]) - 1 if low.size else cnt.size - 1 - peak)
    nu0 = diffusion_length(w.albedo)
    fit = slice(max(1, last - TAIL_FIT_BINS + 1), last + 1)
    x, y, wt = np.log(radii[fit]), np.log(val[fit]) + radii[fit] / nu0, cnt[fit]
    A = np.stack([np.ones_like(x), -x], axis=1) * np.sqrt(wt)[:, None]
    ln_c, p = np.linalg.lstsq(A, y * np.sqrt(wt), rcond=None)[0]
    p = float(np.clip(p, 0.0, 4.0))
    ln_c = float(np.sum(wt * (y + p * x)) / np.sum(wt))  # the amplitude again, with p clamped
    log_rd = np.log(np.where(cnt > 0, val, 1.0))
    tail = np.arange(radii.size) > last
    log_rd[tail] = ln_c - p * np.log(radii[tail]) - radii[tail] / nu0
    weights = np.where(tail, cnt[last], np.maximum(cnt, 1.0))
    log_rd[: last + 1] = _pava(log_rd[: last + 1], weights[: last + 1])
    log_rd = np.minimum.accumulate(log_rd)
    return {"alpha": w.albedo, "photons": w.photons, "total": w.total, "total_stderr": w.total_stderr,
            "total_single": w.total_single, "total_multiple": w.total_multiple, "lost": w.lost,
            "collisions": w.collisions, "nu0": nu0, "tail_p": p, "tail_from_mfp": float(radii[last]),
            "exit_cosine_pdf": [round(float(v), 5) for v in w.exit_cosine_pdf],
            "log_rd": [round(float(v), 7) for v in log_rd], "log_r": np.log(radii).tolist()}


def photons_for(alpha: float, seed: int, eta: float, threads: int) -> int:
    """Photons for EXITS_PER_NODE exits, from a pilot walk's total."""
    pilot = simulate(alpha, 20_000, seed, edges=np.array([0.0, 1.0]), eta=eta, threads=threads)
    return max(MIN_PHOTONS, int(math.ceil(EXITS_PER_NODE / max(pilot.total, 1e-3))))


def make_table(eta: float = 1.0, seed: int = DEFAULT_SEED, alphas: tuple[float, ...] = ALPHAS, threads: int = 0,
               photons: int | None = None, log=None) -> dict[str, Any]:
    """The table's record (see the module): per node its counts' summary and ln Rd at the radii."""
    nodes = []
    for a in alphas:
        n = photons if photons is not None else photons_for(a, seed, eta, threads)
        w = simulate(a, n, seed, edges=DEFAULT_EDGES, eta=eta, angle_bins=ANGLE_BINS, threads=threads)
        nodes.append(node_from_walk(w))
        if log:
            log(f"alpha {a}: {n} photons, total {w.total:.6f} +- {w.total_stderr:.1e}, "
                f"{w.collisions / n:.1f} collisions a photon")
    log_r = nodes[0]["log_r"]
    for nd in nodes:
        del nd["log_r"]
    return {"schema": SCHEMA, "eta": float(eta), "g": 0.0, "seed": int(seed), "radii_log_mfp": log_r,
            "exits_per_node": EXITS_PER_NODE, "nodes": nodes}


def _checked_record(d: Any, where: str) -> dict[str, Any]:
    if not isinstance(d, dict) or d.get("schema") != SCHEMA:
        raise InputError(f"{where}: not a {SCHEMA} record")
    return d


@functools.lru_cache(maxsize=4)
def table_record(eta: float) -> dict[str, Any]:
    """The vendored table for eta."""
    e = float(eta)
    if e not in VENDORED:
        raise InputError(f"the mc profile is tabulated for eta {sorted(VENDORED)} only, got eta {e}: set the "
                         "material's pointsss:eta to one of those, or choose the dipole or burley profile")
    text = resources.files("pointsss").joinpath("data", VENDORED[e]).read_text()
    return _checked_record(json.loads(text), VENDORED[e])


def node_arrays(record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(alpha, total, log_rd) of a record: (n,), (n,), (n, radii)."""
    nodes = record["nodes"]
    return (np.array([nd["alpha"] for nd in nodes]), np.array([nd["total"] for nd in nodes]),
            np.array([nd["log_rd"] for nd in nodes]))


@functools.lru_cache(maxsize=4)
def shapes_for(eta: float) -> Any:
    """The core's TabulatedShapes of the vendored table for eta (built once)."""
    rec = table_record(eta)
    _alpha, total, log_rd = node_arrays(rec)
    return _core.TabulatedShapes.make(total.tolist(), list(rec["radii_log_mfp"]), log_rd.reshape(-1).tolist())


def total_from_alpha(alpha: np.ndarray, eta: float) -> np.ndarray:
    """The table's total diffuse reflectance for single-scattering albedos: linear in sqrt(1 - alpha) between
    nodes (exact in form at eta 1, where A = 1 - H(1) sqrt(1 - alpha) and H(1) varies slowly), 1 at alpha 1,
    proportional to alpha below the first node."""
    a_nodes, total, _ = node_arrays(table_record(eta))
    x = np.sqrt(1.0 - np.asarray(alpha, np.float64))
    xs = np.concatenate([[0.0], np.sqrt(1.0 - a_nodes)[::-1]])
    ys = np.concatenate([[1.0], total[::-1]])
    out = np.interp(x, xs, ys)
    below = np.asarray(alpha) < a_nodes[0]
    return np.where(below, total[0] * np.asarray(alpha) / a_nodes[0], out)


__all__ = ["ALPHAS", "DEFAULT_SEED", "SCHEMA", "VENDORED", "make_table", "node_from_walk", "shapes_for",
           "table_record", "total_from_alpha"]
