"""Exception family raised by the reconstruction library."""


class ReconstructionError(RuntimeError):
    """Base class for algorithm failures (empty surface, too few points for a fit, ...)."""


class EmptySurfaceError(ReconstructionError):
    """The surface has no zero crossing inside the requested region."""


class TooFewPointsError(ReconstructionError):
    """A cloud has fewer points than a stable fit needs."""


class PointLimitError(ReconstructionError):
    """A well-formed cloud holds more points than the caller's ``max_points`` allows.

    The mirror of `TooFewPointsError`: the file is not malformed, it is too big to take. The
    readers raise it before any point data is decoded: from the point count a header declares
    (PLY, PCD, LAS/LAZ), or, for text clouds, as soon as counting the lines reaches
    ``max_points + 1`` points (the rest of the file is not read).

    Attributes
    ----------
    count : int
        The declared point count, or for text clouds the count reached (``limit + 1``).
    limit : int
        The ``max_points`` that was exceeded.
    at_least : bool
        True when `count` is a lower bound (text clouds: counting stopped at ``limit + 1``),
        False when it is the count the header declares.
    """

    def __init__(self, message: str, count: int, limit: int, at_least: bool = False):
        super().__init__(message)
        self.count = int(count)
        self.limit = int(limit)
        self.at_least = bool(at_least)

    def __reduce__(self):  # picklable across worker processes, attributes included
        return type(self), (str(self), self.count, self.limit, self.at_least)


class CloudFormatError(ValueError):
    """A point-cloud file is malformed; the message says what is wrong and where."""


class DegenerateCloudError(ReconstructionError):
    """The points span no surface (they lie on a line, or are all one point), or lie too far
    apart to share one frame."""


class SurfaceFitWarning(UserWarning):
    """The reconstruction succeeded but the points do not look like a surface (a volume of
    scattered points, noise far above any feature): the mesh may be meaningless."""
