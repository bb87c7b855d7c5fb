"""The browser studio: one state, one run loop (the only thread touching the rig), the viser
scene and panels, and background jobs. `server.studio.api` serves the same state over REST."""

from server.studio.errors import (
    BadRequest,
    Conflict,
    NotFound,
    NotInControl,
    StudioError,
    Unavailable,
)
from server.studio.scans import ScanOptions
from server.studio.server import RunningStudio, start_studio
from server.studio.studio import Studio, StudioConfig

__all__ = [
    "BadRequest",
    "Conflict",
    "NotFound",
    "NotInControl",
    "RunningStudio",
    "ScanOptions",
    "Studio",
    "StudioConfig",
    "StudioError",
    "Unavailable",
    "start_studio",
]
