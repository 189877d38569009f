"""The hierarchical point-cloud integrator (DESIGN §1, eqs. 1 and 2).

``Integrator(cloud, profile).exitance(points, normals, irradiance)`` gives the
radiant exitance M(x) (no Fresnel, same units as the irradiance) at shading
points: with ``disk=True`` the disk-corrected split of eq. (2), with
``disk=False`` the plain tree sum of eq. (1). ``brute_force_exitance`` is the
exact sum, without tree or disk.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pointsss import _core, limits
from pointsss.cloud.pointcloud import PointCloud, checked_array, checked_groups, core_threads
from pointsss.errors import InputError
from pointsss.profiles import WEIGHTS, Profile

#: alpha = DEFAULT_DISK_SCALE x the distance to the k-th neighbour (docs/defaults.md)
DEFAULT_DISK_SCALE = 3.0
#: the tree's error criterion (docs/defaults.md, "Tree error criterion"): "solid_angle" (a node stands for its
#: points when area / (distance to its box)^2 is below max_solid_angle) or "error" (when that holds and the bound
#: on its error, from Rd over its distance range, is at most a share of the exitance's estimate that follows
#: the density)
CRITERIA = {"solid_angle": 0, "error": 1}
DEFAULT_CRITERION = "error"
#: both criteria: a node stands for its points only when area / (distance to its box)^2 is below this, sr
DEFAULT_MAX_SOLID_ANGLE = 0.3
#: "error": the target: each accepted node's error bound is at most DEFAULT_MAX_ERROR x min(1, density scale / the
#: channel's profile radius) x the larger of E(x) x total reflectance and the sum so far (docs/defaults.md)
DEFAULT_MAX_ERROR = 0.25
#: neighbours that set alpha
DEFAULT_K = 10
#: how alpha follows the local density: "distance" (the k-th neighbour's, as Langlands & Mertens)
#: or "area" (the radius of a disk holding the k neighbours' total area); docs/defaults.md
ALPHA_MODES = {"distance": 0, "area": 1}
DEFAULT_ALPHA = "distance"
#: how each channel's disk radius follows that scale (docs/defaults.md, "Per-channel disk radius"):
#: "channel" (each channel its own, from the scale and the channel's mean free path) or "scale"
#: (one radius, disk_scale x the scale, for every channel)
ALPHA_RULES = {"scale": 0, "channel": 1}
DEFAULT_ALPHA_RULE = "channel"
#: "channel": each channel's candidate radii are disk_scale x CANDIDATE_TOP / 2^j x the scale, j < candidates
#: (4: 4, 2, 1 and 0.5 x disk_scale; 3 never goes below disk_scale, for a caller that corrects the local
#: term at lighting edges itself, as the evaluator does)
CANDIDATE_TOP = 4.0
DEFAULT_CANDIDATES = 4
#: "channel": the local term's curvature correction (docs/defaults.md, "Per-channel disk radius"): each channel's
#: constant-E local term gets the error that a fit E - E(x) ~ g.t + c r^2 of the cloud inside its disk predicts,
#: and each candidate radius is judged by the error that correction leaves
DEFAULT_CURVATURE = True
#: "channel": the point sum's estimated relative error at alpha = disk_scale x the scale (docs/defaults.md)
NOISE_CONSTANT = 0.004
# neighbours per shading point: a larger k is refused before the core allocates k per point
MAX_K = 1024
#: packets (docs/defaults.md, "Packets"): the shading points of one group inside one cell of space (a cube
#: whose diagonal is at most PACKET_EXTENT x their largest disk radius, in the box of the cloud's points there)
#: traverse the tree's upper part once and take the nodes that every point of the cell may take as a
#: second-order expansion about its centre. A cell's far field follows from the cell and the cloud alone: a
#: point's result does not depend on the others in the call, nor on their order, and a tiled frame is the one-tile
#: frame bit for bit.
DEFAULT_PACKETS = True
PACKET_EXTENT = 3.0


class Integrator:
    """Evaluates M(x) over a PointCloud with a profile.

    disk: disk-corrected (eq. 2) or plain (eq. 1). k, disk_scale: the disk
    radius alpha = disk_scale x distance to the k-th nearest cloud point of the
    shading point's group. criterion: the tree's error criterion, "solid_angle"
    (a node stands for its points when area / distance to its box^2 <
    max_solid_angle, steradians) or "error" (when that holds and, per
    channel, (Rd(nearest) - Rd(farthest) over its box) x its power is at most
    max_error x min(1, the density scale / the channel's profile radius) x
    the larger of E(x) x the total reflectance and the sum so far). Left as
    None, it is "solid_angle" where max_solid_angle is given and for the
    plain method (disk=False: no density scale for the target), else "error".
    max_error / max_solid_angle of 0 open every node.
    weight: "smoothstep" or "smootherstep". alpha: "distance" (the k-th
    neighbour's distance, as published) or "area" (sqrt(sum of the k
    neighbours' areas / pi), which does not pass through a sample and so does
    not bias the global sum). alpha_rule: "channel" (each channel takes, of
    ``candidates`` radii around disk_scale x that scale, the one whose
    estimated error is least: the local term's, from the cloud's irradiance
    inside the disk, against the point sum's; docs/defaults.md) or "scale"
    (one radius, disk_scale x the scale, for every channel). curvature
    ("channel" only): the local term takes the irradiance's curvature inside
    the disk into account, c x the disk's second moment of (1 - w) Rd, c from
    the least-squares fit E - E(x) ~ g.t + c r^2 of the cloud inside it (on a
    sphere under a distant light, exact); the choice of radius then weighs
    the error that is left. False: the constant-E local term of eq. (2). packets:
    shading points in one cell of space share the tree's far field
    (DEFAULT_PACKETS; per-point profiles never do). threads: 0 = all cores.
    Results do not depend on the thread count, nor on the other points of
    the call.
    """

    def __init__(self, cloud: PointCloud, profile: Profile, disk: bool = True, k: int = DEFAULT_K,
                 disk_scale: float = DEFAULT_DISK_SCALE, max_solid_angle: float | None = None,
                 weight: str = "smoothstep", threads: int = 0, alpha: str = DEFAULT_ALPHA,
                 alpha_rule: str = DEFAULT_ALPHA_RULE, candidates: int = DEFAULT_CANDIDATES,
                 criterion: str | None = None, max_error: float | None = None,
                 curvature: bool = DEFAULT_CURVATURE, packets: bool = DEFAULT_PACKETS) -> None:
        if not isinstance(cloud, PointCloud):
            raise InputError(f"cloud must be a pointsss.PointCloud, got {type(cloud).__name__}")
        if not isinstance(profile, Profile):
            raise InputError(f"profile must be a pointsss Dipole, Burley or MonteCarlo, got {type(profile).__name__}")
        if weight not in ("smoothstep", "smootherstep"):
            raise InputError(f"weight must be 'smoothstep' or 'smootherstep', got {weight!r}")
        if alpha not in ALPHA_MODES:
            raise InputError(f"alpha must be one of {sorted(ALPHA_MODES)}, got {alpha!r}")
        if alpha_rule not in ALPHA_RULES:
            raise InputError(f"alpha_rule must be one of {sorted(ALPHA_RULES)}, got {alpha_rule!r}")
        if isinstance(candidates, bool) or not isinstance(candidates, (int, np.integer)) or \
                not 1 <= int(candidates) <= _core.MAX_CANDIDATES:
            raise InputError(f"candidates must be an integer from 1 to {_core.MAX_CANDIDATES}, got {candidates!r}")
        if not isinstance(curvature, (bool, np.bool_)):
            raise InputError(f"curvature must be True or False, got {curvature!r}")
        if not isinstance(packets, (bool, np.bool_)):
            raise InputError(f"packets must be True or False, got {packets!r}")
        kk = int(k)
        if not 1 <= kk <= MAX_K:
            raise InputError(f"k must be between 1 and {MAX_K}, got {kk}")
        ds = float(disk_scale)
        if not (np.isfinite(ds) and ds > 0):
            raise InputError(f"disk_scale must be > 0, got {disk_scale}")
        crit = tree_criterion(criterion, max_solid_angle, max_error, bool(disk))
        eps = _nonnegative("max_solid_angle", DEFAULT_MAX_SOLID_ANGLE if max_solid_angle is None else max_solid_angle,
                           " steradians")
        tol = float(limits.check("max_error", DEFAULT_MAX_ERROR if max_error is None else max_error))
        self.cloud = cloud
        self.profile = profile
        self.disk = bool(disk)
        self.k = kk
        self.disk_scale = ds
        self.criterion = crit
        self.max_solid_angle = eps
        self.max_error = tol
        self.weight = weight
        self.alpha = alpha
        self.alpha_rule = alpha_rule
        self.threads = core_threads(threads)
        s = _core.IntegratorSettings()
        s.disk = self.disk
        s.k = kk
        s.disk_scale = ds
        s.criterion = CRITERIA[crit]
        s.max_solid_angle = eps
        s.max_error = tol
        s.weight = WEIGHTS[weight]
        s.alpha_mode = ALPHA_MODES[alpha]
        s.alpha_rule = ALPHA_RULES[alpha_rule]
        s.candidates = int(candidates)
        s.candidate_top = CANDIDATE_TOP
        s.noise_constant = NOISE_CONSTANT
        self.candidates = int(candidates)
        # the correction needs the candidates' sums, which the channel rule gathers
        self.curvature = bool(curvature) and alpha_rule == "channel" and self.disk
        s.curvature = 2 if self.curvature else 0
        self.packets = bool(packets)
        s.packets = self.packets
        s.packet_extent = PACKET_EXTENT
        s.threads = self.threads
        self._settings = s

    def settings(self) -> dict[str, Any]:
        """The settings, for stats records."""
        return {"disk": self.disk, "k": self.k, "disk_scale": self.disk_scale,
                "criterion": self.criterion, "max_solid_angle": self.max_solid_angle,
                "max_error": self.max_error, "weight": self.weight, "alpha": self.alpha,
                "alpha_rule": self.alpha_rule, "candidates": self.candidates,
                "curvature": self.curvature, "packets": self.packets}

    def exitance_terms(self, points: Any, normals: Any, irradiance: Any, groups: Any = None, *,
                       timing: bool = False, albedo: Any = None, mfp: Any = None) -> dict[str, np.ndarray]:
        """M(x) and its parts at shading points.

        points (M,3) world; normals (M,3), the tangent plane in which the
        per-channel rule fits the irradiance's gradient (not used by the sum);
        irradiance (M,3) >= 0, E(x) at the shading points; groups (M,) or None.
        Returns exitance, local, global (M,3) float64; alpha (M,3) float64,
        each channel's disk radius in scene units (0 for the plain method);
        scale (M,) float64, the density's scale those radii follow (the k-th
        neighbour's distance, or the neighbours' area radius; 0 for the plain
        method); nodes (M,) int64 visited (with packets, by the point's own
        traversal, not its cell's shared one); missing (M,) int64 absent chunks that the traversal needed; spread (M,)
        float64 in [0, 1], how far the cloud's irradiance inside the disk strays
        from E(x) (max of |sum E_i - sum E(x)| / max of the two; 0 for the plain
        method), which flags disks whose constant-E local term is off;
        residual (M,) float64, the RMS (weighted by 1 - w(r/alpha), the local
        term's share) of the cloud's summed irradiance inside the disk about
        the least-squares plane through the sum of E(x): a gradient integrates
        to zero over the disk, so only this part can change the local term
        (absolute, in irradiance units; 0 for the plain method); gradient
        (M,3) float64, that plane's gradient (world axes, per scene unit);
        residual_mean (M,) float64, the same weighted mean (not RMS) of the
        residual, the part of it that does not cancel over the disk. With
        ``timing``, also knn_s and query_s (M,) float64: seconds spent in the
        k-NN search and in all, each shading point's even share of its block's
        (the core times blocks of 64 points, not each point: sums over points
        are the time spent; for stats, they vary run to run, unlike everything
        else here).

        albedo, mfp: (M,3) per shading point (textured materials), both or
        neither: each point's Rd and local term then take its own albedo and
        mean free path (scene units), read from the 2D table of the profile's
        kind and eta (pointsss.profile_table); the profile's own values are
        not used. Without them the result is the constant profile's, as before.
        """
        pts = checked_array(points, "points", np.float64, 3)
        m = pts.shape[0]
        nrm = _unit_normals(checked_array(normals, "normals", np.float32, 3, rows=m))
        irr = checked_array(irradiance, "irradiance", np.float32, 3, rows=m, nonnegative=True)
        grp = checked_groups(groups, m)
        out = {
            "exitance": np.empty((m, 3), np.float64),
            "local": np.empty((m, 3), np.float64),
            "global": np.empty((m, 3), np.float64),
            "alpha": np.empty((m, 3), np.float64),
            "scale": np.empty(m, np.float64),
            "nodes": np.empty(m, np.int64),
            "missing": np.empty(m, np.int64),
            "spread": np.empty(m, np.float64),
            "residual": np.empty(m, np.float64),
            "gradient": np.empty((m, 3), np.float64),
            "residual_mean": np.empty(m, np.float64),
            "knn_s": np.empty(m, np.float64),
            "query_s": np.empty(m, np.float64),
        }
        params = _point_params(albedo, mfp, m)
        if params is None:
            _core.integrate(self.cloud._tree, self.profile._core_profile, self._settings, pts, irr, grp,
                            out["exitance"], out["local"], out["global"], out["alpha"], out["nodes"], out["missing"],
                            out["spread"], out["knn_s"], out["query_s"], out["residual"], out["gradient"],
                            out["residual_mean"], out["scale"], nrm)
        else:
            from pointsss.profile_table import table_of_profile

            _core.integrate_varying(self.cloud._tree, table_of_profile(self.profile)._core_table, self._settings,
                                    pts, irr, grp, params[0], params[1], out["exitance"], out["local"],
                                    out["global"], out["alpha"], out["nodes"], out["missing"], out["spread"],
                                    out["knn_s"], out["query_s"], out["residual"], out["gradient"],
                                    out["residual_mean"], out["scale"], nrm)
        if not timing:
            del out["knn_s"], out["query_s"]
        return out

    def exitance(self, points: Any, normals: Any, irradiance: Any, groups: Any = None) -> np.ndarray:
        """M(x) at shading points, (M,3) float64 (see exitance_terms)."""
        return self.exitance_terms(points, normals, irradiance, groups)["exitance"]


def tree_criterion(criterion: str | None, max_solid_angle: Any, max_error: Any, disk: bool = True) -> str:
    """The tree criterion's name: the one given, else "solid_angle" where only max_solid_angle is
    given or for the plain method (it finds no density scale for the error target to follow), else
    DEFAULT_CRITERION. max_error with criterion="solid_angle" is refused (the solid angle also guards
    the "error" criterion, so max_solid_angle goes with both)."""
    if criterion is None:
        plain_default = not disk and max_error is None
        criterion = "solid_angle" if (max_solid_angle is not None and max_error is None) or plain_default \
            else DEFAULT_CRITERION
    if criterion not in CRITERIA:
        raise InputError(f"criterion must be one of {sorted(CRITERIA)}, got {criterion!r}")
    if criterion == "solid_angle" and max_error is not None:
        raise InputError("max_error is the 'error' criterion's target: it has no use with criterion='solid_angle'")
    return criterion


def _nonnegative(name: str, value: Any, unit: str) -> float:
    """value as a finite float >= 0, or an InputError naming it."""
    if isinstance(value, bool):
        raise InputError(f"{name} must be a number >= 0{unit}, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number >= 0{unit}, got {value!r}") from None
    if not (np.isfinite(v) and v >= 0):
        raise InputError(f"{name} must be >= 0{unit}, got {value}")
    return v


def _unit_normals(normals: np.ndarray) -> np.ndarray:
    """The normals at unit length, C-contiguous float32 (a zero normal stays zero)."""
    n = np.asarray(normals, np.float64)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.ascontiguousarray(np.where(length > 0, n / np.where(length > 0, length, 1.0), 0.0), np.float32)


def _point_params(albedo: Any, mfp: Any, m: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Checked (M,3) float64 albedo and mfp, or None for the constant profile."""
    if albedo is None and mfp is None:
        return None
    if albedo is None or mfp is None:
        raise InputError("per-point albedo and mfp go together: give both or neither")
    from pointsss.profile_table import checked_params

    return checked_params(albedo, "albedo", m, upper=1.0), checked_params(mfp, "mfp", m)


def brute_force_exitance(cloud: PointCloud, profile: Profile, points: Any, groups: Any = None, *,
                         threads: int = 0, irradiance: Any = None, albedo: Any = None,
                         mfp: Any = None) -> np.ndarray:
    """The exact sum of Rd(|x - p_i|) E_i A_i over every cloud point of the
    query's group, O(M N). Inside a sample's own disk (|x - p_i|^2 < A_i/pi)
    Rd is averaged over that disk, so coincident points stay finite. A channel
    without transport (``profile.local``) gives total x E(x) from
    ``irradiance`` (M,3), or 0 when it is not given. ``albedo`` and ``mfp``
    (M,3): each query's own profile, as in Integrator.exitance_terms."""
    if not isinstance(cloud, PointCloud):
        raise InputError(f"cloud must be a pointsss.PointCloud, got {type(cloud).__name__}")
    if not isinstance(profile, Profile):
        raise InputError(f"profile must be a pointsss Dipole, Burley or MonteCarlo, got {type(profile).__name__}")
    pts = checked_array(points, "points", np.float64, 3)
    grp = checked_groups(groups, pts.shape[0])
    irr = None if irradiance is None else checked_array(irradiance, "irradiance", np.float32, 3, rows=pts.shape[0],
                                                   nonnegative=True)
    out = np.empty((pts.shape[0], 3), np.float64)
    params = _point_params(albedo, mfp, pts.shape[0])
    if params is None:
        _core.brute_force(cloud._tree, profile._core_profile, pts, grp, out, core_threads(threads), irr)
    else:
        from pointsss.profile_table import table_of_profile

        _core.brute_force_varying(cloud._tree, table_of_profile(profile)._core_table, pts, grp, params[0],
                                  params[1], out, core_threads(threads), irr)
    return out


__all__ = ["ALPHA_RULES", "CANDIDATE_TOP", "CRITERIA", "DEFAULT_CRITERION", "DEFAULT_MAX_ERROR", "DEFAULT_ALPHA_RULE", "DEFAULT_CANDIDATES", "DEFAULT_CURVATURE", "DEFAULT_PACKETS", "NOISE_CONSTANT", "DEFAULT_DISK_SCALE", "DEFAULT_K", "DEFAULT_MAX_SOLID_ANGLE", "Integrator", "brute_force_exitance"]
