"""Time models of the readers (pure): the IMU counter clock, the GPS UTC offset, transmission times."""

from __future__ import annotations

import numpy as np
import pytest

from devices.sparkfun_6dof import AsciiParser, encode_ascii
from services.common.reader import byte_time_ns
from services.gps_reader.timing import GpsClock
from services.imu_reader.clock import CounterClock, HostStamps

T0 = 1_767_225_600_000_000_000


def simulate(rate_hz: float, n: int, seed: int, start_count: int = 65000, drop_every: int = 0,
             spike_p: float = 0.02):
    """A device at ``rate_hz`` (its own crystal) seen through a jittery serial link."""
    rng = np.random.default_rng(seed)
    period = 1e9 / rate_hz
    k = np.arange(n)
    keep = np.ones(n, bool)
    if drop_every:
        keep[drop_every::drop_every] = False
    t_true = T0 + k * period
    delay = 1e6 + rng.exponential(1.5e6, n) + (rng.random(n) < spike_p) * rng.uniform(5e6, 40e6, n)
    t_rx = (t_true + delay).astype(np.int64)
    counts = (start_count + k) % 65536
    return counts[keep], t_rx[keep], t_true[keep], int((~keep).sum())


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_counter_clock_removes_serial_jitter(seed):
    counts, t_rx, t_true, n_dropped = simulate(100.37, 6000, seed, drop_every=997)
    clock = CounterClock()
    stamps = [clock.update(int(c), int(t)) for c, t in zip(counts, t_rx)]
    t_ns = np.array([s.t_ns for s in stamps], float)
    err = (t_ns - t_true)[1000:]  # after the first 10 s
    rx_err = (t_rx - t_true)[1000:]
    # the constant part (the link's minimum delay) cannot be known; the jitter can be removed
    assert np.ptp(err - np.median(err)) < 1e6
    assert np.std(rx_err) > 3 * np.std(err)
    assert clock.rate_hz == pytest.approx(100.37, rel=1e-4)
    assert clock.dropped == n_dropped and clock.resets == 0
    assert stamps[-1].n - stamps[0].n == 5999  # unwrapped across 65536 (started at 65000)
    assert all(s.fitted for s in stamps[20:])


def test_counter_clock_long_silence_with_hidden_wraps_and_restart():
    counts, t_rx, _, _ = simulate(100.0, 3000, 4, spike_p=0.0)
    clock = CounterClock()
    for c, t in zip(counts, t_rx):
        clock.update(int(c), int(t))
    # 20 minutes of silence (120 000 samples, almost two wraps), then the device continues
    gap = 120_000
    later = clock.update(int((counts[-1] + gap) % 65536), int(t_rx[-1] + gap * 1e7))
    assert later.dropped == gap - 1 and clock.resets == 0
    # the device restarts: its counter starts again at 0; the model restarts once three frames agree
    restart = [clock.update(k, int(t_rx[-1] + (gap + 5 + k) * 1e7)) for k in range(3)]
    assert restart[:2] == [None, None] and restart[2].n == 2 and clock.resets == 1 and clock.outliers == 0


