"""The one exception base of `server`."""


class ServerError(Exception):
    """Base of every error `server` raises on bad input or a failed resource; the message says
    what to do."""


class InvalidSession(ServerError, ValueError):
    """A session file that cannot be read as a LiverScan session (the message names the file)."""


class RecorderError(ServerError):
    """Recording failed (unwritable folder, disk full); the studio keeps running."""


class SessionNotFound(ServerError, LookupError):
    """No session (or trashed session) with the given id."""


class InvalidArgument(ServerError, ValueError):
    """A bad option value (unknown outcome, a trim that leaves nothing...)."""
