"""Analytic fields the metric and sampling tests compare against (closed forms, no library code)."""
import numpy as np

from reconstruction.fields.base import AABB, Field


class Sphere(Field):
    """Analytic sphere; `squared` gives the non-distance field |x - c|^2 - r^2 (same zero set, gradient 2(x - c))."""

    def __init__(self, r=1.0, center=(0.0, 0.0, 0.0), squared=False):
        self.r, self.c, self.squared = r, np.asarray(center, float), squared
        self.bounds = AABB(self.c - r, self.c + r)

    def _value(self, p):
        d = np.linalg.norm(p - self.c, axis=1)
        return d * d - self.r ** 2 if self.squared else d - self.r

    def _gradient(self, p):
        d = p - self.c
        if self.squared:
            return 2 * d
        with np.errstate(invalid="ignore", divide="ignore"):
            return d / np.linalg.norm(d, axis=1, keepdims=True)
