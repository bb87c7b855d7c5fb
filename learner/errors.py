"""The one exception base of `learner`."""


class LearnerError(Exception):
    """Base of every error `learner` raises on bad input; the message says what to do."""
