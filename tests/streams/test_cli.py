"""The `rtfa stream` sub-commands, called through argparse as services/cli.py will."""
import argparse
import os
import subprocess
import sys

import numpy as np
import pytest

from streams import Stream
from streams.cli import add_stream_commands
from streams.inspect import list_streams, watch_stream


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
