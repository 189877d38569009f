"""Textured emission: piecewise-constant 2D distributions, lat-long dome maps, rect textures.

Arrays in, arrays out: reading the image files is lighting/textures.py's job.

A texture is piecewise constant over its texels (nearest-texel lookup): the
sampling distribution is then exactly proportional to the emission it
samples, and a brute-force reference of "the same map" is a sum over texels.

Lat-long maps follow the OpenEXR convention that UsdLux names for DomeLight
(top pole along the light's +Y): pixel column s in [0, 1) across the width
has longitude π − 2πs, row t in [0, 1) down the height has latitude
π/2 − πt, and the local direction is
(sin lon · cos lat, sin lat, cos lon · cos lat), so the image centre looks
along +Z and a quarter of the way across along +X. Within a texel the
sampler is uniform in solid angle (uniform in longitude and in sin lat), so
each texel weighs its luminance times its exact solid angle
(2π/W)·(sin lat0 − sin lat1), the exact form of the usual sin θ weight, and
the pdf in solid angle is the texel's probability over its solid angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Rec. 709 luminance weights: the importance of a texel of linear RGB.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


class Distribution2D:
    """A piecewise-constant distribution over the cells of an (H, W) grid of weights >= 0.

    Marginal CDF over rows, conditional CDFs over the columns of each row
    (pbrt's PiecewiseConstant2D, on a discrete grid). ``sample`` maps points
    of [0,1)² to cells and to a position within the cell that keeps the
    points' stratification.
    """

    def __init__(self, weights: np.ndarray):
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 2 or w.size == 0:
            raise ValueError(f"weights must be a non-empty 2D array, got shape {w.shape}")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError("weights must be finite and >= 0")
        self.shape = w.shape
        h, width = w.shape
        row = w.sum(axis=1)
        self.total = float(row.sum())
        if self.total <= 0:
            raise ValueError("weights are all zero: nothing to sample")
        self.prob = w / self.total  # (H,W) probability of each cell
        self.marginal_cdf = np.concatenate([[0.0], np.cumsum(row / self.total)])
        self.marginal_cdf[-1] = 1.0
        # each row's conditional CDF offset by its row index: one increasing array for a vectorised search
        safe = np.where(row > 0, row, 1.0)
        cond = np.where(row[:, None] > 0, w / safe[:, None], 1.0 / width)
        cdf = np.concatenate([np.zeros((h, 1)), np.cumsum(cond, axis=1)], axis=1)
        cdf[:, -1] = 1.0
        # row r's CDF shifted to [r, r+1]: one increasing array, so one searchsorted finds every column
        self._flat_cdf = (cdf + np.arange(h)[:, None]).ravel()
        del cdf

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Cells for points u (...,2) in [0,1)²: (row, col, fraction within the cell in v, in u)."""
        h, w = self.shape
        u0 = np.asarray(u[..., 0], dtype=np.float64)
        u1 = np.asarray(u[..., 1], dtype=np.float64)
        row = np.clip(np.searchsorted(self.marginal_cdf, u0, side="right") - 1, 0, h - 1)
        lo, hi = self.marginal_cdf[row], self.marginal_cdf[row + 1]
        fv = np.clip(np.divide(u0 - lo, hi - lo, out=np.full(u0.shape, 0.5), where=hi > lo), 0.0, 1.0 - 1e-12)
        flat = np.searchsorted(self._flat_cdf, row + u1, side="right") - 1
        col = np.clip(flat - row * (w + 1), 0, w - 1)
        at = row * (w + 1) + col
        lo_c, hi_c = self._flat_cdf[at] - row, self._flat_cdf[at + 1] - row
        fu = np.clip(np.divide(u1 - lo_c, hi_c - lo_c, out=np.full(u1.shape, 0.5), where=hi_c > lo_c),
                     0.0, 1.0 - 1e-12)
        return row, col, fv, fu


@dataclass
class LatLongMap:
    """A lat-long environment map of linear RGB radiance (H, W, 3), with its sampler.

    ``rotation`` (3,3): local-to-world, orthonormal, row-vector convention
    (d_world = d_local @ rotation).
    """

    rgb: np.ndarray
    rotation: np.ndarray

    def __post_init__(self) -> None:
        self.rgb = np.ascontiguousarray(self.rgb, dtype=np.float32)
        h, w = self.rgb.shape[:2]
        self.height, self.width = h, w
        lat_edges = math.pi / 2 - math.pi * np.arange(h + 1) / h
        self.sin_edges = np.sin(lat_edges)  # decreasing from 1 to -1
        self.row_solid_angle = (2.0 * math.pi / w) * (self.sin_edges[:-1] - self.sin_edges[1:])  # (H,)
        lum = np.clip(self.rgb.astype(np.float64) @ LUMINANCE, 0.0, None)
        weights = lum * self.row_solid_angle[:, None]
        self.power = float(weights.sum())  # ∫ luminance dω
        self.dist = Distribution2D(weights) if self.power > 0 else None
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)

    # -- directions <-> texels --------------------------------------------------------------

    def local_dirs(self, row: np.ndarray, col: np.ndarray, fv: np.ndarray, fu: np.ndarray) -> np.ndarray:
        """Directions (local) uniform in solid angle within texels (row, col) at fractions (fv, fu)."""
        y = self.sin_edges[row] + fv * (self.sin_edges[row + 1] - self.sin_edges[row])
        lon = math.pi - 2.0 * math.pi * (col + fu) / self.width
        c = np.sqrt(np.clip(1.0 - y * y, 0.0, 1.0))
        return np.stack([np.sin(lon) * c, y, np.cos(lon) * c], axis=-1)

    def texels(self, d_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The texel (row, col) that world directions d (...,3) (unit) look up."""
        d = d_world @ self.rotation.T  # the inverse of an orthonormal map
        y = np.clip(d[..., 1], -1.0, 1.0)
        lon = np.arctan2(d[..., 0], d[..., 2])
        s = (math.pi - lon) / (2.0 * math.pi)
        col = np.clip(np.floor(s * self.width).astype(np.int64), 0, self.width - 1)
        t = (math.pi / 2 - np.arcsin(y)) / math.pi
        row = np.clip(np.floor(t * self.height).astype(np.int64), 0, self.height - 1)
        return row, col

    def radiance(self, d_world: np.ndarray) -> np.ndarray:
        """Radiance (...,3) seen along world directions d (...,3)."""
        row, col = self.texels(d_world)
        return self.rgb[row, col].astype(np.float64)

    def pdf(self, d_world: np.ndarray) -> np.ndarray:
        """The sampler's density in solid angle along world directions d (...,3)."""
        if self.dist is None:
            return np.zeros(d_world.shape[:-1])
        row, col = self.texels(d_world)
        return self.dist.prob[row, col] / self.row_solid_angle[row]

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World directions for points u (...,2): (dirs, pdf in solid angle, radiance (...,3))."""
        if self.dist is None:
            raise ValueError("the map is black: nothing to sample")
        row, col, fv, fu = self.dist.sample(u)
        d = self.local_dirs(row, col, fv, fu) @ self.rotation
        pdf = self.dist.prob[row, col] / self.row_solid_angle[row]
        return d, pdf, self.rgb[row, col].astype(np.float64)


@dataclass
class RectTexture:
    """Linear RGB (H, W, 3) over a RectLight, with a sampler by texel luminance.

    UsdLux: in the light's default position the texture's min coordinates sit
    at (+X, +Y) and its max at (−X, −Y); pointsss reads that in image pixel
    order, so pixel (0, 0) (top left) is at (+X, +Y) and the image reads
    upright and unmirrored seen from the lit side (−Z).
    """

    rgb: np.ndarray

    def __post_init__(self) -> None:
        self.rgb = np.ascontiguousarray(self.rgb, dtype=np.float32)
        self.height, self.width = self.rgb.shape[:2]
        lum = np.clip(self.rgb.astype(np.float64) @ LUMINANCE, 0.0, None)
        self.mean = self.rgb.astype(np.float64).reshape(-1, 3).mean(axis=0)  # the average emission scale
        self.dist = Distribution2D(lum) if lum.sum() > 0 else None

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points on the rectangle for u (...,2): (a, b) in [-1,1]² along (X, Y) half-extents, the pdf
        per unit of [-1,1]² area (so 1/4 for uniform), and the texel colour (...,3)."""
        if self.dist is None:
            raise ValueError("the texture is black: nothing to sample")
        row, col, fv, fu = self.dist.sample(u)
        a = 1.0 - 2.0 * (col + fu) / self.width
        b = 1.0 - 2.0 * (row + fv) / self.height
        pdf = self.dist.prob[row, col] * (self.width * self.height / 4.0)
        return a, b, pdf, self.rgb[row, col].astype(np.float64)
