"""The latency stages of the real-time path, measured from the per-hop trace every message carries.

A returned ``SelectedPose`` holds the whole trace of its frame: device hops on the device clock
(``capture``, ``encoded``, ``sent``, ``pose_arrived``, host = the device) and server hops on their
hosts' monotonic clocks. A stage between two hops of one host is a plain difference. The two stages
that cross between device and server (uplink, downlink) use the gateway's clock model, through
``header.capture_server_ns``: the capture instant on the gateway's clock; a device stamp ``t`` maps to
``capture_server_ns + (t - capture_stamp_ns)`` (drift is negligible over a frame's round trip:
50 ppm is 5 us per 100 ms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# (stage, from (service prefix, event), to (service prefix, event)); "engine" matches "engine:<name>".
STAGES: tuple[tuple[str, tuple[str, str], tuple[str, str]], ...] = (
    ("encode", ("device", "capture"), ("device", "encoded")),
    ("device_send", ("device", "encoded"), ("device", "sent")),
    ("uplink", ("device", "sent"), ("gateway", "reassembled")),
    ("gateway", ("gateway", "reassembled"), ("gateway", "published")),
    ("bus_gateway_decoder", ("gateway", "published"), ("decoder", "received")),
    ("decode", ("decoder", "received"), ("decoder", "published")),
    ("bus_decoder_engine", ("decoder", "published"), ("engine", "received")),
    ("engine_queue", ("engine", "received"), ("engine", "started")),
    ("engine_track", ("engine", "started"), ("engine", "published")),
    ("engine", ("engine", "received"), ("engine", "published")),
    ("bus_engine_selector", ("engine", "published"), ("selector", "received")),
    ("selector", ("selector", "received"), ("selector", "published")),
    ("bus_selector_gateway", ("selector", "published"), ("gateway", "pose_received")),
    ("gateway_downlink", ("gateway", "pose_received"), ("gateway", "pose_sent")),
    ("downlink", ("gateway", "pose_sent"), ("device", "pose_arrived")),
    ("end_to_end", ("device", "capture"), ("device", "pose_arrived")),
)
BUS_HOPS = ("bus_gateway_decoder", "bus_decoder_engine", "bus_engine_selector", "bus_selector_gateway")
_DEVICE = "device"


@dataclass(frozen=True)
class _Hop:
    service: str
    event: str
    stamp_ns: int
    host: str


def _find(hops: list[_Hop], service: str, event: str) -> _Hop | None:
    for hop in hops:
        if hop.event == event and (hop.service == service or hop.service.startswith(service + ":")):
            return hop
    return None


def stage_durations_ms(header) -> dict[str, float]:
    """Each stage's duration (ms) in one message's trace; stages whose hops are missing are left out.

    ``header`` is a bus ``Header`` (``trace``, ``capture_stamp_ns``, ``capture_server_ns``).
    """
    hops = [_Hop(h.service, h.event, int(h.stamp_ns), h.host) for h in header.trace]
    capture_dev = int(header.capture_stamp_ns)
    capture_srv = int(header.capture_server_ns)
    out: dict[str, float] = {}
    for name, (s0, e0), (s1, e1) in STAGES:
        a, b = _find(hops, s0, e0), _find(hops, s1, e1)
        if a is None or b is None:
            continue
        a_dev, b_dev = a.service == _DEVICE, b.service == _DEVICE
        if a_dev == b_dev:
            if not a_dev and a.host != b.host:
                continue  # two hosts whose clocks are not known to agree
            out[name] = (b.stamp_ns - a.stamp_ns) / 1e6
        elif capture_srv:  # one device hop: put it on the gateway's clock
            ta = capture_srv + (a.stamp_ns - capture_dev) if a_dev else a.stamp_ns
            tb = capture_srv + (b.stamp_ns - capture_dev) if b_dev else b.stamp_ns
            out[name] = (tb - ta) / 1e6
    return out


def summarise_ms(values) -> dict[str, float]:
    """n, mean, p50, p95, p99 and max of a list of milliseconds (empty dict for none)."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"n": 0}
    p50, p95, p99 = np.percentile(v, [50, 95, 99])
    return {"n": int(v.size), "mean_ms": float(v.mean()), "p50_ms": float(p50), "p95_ms": float(p95),
            "p99_ms": float(p99), "max_ms": float(v.max())}


def stage_table(headers) -> dict[str, dict[str, float]]:
    """Per stage, ``summarise_ms`` over many messages' traces (in ``STAGES`` order)."""
    samples: dict[str, list[float]] = {name: [] for name, _, _ in STAGES}
    for header in headers:
        for name, ms in stage_durations_ms(header).items():
            samples[name].append(ms)
    return {name: summarise_ms(v) for name, v in samples.items() if v}