@pytest.mark.parametrize("step_s", [3600.0, 120.0, -120.0])
def test_imu_stamps_follow_a_host_clock_step_at_once(step_s):
    """The host clock stepped (set from GPS, a time service) while the monotonic clock ran on: the
    model, fitted on the monotonic clock, neither restarts nor takes the step for lost samples (an
    hour ahead on the host clock alone reads as five hidden wraps, 327680 samples), and the stamps
    follow the host clock from the next frame on."""
    counts, t_rx, t_true, _ = simulate(100.0, 6000, 5)
    mono_base = 123_000_000_000
    step, at = int(step_s * 1e9), 3000
    stamps, out = HostStamps(), []
    for k, (c, t) in enumerate(zip(counts, t_rx)):
        host = int(t) + (step if k >= at else 0)
        stamps.observe(host, int(t) - T0 + mono_base)
        out.append(stamps.update(int(c), host))
    clock = stamps.clock
    assert clock.resets == 0 and clock.dropped == 0 and clock.outliers == 0 and stamps.steps == 1
    t_ns = np.array([s.t_ns for s in out], float) - (np.arange(len(out)) >= at) * step
    err = (t_ns - t_true)[1000:]
    assert np.ptp(err - np.median(err)) < 1e6      # across the step as before it
    # read in chunks of five frames, the pair a little after each chunk's receive time, and the step
    # between the two for the chunk at the step: that chunk is on the old clock
    stamps, out = HostStamps(), []
    for k, (c, t) in enumerate(zip(counts, t_rx)):
        host = int(t) + (step if k >= at else 0)
        if k % 5 == 0:
            pair_host = int(t) + 50_000 + (step if k + 5 >= at else 0)   # chunk 2995-2999: stepped after it
            stamps.observe(pair_host, int(t) + 50_000 - T0 + mono_base, host)
        out.append(stamps.update(int(c), host))
    assert stamps.clock.resets == 0 and stamps.clock.dropped == 0 and stamps.clock.outliers == 0
    t_ns = np.array([s.t_ns for s in out], float) - (np.arange(len(out)) >= at) * step
    assert np.ptp((t_ns - t_true)[1000:] - np.median((t_ns - t_true)[1000:])) < 1e6
    host_only = CounterClock()
    for k, (c, t) in enumerate(zip(counts, t_rx)):
        host_only.update(int(c), int(t) + (step if k >= at else 0))
    assert host_only.resets + host_only.dropped > 0        # what fitting on the host clock made of it


def test_counter_clock_survives_stall_then_burst():
    counts, t_rx, _, _ = simulate(100.0, 3000, 5, spike_p=0.0)
    t_rx = t_rx.copy()
    # a 1.2 s Bluetooth stall: frames 2000..2119 arrive in a burst at 2 ms spacing after it
    stall_end = t_rx[2000] + 1_200_000_000
    t_rx[2000:2120] = np.maximum(t_rx[2000:2120], stall_end + np.arange(120) * 2_000_000)
    clock = CounterClock()
    stamps = [clock.update(int(c), int(t)) for c, t in zip(counts, t_rx)]
    assert clock.resets == 0
    steps = np.diff([s.t_ns for s in stamps[1500:]])
    assert np.ptp(steps) < 1e6  # t_ns kept the device's own spacing through the burst


@pytest.mark.parametrize("k, wrong", [(1200, 100), (1200, -100), (1200, 30_000), (1200, 40_000), (0, 100),
                                      (0, 5000)])
def test_counter_clock_one_corrupted_counter_is_an_outlier(k, wrong):
    """One frame with a corrupted counter (an ASCII digit, a flipped bit) is held back and leaves
    rate, dropped and t_ns as they were; as the very first frame it does not anchor the model."""
    counts, t_rx, t_true, _ = simulate(100.0, 3000, 6, start_count=1000)
    counts = counts.copy()
    counts[k] = (counts[k] + wrong) % 65536
    clock = CounterClock()
    stamps = [clock.update(int(c), int(t)) for c, t in zip(counts, t_rx)]
    if k:
        assert stamps[k] is None and clock.outliers == 1 and clock.resets == 0
        assert clock.dropped == 1  # the frame whose counter was lost
    else:  # nothing tells yet; the frames after it agree with one another, not with it: a new start
        assert stamps[1:3] == [None, None] and clock.resets == 1 and clock.dropped == 0
    assert clock.rate_hz == pytest.approx(100.0, rel=1e-4)
    t_ns = np.array([s.t_ns for s in stamps if s is not None])
    assert np.all(np.diff(t_ns) > 0)
    kept = np.array([s is not None for s in stamps])
    err = (t_ns - t_true[kept])[1000:]
    assert np.ptp(err) < 2e6


