"""The gateway recovers a device clock's offset and drift through real WebSocket ping exchanges."""

from __future__ import annotations

import time

from arcoord.common import keys
from arcoord.common.pb import bus_pb2
from arcoord.device.sdk import DeviceClient, DeviceClock
from arcoord.gateway import testing
from arcoord.gateway.testing import imu_slice, wait_until

OFFSET_NS = 250_000_000
DRIFT_PPM = 50.0
# Stated tolerances after 10 s of pings every 20 ms on loopback (round trips ~0.1-1 ms, a busy machine).
# The drift cannot be known better than the two legs' asymmetry holds still: on a shared machine it
# wandered by up to 84 us within 8 s (measured against the true clock), which no estimator tells from
# drift; 20 ppm over 10 s is 200 us. (Measured here after 5 s, 15 runs: errors p95 7.4, max 8.5 ppm; one
# clean-clone CI run under load: 26 ppm after 5 s, hence the 10 s: the error falls as 1 / the span.)
OFFSET_TOLERANCE_NS = 300_000  # 0.3 ms
DRIFT_TOLERANCE_PPM = 20.0
CAPTURE_TOLERANCE_NS = 500_000  # capture_server_ns against the true gateway time of the capture
PINGING_S = 10.0


def test_offset_and_drift_recovered_through_real_pings(gateway_bus, bus_endpoint, probe_bus, metric):
    with testing.running_gateway(
        gateway_bus, bus_endpoint, ping_fast_interval_s=0.02, ping_fast_period_s=60.0, clock_window_s=0.1
    ) as runner:
        space, device = "clock", "phone"
        record = testing.BusRecorder(probe_bus, keys.video(space, device))
        time.sleep(0.2)
        clock = DeviceClock(OFFSET_NS, DRIFT_PPM)
        reply = testing.registration_reply(runner, space, device)
        with DeviceClient(reply, clock=clock) as client:
            session = runner.gateway.device_session(space, device)
            time.sleep(PINGING_S)
            model = session.clock
            now = time.monotonic_ns()
            true_offset = clock.from_monotonic(now) - now
            assert client.stats.pings_answered >= 150
            assert abs(model.offset_ns - true_offset) < OFFSET_TOLERANCE_NS, (model.offset_ns, true_offset)
            assert abs(model.drift_ppm - DRIFT_PPM) < DRIFT_TOLERANCE_PPM, model.drift_ppm
            low_ppm, high_ppm = model.drift_bounds_ppm()  # the stamps are taken where the bounds assume
            assert low_ppm <= DRIFT_PPM <= high_ppm and low_ppm <= model.drift_ppm <= high_ppm
            assert 0 < model.rtt_ns < 20_000_000
            device_now = clock.now_ns()
            assert abs(model.to_server(device_now) - time.monotonic_ns()) < CAPTURE_TOLERANCE_NS
            # the gauges show the same, and every frame's capture_server_ns uses the model
            labels = {"space": space, "device": device}
            assert abs(metric("arcoord_gateway_clock_drift_ppm", **labels) - DRIFT_PPM) < DRIFT_TOLERANCE_PPM
            assert abs(metric("arcoord_gateway_clock_offset_ns", **labels) - true_offset) < 2 * OFFSET_TOLERANCE_NS
            capture = clock.now_ns()
            client.send_frame(0, capture, b"\x00\x00\x00\x01\x65" * 10, True, imu_slice(capture - 30_000_000))
            (payload,) = record.wait_for(keys.video(space, device), 1)
            header = bus_pb2.VideoPacket.FromString(payload).header
            assert abs(header.capture_server_ns - clock.to_monotonic(capture)) < CAPTURE_TOLERANCE_NS
        record.close()
        assert wait_until(lambda: runner.gateway.device_session(space, device) is None, 2.0)
