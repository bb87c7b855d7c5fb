"""The one exception base of `sim`."""


class SimError(Exception):
    """Base of every error `sim` raises on bad input; the message says what to do."""


class PlacementError(SimError, ValueError):
    """An unknown or malformed phantom placement."""


class CommandError(SimError, ValueError):
    """A malformed command (NaN, wrong shape, not a rotation)."""


class UnreachableError(SimError):
    """A target pose outside the workspace or beyond the arm's reach; the arm did not move."""
