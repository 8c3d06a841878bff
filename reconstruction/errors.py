"""Exception family raised by the reconstruction library."""


class ReconstructionError(RuntimeError):
    """Base class for algorithm failures (empty surface, too few points for a fit, ...)."""


class EmptySurfaceError(ReconstructionError):
    """The surface has no zero crossing inside the requested region."""


class TooFewPointsError(ReconstructionError):
    """A cloud has fewer points than a stable fit needs."""


class CloudFormatError(ValueError):
    """A point-cloud file is malformed; the message says what is wrong and where."""


class DegenerateCloudError(ReconstructionError):
    """The points span no surface (they lie on a line), or lie too far apart to share one frame."""


class SurfaceFitWarning(UserWarning):
    """The reconstruction succeeded but the points do not look like a surface (a volume of
    scattered points, noise far above any feature): the mesh may be meaningless."""
