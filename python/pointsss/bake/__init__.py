"""Surface sampling and the bake.

    pointsss.bake(stage_path, frame, out, *, spacing=None, samples_per_mfp=None, seed=0, ...) -> BakeResult
    pointsss.bake.bake(...)                          the same function
    pointsss.bake.sampling: sample_surface(meshes, spacing, seed), spacing_from_mfp(mfp_min, samples_per_mfp)

The package itself is callable, so that ``pointsss.bake(...)`` (DESIGN §4)
and ``import pointsss.bake.sampling`` both work: binding the function over
the subpackage's name would break the second.
"""

import sys as _sys
import types as _types

from pointsss.bake.bake import DEFAULT_SAMPLES_PER_MFP, BakeResult, bake


class _CallableModule(_types.ModuleType):
    def __call__(self, *args, **kwargs):  # noqa: ANN002, ANN003
        return bake(*args, **kwargs)


_sys.modules[__name__].__class__ = _CallableModule

__all__ = ["DEFAULT_SAMPLES_PER_MFP", "BakeResult", "bake"]
