"""Results back into USD: the bake's sidecar layer and a UsdGeomPoints preview of a cloud."""

from .preview import export_points
from .sidecar import SIDECAR_NAME, read_sidecar, write_sidecar

__all__ = ["SIDECAR_NAME", "export_points", "read_sidecar", "write_sidecar"]
