"""The evaluation worker (``pointsss serve evaluate``)."""

from .servicer import EvaluateServicer

__all__ = ["EvaluateServicer"]
