"""Progress bar, JSON and table formatting, the CLI registration and the executor factory."""

import argparse
import io
import json
import math
import sys

import numpy as np
import pytest

from experiments import cli, registry
from experiments.executor import LocalExecutor, make_executor
from experiments.progress import ProgressBar
from experiments.report import fmt, jsonable, write_json


def test_progress_bar_on_a_pipe_writes_ten_percent_steps_and_one_final_line():
    stream = io.StringIO()
    with ProgressBar(200, "demo", stream) as bar:
        for _ in range(200):
            bar.advance(1)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 11  # 0%, 10%, ..., 100%: the final line is not repeated
    assert "100% 200/200 frames" in lines[-1]
    assert lines[0].startswith("demo [")


def test_progress_bar_clips_and_rejects_an_empty_total():
    bar = ProgressBar(10, stream=io.StringIO())
    bar.advance(25)
    assert bar.done == 10
    with pytest.raises(ValueError, match="total"):
        ProgressBar(0)


def test_json_is_strict_and_numpy_free(tmp_path):
    data = {"a": np.float32(1.5), "b": np.arange(3), "c": float("nan"), "d": {"e": (np.int64(2), math.inf)}}
    write_json(tmp_path / "s.json", data)
    loaded = json.loads((tmp_path / "s.json").read_text())
    assert loaded == {"a": 1.5, "b": [0, 1, 2], "c": None, "d": {"e": [2, None]}}
    assert jsonable(np.bool_(True)) is True


def test_table_numbers():
    assert fmt(0.99964) == "1"  # 3 significant digits
    assert fmt(0.99964, 5) == "0.99964"
    assert fmt(1.2e-7) == "1.20e-07"
    assert fmt(None) == "—"
    assert fmt(np.int64(4400)) == "4400"


def test_add_reproduce_command_registers_every_option():
    parser = argparse.ArgumentParser(prog="rtfa")
    cli.add_reproduce_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["reproduce", "bart", "--out", "/tmp/x", "--quick", "--jobs", "2",
                              "--executor", "dask://sched:8786", "--seed", "7"])
    assert (args.name, args.out, args.quick, args.jobs, args.executor, args.seed) == \
        ("bart", "/tmp/x", True, 2, "dask://sched:8786", 7)
    assert args.func is cli.run_reproduce
    assert parser.parse_args(["reproduce", "all"]).name == "all"
    with pytest.raises(SystemExit):
        parser.parse_args(["reproduce", "nonsense"])


@pytest.mark.parametrize("argv,message", [(["--jobs", "0"], "--jobs must be >= 1"),
                                          (["--executor", "ray://x"], "--executor must be"),
                                          (["--seed", "-1"], "--seed must be >= 0")])
def test_bad_options_exit_2_with_a_message(argv, message, capsys, tmp_path):
    parser = argparse.ArgumentParser(prog="rtfa")
    cli.add_reproduce_command(parser.add_subparsers())
    args = parser.parse_args(["reproduce", "control", "--out", str(tmp_path), *argv])
    assert args.func(args) == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing was run


def test_executor_factory():
    assert make_executor(None, 3).jobs == 3
    assert make_executor("local", 1).describe() == "in-process"
    with pytest.raises(ValueError, match="jobs"):
        LocalExecutor(0)
    with pytest.raises(ValueError, match="host:port"):
        make_executor("dask://", 1)


def test_dask_executor_without_the_extra_names_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails as if not installed
    with pytest.raises(RuntimeError, match=r"rtfa\[dask\]"):
        make_executor("dask://localhost:8786")


def test_registry_lists_the_issue_experiments_and_rejects_others():
    assert registry.names() == ["control", "convergence", "bart", "rtfa", "imperfect-wfs", "noise"]
    with pytest.raises(ValueError, match="unknown experiment 'fig9'"):
        registry.get("fig9")
