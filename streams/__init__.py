"""Shared-memory streams byte-compatible with milk ImageStreamIO 2.00, with a lossless ring."""
from .errors import NoFreeSemaphoreError, StreamChangedError, StreamError, StreamFormatError
from .stream import FrameInfo, Reader, Stream, shm_dir, stream_path

__all__ = ["Stream", "Reader", "FrameInfo", "shm_dir", "stream_path", "StreamError",
           "StreamFormatError", "StreamChangedError", "NoFreeSemaphoreError"]
