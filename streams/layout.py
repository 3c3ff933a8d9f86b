"""Byte layout of milk ImageStreamIO shared-memory streams (one place for every offset).

The structures mirror ``ImageStruct.h`` of ImageStreamIO 2.00 on x86_64/glibc (natural C
alignment, no IMAGESTRUCT_WRITEHISTORY, no DAO_COMPAT). Version 2.00 rounds every section up to
a multiple of 8 bytes and keeps process-shared ``sem_t`` inside the file; versions 1.04/1.05 pack
the sections without rounding, keep a 208-byte semaphore *file record* per semaphore and use
named POSIX semaphores.
"""
from __future__ import annotations

import ctypes
import math
import struct
from dataclasses import dataclass

import numpy as np

VERSION = "2.00"
LEGACY_VERSIONS = ("1.04", "1.05")

HEADER_SIZE = 384
KEYWORD_SIZE = 128
SEM_T_SIZE = 32             # sizeof(sem_t) on 64-bit glibc
LEGACY_SEMFILE_SIZE = 208   # 1.0x SEMFILEDATA: ino_t inode; char fname[200]
# ImageStreamIO 1.05 as released (commit 601cd0e8, checked against its compiled code): the header
# has wCBindex (u32 @312) and wCBcycle (u64 @320) before imdatamemsize (@328) and cudaMemHandle,
# 400 bytes in all, and the file ends with a write history of 100 FRAMEWRITEMD records (cnt0 u64,
# wpid, writetime timespec: 32 bytes each). Earlier fields are at their 2.00 offsets.
LEGACY_HISTORY_HEADER_SIZE = 400
LEGACY_HISTORY_FIELDS = (312, struct.Struct("<I4xQQ"))   # offset, (wCBindex, wCBcycle, imdatamemsize)
LEGACY_WRITE_HISTORY_SIZE = 100 * 32
PROCTRACE_SIZE = 64
CBFRAMEMD_SIZE = 48
NB_PROCTRACE = 10
SEMAPHORE_MAXVAL = 10

CIRCULAR_BUFFER = 0x1
MATH_DATA = 0x2
ZAXIS_TEMPORAL = 0x20000

NAME_MAX = 79
KEYWORD_NAME_MAX = 15
KEYWORD_STRING_MAX = 15
KEYWORD_COMMENT_MAX = 79

DATATYPES = {
    1: np.dtype(np.uint8), 2: np.dtype(np.int8), 3: np.dtype(np.uint16), 4: np.dtype(np.int16),
    5: np.dtype(np.uint32), 6: np.dtype(np.int32), 7: np.dtype(np.uint64), 8: np.dtype(np.int64),
    9: np.dtype(np.float32), 10: np.dtype(np.float64), 11: np.dtype(np.complex64),
    12: np.dtype(np.complex128), 13: np.dtype(np.float16),
}
DATATYPE_CODES = {dt: code for code, dt in DATATYPES.items()}


class Timespec(ctypes.Structure):
    """struct timespec: seconds and nanoseconds since the epoch."""

    _fields_ = [("tv_sec", ctypes.c_int64), ("tv_nsec", ctypes.c_int64)]


class Header(ctypes.Structure):
    """IMAGE_METADATA, 384 bytes at offset 0."""

    _fields_ = [
        ("version", ctypes.c_char * 32),
        ("name", ctypes.c_char * 80),
        ("naxis", ctypes.c_uint8),
        ("size", ctypes.c_uint32 * 3),
        ("nelement", ctypes.c_uint64),
        ("datatype", ctypes.c_uint8),
        ("imagetype", ctypes.c_uint64),
        ("creationtime", Timespec),
        ("lastaccesstime", Timespec),
        ("atime", Timespec),
        ("writetime", Timespec),
        ("creatorPID", ctypes.c_int32),
        ("ownerPID", ctypes.c_int32),
        ("shared", ctypes.c_uint8),
        ("inode", ctypes.c_uint64),
        ("location", ctypes.c_int8),
        ("status", ctypes.c_uint8),
        ("flag", ctypes.c_uint64),
        ("logflag", ctypes.c_uint8),
        ("sem", ctypes.c_uint16),
        ("NBproctrace", ctypes.c_uint16),
        ("cnt0", ctypes.c_uint64),
        ("cnt1", ctypes.c_uint64),
        ("cnt2", ctypes.c_uint64),
        ("write", ctypes.c_uint8),
        ("NBkw", ctypes.c_uint16),
        ("CBsize", ctypes.c_uint32),
        ("CBindex", ctypes.c_uint32),
        ("CBcycle", ctypes.c_uint64),
        ("imdatamemsize", ctypes.c_uint64),
        ("cudaMemHandle", ctypes.c_char * 64),
    ]


