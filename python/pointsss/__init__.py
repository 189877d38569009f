"""pointsss: point-based subsurface scattering for render farms."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("pointsss")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

from pointsss.cloud.pointcloud import PointCloud
from pointsss.integrator import Integrator, brute_force_exitance
from pointsss.profiles import Burley, Dipole, profile_from_dict
import pointsss.bake  # noqa: E402 - callable: pointsss.bake(...) runs pointsss.bake.bake(...)
from pointsss.evaluate.render import assemble, evaluate_tile, render

__all__ = [
    "__version__",
    # numerical core
    "Burley",
    "Dipole",
    "Integrator",
    "PointCloud",
    "brute_force_exitance",
    "profile_from_dict",
    # pipeline
    "bake",
    "evaluate_tile",
    "assemble",
    "render",
]
