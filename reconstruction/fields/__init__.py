"""Implicit surfaces: the Field protocol, primitives, metaballs, CSG and instances."""
from .base import AABB, Band, Field, Hits, Intervals, Occupancy  # noqa: F401
from .quadrics import Quadric, cone, cylinder, ellipsoid, hyperboloid, paraboloid, sphere  # noqa: F401
from .superquadrics import Ratioquadric, Superellipsoid, Superhyperboloid, Supertoroid  # noqa: F401
from .torus import Torus  # noqa: F401
from .csg import Difference, Intersection, Union  # noqa: F401
from .instance import Instance, rotate, scale, translate  # noqa: F401
from .metaballs import Blend, Metaballs  # noqa: F401
