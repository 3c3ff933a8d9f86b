"""Errors raised by the streams package."""


class StreamError(RuntimeError):
    """A stream cannot be used as asked."""


class StreamFormatError(StreamError):
    """A stream file is corrupt, truncated, half-made or of an unsupported version."""


class StreamChangedError(StreamError):
    """The writer re-created the stream with another shape or data type."""


class NoFreeSemaphoreError(StreamError):
    """Every semaphore slot of the stream is held by a live reader."""
