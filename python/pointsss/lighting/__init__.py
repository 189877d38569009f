"""Lighting shared by the bake and the evaluation: UsdLux lights, Fresnel, Embree rays.

    RayScene(meshes)                       Embree scene of all geometry: occluded(), intersect()
    offset_origins(points, normals)        self-intersection offset that scales with coordinates
    LightRig.from_stage(stage, time)       the UsdLux lights of a stage at a time code
    rig.irradiance(points, normals, eta, ray_scene) -> (M,3) float32, Fresnel-transmitted E
    fresnel_transmittance(eta, cos_theta)  exact unpolarised dielectric 1 − F_r
"""

from pointsss.lighting.fresnel import fresnel_transmittance, fresnel_transmittance_hemispherical
from pointsss.lighting.lights import Light, LightRig
from pointsss.lighting.rays import RELATIVE_OFFSET, Occluder, RayScene, offset_origins

__all__ = [
    "Light",
    "LightRig",
    "RELATIVE_OFFSET",
    "Occluder",
    "RayScene",
    "fresnel_transmittance",
    "fresnel_transmittance_hemispherical",
    "offset_origins",
]
