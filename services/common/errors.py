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


class SettingsError(ArcoordError):
    """A service's settings are missing or invalid (named in the message)."""


class BusError(ArcoordError):
    """The bus cannot be reached, or a payload on it is malformed."""


class KeyExprError(ArcoordError):
    """An identifier that cannot be part of a Zenoh key expression."""


class WireError(ArcoordError):
    """A datagram or control message that does not follow the device protocol."""


class AuthError(ArcoordError):
    """A token, MAC or session that does not authenticate."""


class EngineError(ArcoordError):
    """A SLAM engine cannot be built, configured or run."""


class OrchestratorError(ArcoordError):
    """A device cannot be admitted, placed, started or stopped."""


class StoreError(ArcoordError):
    """A SQLite store cannot be opened, read with its key, or migrated to its schema's version."""
