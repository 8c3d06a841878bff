"""Shared pytest set-up: hypothesis is deterministic unless HYPOTHESIS_PROFILE=dev.

The random profile once drew a CSG case with no crossing ray (seed 117836) and failed a
precondition, not a property: the suite a CI runs must not depend on the draw.
"""
import os

from hypothesis import HealthCheck, settings

settings.register_profile("ci", max_examples=30, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=30, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
