"""One base exception with specific subclasses (as the ``mcap`` package does)."""


class ZflockError(Exception):
    """Base of every error zflock raises on purpose."""


class ScenarioError(ZflockError):
    """A scenario file or name is unknown, malformed, or has an out-of-range value."""


class ProtocolError(ZflockError):
    """A wire message could not be decoded or failed validation (wrong run, NaN, bad id).

    ``reason`` is a short fixed word (``malformed``, ``invalid``, ``wrong_run``, ``non_finite``,
    ``bad_id``, ``wrong_type``, ``id_mismatch``, ``bad_key``, ``inconsistent``, ``too_large``;
    ``zflock.nodes.plausibility`` adds ``implausible``, ``jump``, ``off_window``, ``two_senders``)
    that nodes count drops by; the message says what exactly was wrong.
    """

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


class RecordingError(ZflockError):
    """An MCAP recording could not be written or read."""


class TruncatedRecordingError(RecordingError):
    """A recording ends without its summary (the writer was killed); raised only when asked to be strict."""


class LaunchError(ZflockError):
    """A process of a distributed run failed to start, or the run could not complete."""


class CheckpointError(ZflockError):
    """A world checkpoint is missing, unreadable, or of another run or flock."""
