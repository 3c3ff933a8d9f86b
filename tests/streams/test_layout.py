"""The file bytes, parsed with struct at offsets copied from the reference (not from the module)."""
import os
import stat
import struct

import numpy as np
import pytest

from streams import Stream, StreamFormatError

# offsets from /work/shared/reference/imagestreamio.md (IMAGE_METADATA table)
HEADER_FIELDS = {
    "version": (0, "32s"), "name": (32, "80s"), "naxis": (112, "B"), "size": (116, "3I"),
    "nelement": (128, "Q"), "datatype": (136, "B"), "imagetype": (144, "Q"),
    "creationtime": (152, "2q"), "lastaccesstime": (168, "2q"), "atime": (184, "2q"),
    "writetime": (200, "2q"), "creatorPID": (216, "i"), "ownerPID": (220, "i"),
    "shared": (224, "B"), "inode": (232, "Q"), "location": (240, "b"), "status": (241, "B"),
    "flag": (248, "Q"), "logflag": (256, "B"), "sem": (258, "H"), "NBproctrace": (260, "H"),
    "cnt0": (264, "Q"), "cnt1": (272, "Q"), "cnt2": (280, "Q"), "write": (288, "B"),
    "NBkw": (290, "H"), "CBsize": (292, "I"), "CBindex": (296, "I"), "CBcycle": (304, "Q"),
    "imdatamemsize": (312, "Q"),
}


def parse_header(raw):
    out = {}
    for field, (off, fmt) in HEADER_FIELDS.items():
        vals = struct.unpack_from("<" + fmt, raw, off)
        out[field] = vals[0] if len(vals) == 1 else vals
    return out


def up8(n):
    return (n + 7) // 8 * 8


def test_worked_example_offsets_and_size(shm):
    """64x48 float32, NBkw=4, 10 semaphores, no ring: the reference's worked example."""
    s = Stream.create("worked", shape=(48, 64), dtype="float32", ring=0, semaphores=10,
                      keywords=4)
    raw = open(s.path, "rb").read()
    assert len(raw) == 14336
    h = parse_header(raw)
    assert h["version"].rstrip(b"\0") == b"2.00"
    assert h["name"].rstrip(b"\0") == b"worked"
    assert h["naxis"] == 2 and h["size"] == (64, 48, 0)
    assert h["nelement"] == 64 * 48 and h["datatype"] == 9 and h["imagetype"] == 0x2
    assert h["creatorPID"] == os.getpid() and h["ownerPID"] == 0
    assert h["shared"] == 1 and h["location"] == -1
    assert h["inode"] == os.stat(s.path).st_ino
    assert h["sem"] == 10 and h["NBproctrace"] == 10 and h["NBkw"] == 4
    assert h["cnt0"] == 0 and h["write"] == 0
    assert (h["CBsize"], h["CBindex"], h["CBcycle"]) == (0, 0, 0)
    assert h["imdatamemsize"] == 64 * 48 * 4
    assert h["creationtime"][0] > 1.6e9
    # section offsets quoted by the reference
    sec = s.sections
    assert (sec.data, sec.keywords, sec.semaphores, sec.semlog, sec.sem_read_pid,
            sec.proctrace) == (384, 12672, 13184, 13504, 13536, 13696)
    # keywords start unused ('N'), semReadPID/semWritePID -1, as ImageStreamIO initialises
    for k in range(4):
        assert raw[12672 + 128 * k + 16:12672 + 128 * k + 17] == b"N"
    assert struct.unpack_from("<10i", raw, 13536) == (-1,) * 10
    assert struct.unpack_from("<10i", raw, 13536 + 40) == (-1,) * 10
    s.close()


