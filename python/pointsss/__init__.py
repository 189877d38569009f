"""pointsss: point-based subsurface scattering for render farms.

The public names (DESIGN §4) are imported on first use (PEP 562), so that
``import pointsss`` and a farm task that only checks its inputs do not pay
for numpy, the numerical core, USD or Zarr before they need them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# public name -> (module, attribute in it; None: the module itself)
_LAZY: dict[str, tuple[str, str | None]] = {
    "Burley": ("pointsss.profiles", "Burley"),
    "Dipole": ("pointsss.profiles", "Dipole"),
    "MonteCarlo": ("pointsss.profiles", "MonteCarlo"),
    "profile_from_dict": ("pointsss.profiles", "profile_from_dict"),
    "Integrator": ("pointsss.integrator", "Integrator"),
    "brute_force_exitance": ("pointsss.integrator", "brute_force_exitance"),
    "PointCloud": ("pointsss.cloud.pointcloud", "PointCloud"),
    # callable: pointsss.bake(...) runs pointsss.bake.bake(...)
    "bake": ("pointsss.bake", None),
    "evaluate_tile": ("pointsss.evaluate.tile", "evaluate_tile"),
    "assemble": ("pointsss.evaluate.assemble", "assemble"),
    "render": ("pointsss.shot.render", "render"),
}

__all__ = [
    "__version__",
    # numerical core
    "Burley",
    "Dipole",
    "Integrator",
    "MonteCarlo",
    "PointCloud",
    "brute_force_exitance",
    "profile_from_dict",
    # pipeline
    "bake",
    "evaluate_tile",
    "assemble",
    "render",
]

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    import pointsss.bake as bake
    from pointsss.cloud.pointcloud import PointCloud
    from pointsss.evaluate.assemble import assemble
    from pointsss.evaluate.tile import evaluate_tile
    from pointsss.integrator import Integrator, brute_force_exitance
    from pointsss.profiles import Burley, Dipole, MonteCarlo, profile_from_dict
    from pointsss.shot.render import render

    __version__: str


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pointsss")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "0.0.0"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        value: Any = _package_version()
    elif name in _LAZY:
        module, attr = _LAZY[name]
        mod = importlib.import_module(module)
        value = mod if attr is None else getattr(mod, attr)
    else:
        raise AttributeError(f"module 'pointsss' has no attribute {name!r}")
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
