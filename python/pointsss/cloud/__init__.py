"""Point clouds: the in-memory cloud and tree (pointcloud) and the on-disk store."""

from pointsss.cloud.pointcloud import ARRAY_NAMES, PointCloud

__all__ = ["ARRAY_NAMES", "PointCloud"]
