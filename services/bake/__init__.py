"""The bake service (``pointsss serve bake``)."""

from .servicer import BakeServicer

__all__ = ["BakeServicer"]
