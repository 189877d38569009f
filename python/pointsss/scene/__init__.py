"""USD scene reading: stages, meshes, subsurface materials.

    open_stage(path, variants=None) -> Usd.Stage
    load_scene(stage, time, *, purposes=("default", "render"), subdiv_level=None, spacing=None) -> Scene
    Scene.meshes / .sss_meshes / .skipped / .meters_per_unit / .up_axis / .time / .groups()
    MeshInstance (pointsss.scene.mesh), SSSMaterial (pointsss.scene.materials)

The camera and render settings live in pointsss.scene.camera.
"""

from pointsss.scene.materials import SSSMaterial, read_sss_material
from pointsss.scene.mesh import MeshInstance
from pointsss.scene.reader import DEFAULT_PURPOSES, Scene, collect_meshes, load_scene
from pointsss.scene.stage import apply_variants, composition_problems, open_stage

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