def test_write_fields_ring_and_keywords_in_bytes(shm):
    ring, shape = 5, (3, 7, 6)                      # a 3-D cube: size = (6, 7, 3)
    s = Stream.create("cube", shape=shape, dtype="int16", ring=ring, semaphores=3, keywords=2)
    frames = [np.full(shape, 10 + i, np.int16) for i in range(7)]
    for i, f in enumerate(frames):
        s.write(f, atime=(1_700_000_000 + i, 123))
    s.keywords["EXPTIME"] = 0.001
    s.keywords["GAIN"] = 7
    raw = open(s.path, "rb").read()
    h = parse_header(raw)
    assert h["naxis"] == 3 and h["size"] == (6, 7, 3) and h["datatype"] == 4
    assert h["cnt0"] == 7 and h["CBsize"] == ring
    assert h["CBcycle"] * ring + h["CBindex"] == 7   # one ring position per frame
    assert h["atime"] == (1_700_000_006, 123)
    datasize = 6 * 7 * 3 * 2
    off = 384
    data = off
    off += up8(datasize)
    kw = off
    off += up8(2 * 128)
    off += up8(3 * 32) + up8(32)                     # semaphores, semlog
    read_pid = off
    off += 4 * up8(3 * 4)                            # semReadPID, semWritePID, semctrl, semstatus
    off += up8(10 * 64)                              # proc-trace
    cb_md, cb_data = off, off + up8(ring * 48)
    assert len(raw) == cb_data + up8(ring * datasize)
    assert np.frombuffer(raw, np.int16, datasize // 2, data).reshape(shape)[0, 0, 0] == 16
    assert struct.unpack_from("<3i", raw, read_pid + up8(12)) == (os.getpid(),) * 3  # semWritePID
    for i in range(7):
        position = i + 1
        slot = position % ring
        cnt0, _, at_s, at_ns = struct.unpack_from("<QQqq", raw, cb_md + 48 * slot)
        if position > 7 - ring:                      # still held
            assert cnt0 == i + 1 and (at_s, at_ns) == (1_700_000_000 + i, 123)
            pix = np.frombuffer(raw, np.int16, 1, cb_data + slot * datasize)[0]
            assert pix == 10 + i
    name, kind = struct.unpack_from("<16sc", raw, kw)
    assert name.rstrip(b"\0") == b"EXPTIME" and kind == b"D"
    assert struct.unpack_from("<d", raw, kw + 24)[0] == 0.001
    assert struct.unpack_from("<16sc", raw, kw + 128)[1] == b"L"
    assert struct.unpack_from("<q", raw, kw + 128 + 24)[0] == 7
    assert struct.unpack_from("<Q", raw, kw + 40)[0] == 1   # cnt: bumped once per write
    s.close()


def test_default_mode_and_setting(shm):
    s = Stream.create("perm", shape=(4,), dtype="uint8")
    assert stat.S_IMODE(os.stat(s.path).st_mode) == 0o660
    s.close()
    s = Stream.create("perm2", shape=(4,), dtype="uint8", mode=0o644)
    assert stat.S_IMODE(os.stat(s.path).st_mode) == 0o644
    s.close()


def test_create_replaces_with_new_inode(shm):
    a = Stream.create("again", shape=(4, 4))
    ino = os.stat(a.path).st_ino
    b = Stream.create("again", shape=(4, 4))
    assert os.stat(b.path).st_ino != ino == a.inode
    assert [p.name for p in shm.iterdir()] == ["again.im.shm"]   # no temporary file left
    a.close()
    b.close()


def _corrupt(path, offset, data):
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(data)


@pytest.mark.parametrize("offset,data,message", [
    (0, b"1.99\0", "version is '1.99'"),
    (0, b"\0\0\0\0", "version is ''"),
    (112, b"\x07", "naxis=7"),
    (136, b"\x63", "datatype=99"),
    (128, struct.pack("<Q", 17), "nelement=17"),
    (258, struct.pack("<H", 11), "implies"),
])
def test_open_refuses_bad_headers(shm, offset, data, message):
    s = Stream.create("bad", shape=(8, 8), ring=4)
    s.close()
    _corrupt(os.path.join(shm, "bad.im.shm"), offset, data)
    with pytest.raises(StreamFormatError, match=message):
        Stream.open("bad")


def test_open_refuses_wrong_size_and_truncation(shm):
    s = Stream.create("short", shape=(8, 8), ring=4)
    path, size = s.path, os.path.getsize(s.path)
    s.close()
    os.truncate(path, size - 8)
    with pytest.raises(StreamFormatError, match=f"file is {size - 8} bytes.*implies {size}"):
        Stream.open("short")
    os.truncate(path, size + 8)
    with pytest.raises(StreamFormatError, match="implies"):
        Stream.open("short")
    os.truncate(path, 100)
    with pytest.raises(StreamFormatError, match="truncated"):
        Stream.open("short")


def test_open_absent_names_path(shm):
    with pytest.raises(FileNotFoundError, match="nothere.im.shm"):
        Stream.open("nothere")
