"""The studio's errors: the server error tree (`server.errors`) under the names the studio uses,
plus the one error only the studio has (control). Each maps to one HTTP status in
`server.studio.api`."""

from __future__ import annotations

from server.errors import BadArgument, Conflict, NotFound, ServerError, Unavailable

# The studio raises the library's errors; these names keep its call sites readable.
StudioError = ServerError
BadRequest = BadArgument


class NotInControl(ServerError, PermissionError):
    """The caller does not hold control (or lacks the access token)."""


__all__ = [
    "BadRequest",
    "Conflict",
    "NotFound",
    "NotInControl",
    "StudioError",
    "Unavailable",
]
