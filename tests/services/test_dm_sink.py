"""dm-sink in-process on real shared memory: sum, refusal of bad frames, clip, trip."""
import numpy as np
import pytest

from services.config import ConfigError, load
from services.dm_sink import DMSink
from streams import Stream


@pytest.fixture
def sink(tmp_path, monkeypatch):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    config = load(overrides=[f'run.run_dir="{tmp_path}"', "dm.stroke_limit=1e-6",
                             "dm_sink.saturation_frames=3", "dm_sink.saturation_fraction=0.5"])
    s = DMSink(config)
    assert s.connect()
    yield s
    s.shutdown()


def combined(sink):
    return Stream.open("dm00disp").latest()[0]


def test_channels_and_combined_stream_are_created(sink):
    for i in range(12):
        ch = Stream.open(f"dm00disp{i:02d}")
        assert ch.shape == (64, 64) and ch.dtype == np.float32
    assert np.all(combined(sink) == 0)


def test_sum_of_channels_is_written_on_cnt0_change(sink):
    a = Stream.open("dm00disp04")
    b = Stream.open("dm00disp07")
    a.write(np.full((64, 64), 1e-7, np.float32))
    b.write(np.full((64, 64), 2e-7, np.float32))
    before = Stream.open("dm00disp").cnt0
    sink.step()
    np.testing.assert_allclose(combined(sink), 3e-7, rtol=1e-6)
    assert Stream.open("dm00disp").cnt0 == before + 1
    assert Stream.open("dm00disp").keywords["C04"] == a.cnt0
    sink.step()                                   # nothing changed: nothing written
    assert Stream.open("dm00disp").cnt0 == before + 1


def test_non_finite_frame_is_refused_and_last_good_kept(sink):
    ch = Stream.open("dm00disp05")
    good = np.full((64, 64), 5e-8, np.float32)
    ch.write(good)
    sink.step()
    bad = good.copy()
    bad[3, 7] = np.nan
    ch.write(bad)
    sink.step()
    assert sink.refused == 1
    np.testing.assert_array_equal(combined(sink), good)
    assert np.isfinite(combined(sink)).all()


def test_recreated_channel_with_wrong_shape_is_refused(sink):
    ch = Stream.open("dm00disp06")
    ch.write(np.full((64, 64), 1e-8, np.float32))
    sink.step()
    Stream.create("dm00disp06", (32, 32), "float32").write(np.ones((32, 32), np.float32))
    for _ in range(3):                           # checked again and again: refused once
        sink._next_inode_check = 0
        sink.step()
    assert sink.refused == 1
    np.testing.assert_allclose(combined(sink), 1e-8)


def test_clip_saturation_count_and_trip(sink):
    ch = Stream.open("dm00disp04")
    trips = Stream.open("dm00disp").keywords["TRIPCNT"]
    for k in range(3):
        frame = np.zeros((64, 64), np.float32)
        frame[:40] = 5e-6 * (k + 1)                # 62.5% of actuators beyond the stroke
        ch.write(frame)
        sink.step()
    out = combined(sink)
    assert out.max() == pytest.approx(1e-6) and out.min() == 0
    kw = Stream.open("dm00disp").keywords
    assert kw["NSAT"] == 40 * 64
    assert kw["SATFRAC"] == pytest.approx(40 / 64)
    assert kw["TRIPCNT"] == trips + 1             # three saturated updates in a row


def test_an_existing_channel_of_another_shape_is_never_replaced(tmp_path, monkeypatch):
    """A wrong [dm] shape must not wipe the flat (or another team's offsets): an error naming
    the channel, and the channel untouched."""
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    flat = Stream.create("dm00disp00", (50, 50), "float32")
    flat.write(np.full((50, 50), 3e-7, np.float32))
    sink = DMSink(load(overrides=[f'run.run_dir="{tmp_path}"']))
    with pytest.raises(ValueError, match=r"dm00disp00 exists with shape \(50, 50\).*Not replaced"):
        sink.connect()
    sink.shutdown()
    assert not flat.replaced() and np.all(flat.latest()[0] == np.float32(3e-7))


def test_a_channel_left_mid_write_is_refused_and_the_sum_goes_on(sink, capsys):
    """A writer killed between cnt0 and the flag's release: the combiner keeps that channel's
    last good frame and keeps combining the others (it used to die, or at a start leave
    dm00disp zeroed)."""
    stuck, other = Stream.open("dm00disp07"), Stream.open("dm00disp04")
    stuck.write(np.full((64, 64), 1e-7, np.float32))
    sink.step()
    stuck.header.write = 1
    stuck.header.cnt0 += 1
    for value in (2e-7, 3e-7):
        other.write(np.full((64, 64), value, np.float32))
        sink.step()
        np.testing.assert_allclose(combined(sink), 1e-7 + value, rtol=1e-6)
    assert sink.refused == 1 and capsys.readouterr().err.count("holds the write flag") == 1
    sink.shutdown()             # a restart meanwhile: the readable channels' sum, not zeros
    again = DMSink(sink.config)
    assert again.connect()
    np.testing.assert_allclose(combined(again), 3e-7, rtol=1e-6)
    assert again.refused == 1                    # 07 has no good frame in this process
    again.shutdown()


def test_a_recreated_channel_is_combined_even_at_the_same_cnt0(sink):
    old = Stream.open("dm00disp04")
    old.write(np.full((64, 64), 1e-7, np.float32))
    sink.step()
    new = Stream.create("dm00disp04", (64, 64), "float32")
    new.write(np.full((64, 64), 5e-7, np.float32))       # cnt0 1 again
    assert new.cnt0 == old.cnt0
    sink._next_inode_check = 0.0
    sink.step()
    sink.step()
    np.testing.assert_allclose(combined(sink), 5e-7, rtol=1e-6)


def test_zero_clears_only_the_rtfa_channel_never_the_ao_loops(sink):
    ao, ours = Stream.open("dm00disp03"), Stream.open("dm00disp04")
    ao.write(np.full((64, 64), 3e-7, np.float32))
    ours.write(np.full((64, 64), 1e-7, np.float32))
    sink.step()
    sink.control_zero()
    assert np.all(ours.latest()[0] == 0) and np.all(ao.latest()[0] == np.float32(3e-7))
    np.testing.assert_allclose(combined(sink), 3e-7, rtol=1e-6)
    assert sink.trips == 1
    with pytest.raises(ConfigError, match="zero_channels: 3 is not a zero-point channel"):
        load(overrides=["dm_sink.zero_channels=[4, 3]"])
    with pytest.raises(ConfigError, match="saturation_frames"):
        load(overrides=["dm_sink.saturation_frames=9223372036854775807"])
