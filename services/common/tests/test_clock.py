"""The clock model on simulated exchanges: offset and drift recovered through jittery, asymmetric delays.

(The gateway tests recover them again through real WebSocket pings.)
"""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.clock import ClockModel

T0 = 5_000_000_000_000  # server monotonic ns at the start


def exchanges(model: ClockModel, offset_ns: float, drift_ppm: float, seconds: float, interval_s: float, seed=0):
    """Feed pings every interval: each leg is 150 us plus exponential queueing (mean 400 us, heavy tail)."""
    rng = np.random.default_rng(seed)
    for i in range(int(seconds / interval_s)):
        send = T0 + int(i * interval_s * 1e9)
        up, down = 150_000 + rng.exponential(400_000, 2) * (1 + 20 * (rng.random(2) < 0.05))
        at_device = send + up
        device = at_device + offset_ns + (at_device - T0) * drift_ppm * 1e-6
        model.add(send, int(device), int(send + up + down))


def true_offset(server_ns, offset_ns, drift_ppm):
    return offset_ns + (server_ns - T0) * drift_ppm * 1e-6


@pytest.mark.parametrize("offset_ms, drift_ppm", [(250.0, 50.0), (-3_600_000.0, -80.0), (0.0, 0.0)])
def test_offset_and_drift_recovered(offset_ms, drift_ppm):
    model = ClockModel(window_ns=1_000_000_000)
    exchanges(model, offset_ms * 1e6, drift_ppm, seconds=60.0, interval_s=0.2)
    now = T0 + 60_000_000_000
    assert model.ready and model.samples_added == 300
    assert abs(model.drift_ppm - drift_ppm) < 2.0
    assert abs(model.offset_ns - true_offset(now, offset_ms * 1e6, drift_ppm)) < 100_000  # 0.1 ms
    assert 300_000 <= model.rtt_ns < 400_000


def test_to_server_and_to_device_are_inverse_and_right():
    model = ClockModel()
    exchanges(model, 250e6, 50.0, seconds=30.0, interval_s=0.2)
    server = T0 + 20_000_000_000
    device = int(server + true_offset(server, 250e6, 50.0))
    assert abs(model.to_server(device) - server) < 100_000
    assert abs(model.to_device(server) - device) < 100_000
    assert abs(model.to_server(model.to_device(server)) - server) <= 1


def test_before_the_drift_span_only_the_best_exchange_counts():
    model = ClockModel(min_drift_span_ns=2_000_000_000)
    assert not model.ready and model.offset_ns == 0 and model.rtt_ns == 0
    model.add(T0, T0 + 1_000_000 + 250_000_000, T0 + 2_000_000)  # rtt 2 ms, device stamp at the midpoint
    model.add(T0 + 100_000_000, T0 + 100_000_000 + 250_000_000 + 900_000, T0 + 100_000_000 + 5_000_000)
    assert model.ready and model.drift_ppm == 0.0
    assert model.offset_ns == 250_000_000 and model.rtt_ns == 2_000_000


def test_inconsistent_exchanges_are_ignored():
    model = ClockModel()
    assert not model.add(T0, T0, T0 - 1)  # received before sent
    assert not model.add(T0, T0, T0 + 10_000_000_000)  # a 10 s round trip
    assert not model.ready


def test_old_windows_are_forgotten_so_a_changed_drift_is_followed():
    model = ClockModel(window_ns=1_000_000_000, max_windows=30)
    rng = np.random.default_rng(3)
    device_at = lambda s: s + 1e6 + (100e-6 * min(s - T0, 60e9) - 50e-6 * max(s - T0 - 60e9, 0))  # noqa: E731
    for i in range(240):  # 120 s, a ping every 0.5 s; the drift turns from +100 to -50 ppm at 60 s
        send = T0 + int(i * 0.5e9)
        up, down = 150_000 + rng.exponential(300_000, 2)
        model.add(send, int(device_at(send + up)), int(send + up + down))
    assert len(model._windows) == 30
    assert abs(model.drift_ppm - -50.0) < 3.0


def test_drift_bounds_hold_the_truth_and_narrow_with_time():
    short, long = ClockModel(), ClockModel()
    exchanges(short, 250e6, 50.0, seconds=5.0, interval_s=0.2)
    exchanges(long, 250e6, 50.0, seconds=60.0, interval_s=0.2)
    (low5, high5), (low60, high60) = short.drift_bounds_ppm(), long.drift_bounds_ppm()
    assert low5 <= 50.0 <= high5 and low60 <= 50.0 <= high60
    assert low5 <= short.drift_ppm <= high5
    assert high60 - low60 < (high5 - low5) / 5  # twelve times the span: the bounds close in
    assert ClockModel().drift_bounds_ppm() is None


def test_a_jumped_device_clock_is_followed_from_the_jump_on():
    model = ClockModel(window_ns=1_000_000_000)
    for i in range(20):  # 10 s, the device clock steps forward by 5 ms at 5 s: no line fits all bounds
        send = T0 + int(i * 0.5e9)
        device = send + 100_000 + 1_000_000 + (5_000_000 if i >= 10 else 0)
        model.add(send, device, send + 200_000)
    assert model.clock_jumps > 0 and len(model._windows) == 5  # the windows after the jump
    assert model.offset_ns == 6_000_000 and abs(model.drift_ppm) < 1.0
    low_ppm, high_ppm = model.drift_bounds_ppm()
    assert low_ppm <= 0.0 <= high_ppm
