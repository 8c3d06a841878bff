"""Implicit surfaces: the Field protocol, primitives, metaballs, CSG and instances."""
from .base import AABB, Field, Hits, Intervals  # noqa: F401
