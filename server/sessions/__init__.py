"""Sessions on disk: the MCAP format (topics, schemas, codecs, session record), the crash-safe
recorder, the reader and the library of stored sessions."""
