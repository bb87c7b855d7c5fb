"""Errors the studio raises; each maps to one HTTP status in `server.api`."""

from __future__ import annotations

from server.errors import ServerError


class StudioError(ServerError):
    """Base of the studio's errors; the message says what to do."""


class BadRequest(StudioError, ValueError):
    """Malformed input (unknown id format, bad option value)."""


class NotFound(StudioError, LookupError):
    """No session, model, job or scan with that id."""


class Conflict(StudioError):
    """The request does not fit the current state (a scan is already running, nothing to keep)."""


class NotInControl(StudioError, PermissionError):
    """The caller does not hold control (or lacks the access token)."""


class Unavailable(StudioError):
    """A part of the studio that is not installed or not ready (no trained model yet)."""
