"""Surface sampling and the bake.

    bake(stage_path, frame, out, *, spacing=None, samples_per_mfp=None, seed=0, ...) -> BakeResult
    pointsss.bake.sampling: sample_surface(meshes, spacing, seed), spacing_from_mfp(mfp_min, samples_per_mfp)
"""

from pointsss.bake.bake import DEFAULT_SAMPLES_PER_MFP, BakeResult, bake

__all__ = ["DEFAULT_SAMPLES_PER_MFP", "BakeResult", "bake"]
