"""The one exception base of arcoord and a subclass per area.

The CLI turns an ``ArcoordError`` into one line on stderr and exit code 1; any other
exception is a bug and is logged with its traceback.
"""


class ArcoordError(Exception):
    """Base of every error arcoord raises on purpose."""


class DatasetError(ArcoordError):
    """A dataset folder or file is missing, malformed or inconsistent."""


class TrajectoryError(ArcoordError):
    """A trajectory cannot be read, associated or aligned."""


class SynthesisError(ArcoordError):
    """A synthetic sequence cannot be generated as asked."""


class VocabularyError(ArcoordError):
    """An ORB vocabulary cannot be built or read."""
