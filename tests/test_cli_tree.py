"""The installed ``rtfa`` console script carries every command the README documents."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

COMMANDS = ["run", "up", "down", "status", "service", "config", "stream", "telemetry", "relay",
            "ctl", "reproduce"]


def rtfa_command() -> list[str]:
    script = Path(sys.executable).with_name("rtfa")
    if script.exists():
        return [str(script)]
    found = shutil.which("rtfa")
    if found is None:
        pytest.fail("the rtfa console script is not installed next to this Python or on PATH")
    return [found]


def test_top_level_help_lists_every_command():
    out = subprocess.run([*rtfa_command(), "--help"], capture_output=True, text=True, check=True)
    listed = out.stdout.split("{", 1)[1].split("}", 1)[0].split(",")
    assert listed == COMMANDS


@pytest.mark.parametrize("command", COMMANDS)
def test_each_command_has_help(command):
    out = subprocess.run([*rtfa_command(), command, "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f"usage: rtfa {command}")


def test_unknown_command_is_refused_with_its_name():
    out = subprocess.run([*rtfa_command(), "frobnicate"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "frobnicate" in out.stderr


def test_a_reader_that_leaves_early_ends_the_command_quietly():
    # `rtfa config dump | head -0`: the pipe is closed before the command writes
    dump = subprocess.Popen([*rtfa_command(), "config", "dump"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    dump.stdout.close()
    stderr = dump.stderr.read().decode()
    assert dump.wait(timeout=30) == 141
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr
