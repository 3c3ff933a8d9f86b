"""The `rtfa stream` sub-commands, called through argparse as services/cli.py will."""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from streams import Stream
from streams.cli import add_stream_commands
from streams.inspect import list_streams, show_stream, watch_stream


def run(argv):
    parser = argparse.ArgumentParser(prog="rtfa")
    add_stream_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_ls_show_rm(shm, capsys):
    s = Stream.create("camsci", shape=(64, 48), dtype="float32", ring=4)
    s.keywords["EXPTIME"] = 0.001
    s.write(np.zeros((64, 48), np.float32))
    r = s.reader()
    (shm / "junk.im.shm").write_bytes(b"x" * 10)
    assert run(["stream", "ls"]) == 0
    out = capsys.readouterr().out
    assert "camsci" in out and "(64, 48)" in out and "float32" in out
    assert f"{os.getpid()} alive" in out and f"{r.slot}:{os.getpid()}" in out
    assert "junk" in out and "truncated" in out
    rows = {row["name"]: row for row in list_streams(sample_s=0.05)}
    assert rows["camsci"]["cnt0"] == 1 and rows["camsci"]["readers"] == [(0, os.getpid(), True)]
    assert run(["stream", "show", "camsci"]) == 0
    out = capsys.readouterr().out
    assert "EXPTIME" in out and "0.001" in out and "cnt0            1" in out
    assert "semaphores" in out and "version         2.00" in out
    r.close()
    assert run(["stream", "rm", "camsci"]) == 0
    assert not (shm / "camsci.im.shm").exists()
    assert run(["stream", "show", "camsci"]) == 1
    assert "camsci.im.shm" in capsys.readouterr().err
    s.close()


def test_ls_shows_a_reader_slot_of_a_reused_pid_as_not_alive(shm):
    s = Stream.create("stale", shape=(2,), semaphores=2)
    stranger = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        s._read_pid[1] = stranger.pid          # a live process that never opened the stream
        with s.reader():
            readers = {row["name"]: row for row in list_streams(sample_s=0.05)}["stale"]["readers"]
        assert readers == [(0, os.getpid(), True), (1, stranger.pid, False)]
    finally:
        stranger.kill()
        stranger.wait()
    s.close()


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_watch_reports_rate_and_loss(shm):
    Stream.create("live", shape=(16, 16), ring=16).close()
    writer = subprocess.Popen([sys.executable, os.path.join(os.path.dirname(__file__), "procs.py"),
                               "writer", "live", "--rate", "200"], stdout=subprocess.PIPE)
    try:
        summary = watch_stream("live", seconds=1.5, interval=0.5, emit=lambda line: None)
    finally:
        writer.kill()
        writer.wait()
        writer.stdout.close()
    assert 50 < summary["rate_hz"] < 400 and summary["lost"] == 0
    assert summary["latency_p50_us"] > 0


def test_cli_parses_watch_arguments():
    parser = argparse.ArgumentParser(prog="rtfa")
    add_stream_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["stream", "watch", "cam", "--seconds", "3"])
    assert args.name == "cam" and args.seconds == 3.0 and callable(args.func)



def _without_write_access(path, fn):
    """``fn()`` where ``path`` may be read but not written: in a child running as nobody when
    this runs as root (root may write anything), else here with the file made read-only.
    Returns (whether opening it for writing was refused, fn's result or the error it raised)."""
    def attempt():
        try:
            os.close(os.open(path, os.O_RDWR))
            refused = False
        except PermissionError:
            refused = True
        try:
            return refused, fn()
        except Exception as exc:                  # reported to the test, not raised in a child
            return refused, f"{type(exc).__name__}: {exc}"
    if os.geteuid() != 0:
        os.chmod(path, 0o444)
        return attempt()
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.setgid(65534)
            os.setuid(65534)
            os.write(write_end, json.dumps(attempt()).encode())
        finally:
            os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as pipe:
        reply = pipe.read()
    os.waitpid(pid, 0)
    return tuple(json.loads(reply))


def test_ls_and_show_need_only_read_permission(monkeypatch):
    """An operator who may read a stream but not write it can still list and show it."""
    directory = tempfile.mkdtemp(prefix="rtfa-readonly-", dir="/dev/shm")
    try:
        os.chmod(directory, 0o755)
        monkeypatch.setenv("MILK_SHM_DIR", directory)
        s = Stream.create("camro", shape=(4, 4), ring=2, mode=0o644)
        s.keywords["EXPTIME"] = 0.5
        s.write(np.ones((4, 4), np.float32))
        before = open(s.path, "rb").read()

        def inspect_it():
            rows = list_streams(sample_s=0.01)
            return [rows[0]["name"], rows[0]["cnt0"], rows[0].get("error"), show_stream("camro")]

        refused, got = _without_write_access(s.path, inspect_it)
        assert refused, "the check is void: this process may write the stream"
        assert got[:3] == ["camro", 1, None], got
        assert "EXPTIME" in got[3] and "0.5" in got[3] and "cnt0            1" in got[3]
        assert open(s.path, "rb").read() == before
        s.close()
    finally:
        shutil.rmtree(directory)
