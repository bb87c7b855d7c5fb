"""Sessions on disk: the MCAP format (topics and schemas, message codecs, the session record),
the crash-safe recorder, the reader, salvage and the library of stored sessions."""

from server.sessions.codecs import ScanState
from server.sessions.library import Listing, Salvage, SessionLibrary
from server.sessions.reader import (
    Problem,
    SessionArrays,
    check_session,
    iter_sessions,
    load_session,
    read_info,
)
from server.sessions.record import (
    LandmarkSource,
    MaskSource,
    Outcome,
    SessionEntry,
    SessionInfo,
    SessionKind,
    SessionSource,
)
from server.sessions.recorder import Finished, Recorder, new_session_id
from server.sessions.salvage import salvage_part
from server.sessions.schema import PART_SUFFIX, RATE_HZ, SCHEMA_VERSION, Frame, Topic
from server.sessions.tick import CameraFrame, TickSample

__all__ = [
    "PART_SUFFIX", "RATE_HZ", "SCHEMA_VERSION", "CameraFrame", "Finished", "Frame",
    "LandmarkSource", "Listing", "MaskSource", "Outcome", "Problem", "Recorder", "Salvage",
    "ScanState", "SessionArrays", "SessionEntry", "SessionInfo", "SessionKind", "SessionLibrary",
    "SessionSource", "TickSample", "Topic", "check_session", "iter_sessions", "load_session",
    "new_session_id", "read_info", "salvage_part",
]  # fmt: skip