class KeywordValue(ctypes.Union):
    """The value union of a keyword: int64, double or a 16-byte string."""

    _fields_ = [("numl", ctypes.c_int64), ("numf", ctypes.c_double),
                ("valstr", ctypes.c_char * 16)]


class Keyword(ctypes.Structure):
    """IMAGE_KEYWORD, 128 bytes."""

    _fields_ = [
        ("name", ctypes.c_char * 16),
        ("type", ctypes.c_char),
        ("value", KeywordValue),
        ("cnt", ctypes.c_uint64),
        ("comment", ctypes.c_char * 80),
    ]


class CBFrameMD(ctypes.Structure):
    """Circular-buffer frame metadata, 48 bytes per ring slot."""

    _fields_ = [("cnt0", ctypes.c_uint64), ("cnt1", ctypes.c_uint64),
                ("atime", Timespec), ("writetime", Timespec)]


assert ctypes.sizeof(Header) == HEADER_SIZE
assert ctypes.sizeof(Keyword) == KEYWORD_SIZE
assert ctypes.sizeof(CBFrameMD) == CBFRAMEMD_SIZE


@dataclass(frozen=True)
class Sections:
    """Byte offsets of every section of a stream file, and its total size (bytes)."""

    data: int
    keywords: int
    semaphores: int
    semlog: int | None
    sem_read_pid: int
    sem_write_pid: int
    semctrl: int
    semstatus: int
    proctrace: int
    cb_metadata: int
    cb_data: int
    file_size: int


def numpy_shape(naxis: int, size) -> tuple[int, ...]:
    """Numpy C-order shape of a frame: (size[2], size[1], size[0]) without absent axes."""
    return tuple(int(size[i]) for i in reversed(range(naxis)))


def header_size_from_shape(shape: tuple[int, ...]) -> tuple[int, int, int]:
    """ImageStreamIO size[3] (fastest axis first) of a numpy C-order shape."""
    sizes = tuple(reversed(shape)) + (0,) * (3 - len(shape))
    return sizes[0], sizes[1], sizes[2]


def compute_sections(nelement: int, itemsize: int, naxis: int, size, imagetype: int,
                     nkw: int, nsem: int, cbsize: int, nproctrace: int = NB_PROCTRACE,
                     version: str = VERSION, write_history: bool = False) -> Sections:
    """Offsets of every section after the header, as ImageStreamIO computes them.

    Parameters
    ----------
    nelement, itemsize : pixels per frame and bytes per pixel.
    naxis, size : header axis count and size[3].
    imagetype : header imagetype flags (a temporal circular-buffer cube adds per-slice arrays).
    nkw, nsem, cbsize, nproctrace : keyword slots, semaphores, ring depth, proc-trace entries.
    version : "2.00" (sections rounded up to 8 bytes) or a legacy "1.0x" (packed).
    write_history : (legacy) the released 1.05 layout: a 400-byte header and a write history
        at the end of the file (see ``LEGACY_HISTORY_HEADER_SIZE``).
    """
    legacy = version in LEGACY_VERSIONS
    if write_history and not legacy:
        raise ValueError(f"write_history is a layout of legacy versions {LEGACY_VERSIONS}, not {version!r}")
    if legacy:
        def rnd(n: int) -> int:
            return n
    else:
        def rnd(n: int) -> int:
            return (n + 7) & ~7
    datasize = nelement * itemsize
    off = rnd(LEGACY_HISTORY_HEADER_SIZE if write_history else HEADER_SIZE)
    data = off
    off += rnd(datasize)
    keywords = off
    off += rnd(KEYWORD_SIZE * nkw)
    semaphores = off
    off += rnd((LEGACY_SEMFILE_SIZE if legacy else SEM_T_SIZE) * nsem)
    semlog = None
    if not legacy:
        semlog = off
        off += rnd(SEM_T_SIZE)
    sem_read_pid = off
    off += rnd(4 * nsem)
    sem_write_pid = off
    off += rnd(4 * nsem)
    semctrl = off
    off += rnd(4 * nsem)
    semstatus = off
    off += rnd(4 * nsem)
    proctrace = off
    off += rnd(PROCTRACE_SIZE * nproctrace)
    if (imagetype & 0xF000F) == (CIRCULAR_BUFFER | ZAXIS_TEMPORAL):
        nslice = int(size[2]) if naxis > 2 else 0
        off += rnd(16 * nslice) + rnd(16 * nslice) + rnd(8 * nslice)
    cb_metadata = off
    off += rnd(CBFRAMEMD_SIZE * cbsize)
    cb_data = off
    if cbsize > 0:
        off += rnd(datasize * cbsize)
    if write_history:
        off += LEGACY_WRITE_HISTORY_SIZE
    return Sections(data, keywords, semaphores, semlog, sem_read_pid, sem_write_pid, semctrl,
                    semstatus, proctrace, cb_metadata, cb_data, off)


