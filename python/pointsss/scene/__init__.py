"""USD scene reading: stages, meshes, subsurface materials.

    open_stage(path, variants=None) -> Usd.Stage
    load_scene(stage, time, *, purposes=("default", "render"), subdiv_level=None, spacing=None) -> Scene
    Scene.meshes / .sss_meshes / .skipped / .meters_per_unit / .up_axis / .time / .groups()
    MeshInstance (pointsss.scene.mesh), SSSMaterial (pointsss.scene.materials)

The camera and render settings live in pointsss.scene.camera. The names are
imported on first use, so that opening a stage (pxr only) does not load the
mesh reader's numpy code, and ``pointsss.scene.camera`` does not load the reader.
"""

from __future__ import annotations

from .._lazy import lazy_names

_LAZY = {
    "SSSMaterial": "materials", "read_sss_material": "materials",
    "MeshInstance": "mesh",
    "DEFAULT_PURPOSES": "reader", "Scene": "reader", "collect_meshes": "reader", "load_scene": "reader",
    "apply_variants": "stage", "composition_problems": "stage", "open_stage": "stage",
}

__all__ = [
    "DEFAULT_PURPOSES",
    "MeshInstance",
    "SSSMaterial",
    "Scene",
    "apply_variants",
    "collect_meshes",
    "composition_problems",
    "load_scene",
    "open_stage",
    "read_sss_material",
]


__getattr__, __dir__ = lazy_names(__name__, _LAZY, __all__)
