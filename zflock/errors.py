"""One base exception with specific subclasses (as the ``mcap`` package does)."""


class ZflockError(Exception):
    """Base of every error zflock raises on purpose."""


class ScenarioError(ZflockError):
    """A scenario file or name is unknown, malformed, or has an out-of-range value."""


class ProtocolError(ZflockError):
    """A wire message could not be decoded or failed validation (wrong run, NaN, bad id)."""


class RecordingError(ZflockError):
    """An MCAP recording could not be written or read."""


class TruncatedRecordingError(RecordingError):
    """A recording ends without its summary (the writer was killed); raised only when asked to be strict."""


class LaunchError(ZflockError):
    """A process of a distributed run failed to start, or the run could not complete."""
