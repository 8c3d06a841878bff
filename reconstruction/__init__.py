"""Point-cloud surface reconstruction: geodesic weighted MLS surfaces over proximity graphs."""
__version__ = "0.1.0"