def test_ascii_imu_with_one_corrupted_counter_digit_keeps_its_clock():
    """The ASCII parser drops the frame (frames_bad_counter), so the clock never sees it."""
    byte_ns = byte_time_ns(115200)
    parser, clock = AsciiParser(9, byte_ns), CounterClock()
    stamps = []
    for i in range(1000, 7000):
        frame = encode_ascii(1300 if i == 1200 else i, [512] * 9)
        t = T0 + (i - 1000) * 10_000_000 + len(frame) * byte_ns + 300_000
        for f in parser.feed(frame, t):
            stamps.append(clock.update(f.count, f.t_rx_ns, f.size * byte_ns))
    assert parser.bad == {"counter": 1}
    assert clock.dropped == 1 and clock.resets == 0 and clock.outliers == 0
    assert clock.rate_hz == pytest.approx(100.0, rel=1e-6)
    assert all(b.t_ns > a.t_ns for a, b in zip(stamps, stamps[1:]))


def test_counter_clock_refuses_a_rate_the_device_cannot_have():
    fast, ok = CounterClock(), CounterClock()  # the 6DOF v4 samples at 1..300 Hz
    for k in range(200):
        fast.update(k, T0 + k * 1_000_000)  # 1 kHz
        ok.update(k, T0 + k * 4_000_000)  # 250 Hz
    assert fast.rate_hz is None and ok.rate_hz == pytest.approx(250.0, rel=1e-6)


def test_counter_clock_duplicates():
    clock = CounterClock()
    assert clock.update(5, T0) is not None
    assert clock.update(5, T0 + 1000) is None
    assert clock.duplicates == 1


def test_gps_clock_tracks_minimum_latency():
    rng = np.random.default_rng(7)
    clock = GpsClock()
    offset = 123_456_789  # host clock minus GPS clock
    out = []
    for k in range(100):
        t_utc = T0 + k * 1_000_000_000
        latency = 80_000_000 + int(rng.exponential(30e6))
        out.append(clock.update(t_utc, t_utc + offset + latency, 0) - t_utc)
    assert np.ptp(out[30:]) < 5e6  # no serial or processing jitter left
    assert min(out[30:]) >= offset + 80_000_000
    assert clock.update(None, T0 + 5, 2) == T0 + 3  # no UTC time: t_rx minus transmission time


def test_gps_clock_follows_a_host_clock_step():
    clock = GpsClock()
    for k in range(40):
        clock.update(T0 + k * 10**9, T0 + k * 10**9 + 10**8)
    for k in range(40, 50):
        last = clock.update(T0 + k * 10**9, T0 + k * 10**9 + 10**8 + 60 * 10**9)  # host stepped 60 s ahead
    assert clock.resets == 1 and last == T0 + 49 * 10**9 + 10**8 + 60 * 10**9


def test_gps_clock_never_stamps_with_an_offset_the_epoch_contradicts():
    """After a host clock step, fixes are stamped with their arrival until the new offset is
    confirmed, never with the old clock; one epoch with a wrong UTC time changes nothing."""
    latency = 3 * 10**8
    clock = GpsClock()
    for k in range(16):
        t_utc = T0 + k * 10**9
        t_rx = t_utc + latency + (3600 * 10**9 if k >= 10 else 0)  # the host steps 1 h ahead at epoch 10
        assert abs(clock.update(t_utc, t_rx) - t_rx) < 10**9, k
    assert clock.resets == 1
    clock = GpsClock()
    for k in range(10):
        t_utc = T0 + k * 10**9
        reported = t_utc + (86400 * 10**9 if k == 3 else 0)  # a date one day ahead
        assert clock.update(reported, t_utc + latency) == t_utc + latency, k
    assert clock.resets == 0 and clock.offset_ns == latency


def test_byte_time():
    assert byte_time_ns(19200) == 520833 and byte_time_ns(4800) == 2083333 and byte_time_ns(115200) == 86806
