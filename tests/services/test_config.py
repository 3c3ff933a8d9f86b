"""The deployment config: schema from the bench dataclasses, validation naming dotted keys."""
import subprocess
import sys
import tomllib

import pytest

from services import config as cfg
from services.cli import main


def test_default_config_is_the_papers_rtfa_loop():
    c = cfg.load()
    assert c.ao.close_at_frame == 100 and c.ao.target_strehl == 0.95 and c.ao.lag_frames == 1
    assert c.algorithm.batch_frames == 150 and c.algorithm.gain == 0.8
    assert c.algorithm.model == "RTFA" and c.camera.planets == ()
    assert c.algorithm.basis.zernike == tuple(range(38, 51))
    assert c.algorithm.basis.fourier == ((3.5, 0.0),)
    assert c.worker.channel == 4 and c.worker.close_loop_at_frame == 100
    # the bench sections are the simulator's own dataclasses
    from simulators.config import AtmosphereConfig, BenchConfig
    assert isinstance(c.atmosphere, AtmosphereConfig)
    assert isinstance(cfg.bench_config(c), BenchConfig)


def test_search_basis_has_fourteen_modes():
    from services.worker import search_basis
    assert search_basis(cfg.load()).shape == (14, 64, 64)


@pytest.mark.parametrize("override, key", [
    ("worker.chanel=5", "worker.chanel"),
    ("algorithm.basis.zernikes=[1]", "algorithm.basis.zernikes"),
    ("nosection.key=1", "nosection"),
    ("atmosphere.layers[2].sped=3", "atmosphere.layers[2].sped"),
])
def test_unknown_key_is_named(override, key):
    with pytest.raises(cfg.ConfigError) as err:
        cfg.load(overrides=[override])
    assert f"unknown config key {key}" in str(err.value)


@pytest.mark.parametrize("override, message", [
    ("algorithm.gain=\"high\"", "algorithm.gain: expected a number"),
    ("algorithm.gain=3.0", "algorithm.gain: 3.0 is above the maximum 2.0"),
    ("algorithm.method=\"XX\"", "algorithm.method: expected one of"),
    ("worker.restore_state=1", "worker.restore_state: expected true or false"),
    ("optics.camera_shape=[64]", "optics.camera_shape: expected 2 values"),
    ("atmosphere.layers[2].speed=-1", r"atmosphere.layers\[2\].speed must be >= 0"),
    ("worker.channel=3", "worker.channel: 3 is forbidden"),
    ("worker.channel=0", "worker.channel: 0 is forbidden"),
    ("sim_wfs.rate_hz=-5", "sim_wfs.rate_hz: -5.0 is below the minimum 0.0"),
    ('cpus.worker="1-"', "cpus: worker = '1-': not a cpu list"),
    ('cpus.solver="3-1"', "cpus: solver = '3-1': the range '3-1' runs backwards"),
    # a NaN passes every min/max check and makes every comparison false (a timeout that never
    # fires, a divergence limit that never trips)
    ("worker.input_timeout_s=nan", "worker.input_timeout_s: expected a finite number, got nan"),
    ("worker.estimate_rms_limit=nan", "worker.estimate_rms_limit: expected a finite number"),
    ("algorithm.gain=nan", "algorithm.gain: expected a finite number"),
    ("dm_sink.saturation_fraction=inf", "dm_sink.saturation_fraction: expected a finite number"),
    ('supervisor.services=["dm-sink", "bogus"]', r"supervisor.services: .*unknown: \['bogus'\]"),
    ('supervisor.services=["dm-sink", "dm-sink"]', "supervisor.services: .* at most once"),
])
def test_bad_values_are_named(override, message):
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.load(overrides=[override])


def test_cpu_lists_read_as_taskset_does():
    assert cfg.cpu_list("0-2,5") == {0, 1, 2, 5}
    assert cfg.cpu_list(" 3 ") == {3}
    assert cfg.load(overrides=['cpus.worker="2-3"']).cpus.worker == "2-3"


def test_precedence_defaults_file_then_overrides(tmp_path):
    path = tmp_path / "site.toml"
    path.write_text("[algorithm]\ngain = 0.5\nbatch_frames = 100\n[sim_wfs]\nrate_hz = 0\n")
    c = cfg.load(str(path), ["algorithm.gain=0.3", "atmosphere.layers[0].speed=12.5"])
    assert c.algorithm.gain == 0.3            # --set beats the file
    assert c.algorithm.batch_frames == 100    # the file beats the default
    assert c.sim_wfs.rate_hz == 0.0
    assert c.atmosphere.layers[0].speed == 12.5
    assert c.algorithm.leak == 0.0            # untouched default


def test_bad_file_is_reported(tmp_path):
    with pytest.raises(cfg.ConfigError, match="does not exist"):
        cfg.load(str(tmp_path / "missing.toml"))
    broken = tmp_path / "broken.toml"
    broken.write_text("[worker\n")
    with pytest.raises(cfg.ConfigError, match="broken.toml"):
        cfg.load(str(broken))


def test_dump_round_trips(capsys):
    c = cfg.load(overrides=["algorithm.gain=0.25", "camera.planets=[{contrast=1e-3, "
                            "separation=3.5, position_angle=270.0}]"])
    assert main(["config", "dump", "--set", "algorithm.gain=0.25", "--set",
                 "camera.planets=[{contrast=1e-3, separation=3.5, position_angle=270.0}]"]) == 0
    text = capsys.readouterr().out
    assert cfg.build(cfg.deployment_schema(), tomllib.loads(text)) == c
    assert c.camera.planets[0].offset == (0.0, 3.5)


def test_cli_reports_bad_key_with_exit_code_2(capsys):
    assert main(["config", "dump", "--set", "dm_sink.bogus=1"]) == 2
    assert "dm_sink.bogus" in capsys.readouterr().err


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_service_with_unknown_key_fails_naming_it(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[worker]\nchannel = 4\nloop_gian = 0.5\n")
    for module in ("services.worker", "services.dm_sink"):
        proc = subprocess.run([sys.executable, "-m", module, "--config", str(bad),
                               "--set", f'run.run_dir="{tmp_path}"'],
                              capture_output=True, text=True, timeout=50)
        assert proc.returncode == 2
        assert "worker.loop_gian" in proc.stderr
        assert " ERROR " in proc.stderr


def test_settings_lines_hold_every_effective_setting():
    config = cfg.load(overrides=["worker.channel=6"])
    lines = cfg.settings_lines(config)
    table = tomllib.loads(cfg.dump(config))
    sections = [k for k, v in table.items() if isinstance(v, dict)]
    assert [line.split(" ", 1)[0] for line in lines] == ["[]"] + [f"[{s}]" for s in sections]
    worker = next(line for line in lines if line.startswith("[worker] "))
    assert "channel=6" in worker.split() and all(f"{key}=" in worker for key in table["worker"])
    atmosphere = next(line for line in lines if line.startswith("[atmosphere] "))
    assert atmosphere.count("{height=") == len(table["atmosphere"]["layers"])