def sections_of(header: Header, version: str, write_history: bool = False) -> Sections:
    """Sections of a mapped stream, from its header fields."""
    return compute_sections(header.nelement, DATATYPES[header.datatype].itemsize, header.naxis,
                            header.size, header.imagetype, header.NBkw, header.sem,
                            header.CBsize, header.NBproctrace, version, write_history)


def validate_header(header: Header, file_size: int, path: str) -> tuple[str, Sections]:
    """Check a mapped header against the file; return its version and sections, or raise
    StreamFormatError. A legacy file is matched, by its size, to the released 1.05 layout (write
    history) or to the packed layout without one.

    Every message names the file and the field found wrong.
    """
    from .errors import StreamFormatError

    version = bytes(header.version).split(b"\0", 1)[0].decode("ascii", "replace")
    if version != VERSION and version not in LEGACY_VERSIONS:
        raise StreamFormatError(f"{path}: version is {version!r}, expected {VERSION!r} "
                                f"(or legacy {', '.join(LEGACY_VERSIONS)}); "
                                "the stream is corrupt, half-created or of another format")
    if not 1 <= header.naxis <= 3:
        raise StreamFormatError(f"{path}: corrupt header: naxis={header.naxis}, expected 1..3")
    if header.datatype not in DATATYPES:
        raise StreamFormatError(f"{path}: corrupt header: datatype={header.datatype} "
                                f"is not a known ImageStreamIO type code (1..13)")
    sizes = [int(header.size[i]) for i in range(header.naxis)]
    if min(sizes) < 1:
        raise StreamFormatError(f"{path}: corrupt header: size={sizes}, every axis must be >= 1")
    nelement = math.prod(sizes)
    if header.nelement != nelement:
        raise StreamFormatError(f"{path}: corrupt header: nelement={header.nelement} but "
                                f"size={sizes} gives {nelement}")
    itemsize = DATATYPES[header.datatype].itemsize
    # (a legacy header's imdatamemsize may sit elsewhere, or be 0: its file size decides)
    if version == VERSION and header.imdatamemsize != nelement * itemsize:
        raise StreamFormatError(f"{path}: corrupt header: imdatamemsize={header.imdatamemsize}, "
                                f"expected {nelement * itemsize}")
    layouts = [sections_of(header, version, history) for history in (
        (True, False) if version in LEGACY_VERSIONS else (False,))]
    for sections in layouts:
        if sections.file_size == file_size:
            return version, sections
    expected = " or ".join(str(sections.file_size) for sections in layouts)
    raise StreamFormatError(f"{path}: file is {file_size} bytes but its header "
                            f"(version {version}, shape {tuple(reversed(sizes))}, sem={header.sem}, "
                            f"NBkw={header.NBkw}, CBsize={header.CBsize}) implies "
                            f"{expected} bytes: truncated or corrupt")
