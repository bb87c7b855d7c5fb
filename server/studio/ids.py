"""Validation of ids that name files (sessions, models, scans): no path traversal."""

from __future__ import annotations

import re

from server.studio.errors import BadRequest

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$"
_ID_RE = re.compile(ID_PATTERN)


def check_id(value: str, *, what: str = "id") -> str:
    """Return `value` if it is a safe file-name id, else raise.

    Ids are 1–128 characters of letters, digits, `_`, `-` and `.`, starting with a letter or
    digit and never containing `..`, so they cannot leave their folder.

    Raises:
        BadRequest: the id could name something outside its folder or is malformed.
    """
    if not isinstance(value, str) or not _ID_RE.fullmatch(value) or ".." in value:
        raise BadRequest(
            f"invalid {what} {value!r}: use 1-128 letters, digits, '_', '-' or '.' "
            "(no '/', no '..')"
        )
    return value
