"""A device clock as seen from the server: offset and drift from ping exchanges, minimum round-trip filtered.

Each exchange gives a triple: the server sends a ping at ``server_send_ns``, the device stamps it with
its clock (``device_ns``) and answers, the server receives the answer at ``server_recv_ns``. The device
stamped somewhere between the two server stamps, so every exchange bounds the offset at that time:
``device_ns - server_recv_ns <= offset <= device_ns - server_send_ns``, a hard bound whatever the delays
of the two legs (queueing makes a leg long, never negative). The exchange with the smallest round trip
of each window bounds it tightest, so those are kept, and the line
``offset(server_ns) = offset0 + drift * (server_ns - reference)`` that stays inside all their bounds
with the widest margin is taken (a three-variable linear programme; the convex-hull method of clock
synchronisation). Unlike a least-squares fit of the midpoints it has no outliers to reject: a slow leg
only widens an interval, and one slow direction does not bias the line. Pure: stamps in, estimates out.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog


@dataclass(frozen=True)
class ClockSample:
    server_send_ns: int
    device_ns: int
    server_recv_ns: int

    @property
    def rtt_ns(self) -> int:
        return self.server_recv_ns - self.server_send_ns

    @property
    def server_mid_ns(self) -> int:
        return (self.server_send_ns + self.server_recv_ns) // 2


class ClockModel:
    """Maps one device's clock to the server's and back; ``ready`` once one exchange was added.

    ``offset_ns`` is device minus server clock at the newest exchange; ``drift_ppm`` is how much faster
    the device clock runs (positive: it gains on the server). Drift is fitted once the kept windows span
    ``min_drift_span_ns``; before that it is 0 and the offset is that of the best exchange.
    """

    def __init__(
        self,
        window_ns: int = 1_000_000_000,
        max_windows: int = 120,
        min_drift_span_ns: int = 2_000_000_000,
        max_drift_ppm: float = 500.0,
        max_rtt_ns: int = 2_000_000_000,
    ):
        self.window_ns = int(window_ns)
        self.max_windows = int(max_windows)
        self.min_drift_span_ns = int(min_drift_span_ns)
        self.max_drift_ppm = float(max_drift_ppm)
        self.max_rtt_ns = int(max_rtt_ns)
        self._windows: OrderedDict[int, ClockSample] = OrderedDict()
        self.samples_added = 0
        self._ref_ns = 0  # server time the fit is relative to
        self._offset0 = 0.0  # device - server at _ref_ns
        self._drift = 0.0  # d(offset)/d(server time)
        self._newest_mid_ns = 0

    # -------------------------------------------------------------------------------------- input

    def add(self, server_send_ns: int, device_ns: int, server_recv_ns: int) -> bool:
        """Add one exchange; False (ignored) if its stamps are inconsistent or its round trip too long."""
        sample = ClockSample(int(server_send_ns), int(device_ns), int(server_recv_ns))
        if not 0 <= sample.rtt_ns <= self.max_rtt_ns:
            return False
        index = sample.server_send_ns // self.window_ns
        best = self._windows.get(index)
        self.samples_added += 1
        self._newest_mid_ns = max(self._newest_mid_ns, sample.server_mid_ns)
        if best is None or sample.rtt_ns < best.rtt_ns:  # only a tighter bound changes the fit
            self._windows[index] = sample
            self._windows = OrderedDict(sorted(self._windows.items()))
            while len(self._windows) > self.max_windows:
                self._windows.popitem(last=False)
            self._fit()
        return True

    def _fit(self) -> None:
        kept = list(self._windows.values())
        mids = np.array([s.server_mid_ns for s in kept], dtype=np.int64)
        self._ref_ns = int(mids[-1])
        x = (mids - self._ref_ns).astype(np.float64)
        y = np.array([s.device_ns - s.server_mid_ns for s in kept], dtype=np.float64)
        rtt = np.array([s.rtt_ns for s in kept], dtype=np.float64)
        if len(kept) < 3 or mids[-1] - mids[0] < self.min_drift_span_ns:
            best = int(np.argmin(rtt))
            self._offset0, self._drift = float(y[best]), 0.0
            return
        offset0_ns, drift_ppm = _widest_margin_line(x, y, rtt, self.max_drift_ppm)
        self._offset0, self._drift = offset0_ns, drift_ppm * 1e-6

    # -------------------------------------------------------------------------------------- output

    @property
    def ready(self) -> bool:
        return bool(self._windows)

    @property
    def offset_ns(self) -> int:
        """Device minus server clock at the newest exchange (0 before any)."""
        return int(round(self._offset_at(self._newest_mid_ns))) if self.ready else 0

    @property
    def drift_ppm(self) -> float:
        return self._drift * 1e6

    @property
    def rtt_ns(self) -> int:
        """The smallest round trip of the kept exchanges (0 before any)."""
        return min(s.rtt_ns for s in self._windows.values()) if self.ready else 0

    def _offset_at(self, server_ns: int) -> float:
        return self._offset0 + self._drift * float(int(server_ns) - self._ref_ns)

    def to_device(self, server_ns: int) -> int:
        return int(server_ns) + int(round(self._offset_at(server_ns)))

    def to_server(self, device_ns: int) -> int:
        """The server time of a device stamp: solves device = server + offset(server)."""
        # device - ref = (server - ref) * (1 + drift) + offset0
        delta = float(int(device_ns) - self._ref_ns) - self._offset0
        return self._ref_ns + int(round(delta / (1.0 + self._drift)))


def _widest_margin_line(
    x_ns: np.ndarray, mid_offset_ns: np.ndarray, rtt_ns: np.ndarray, limit_ppm: float
) -> tuple[float, float]:
    """(offset at x=0 in ns, drift in ppm) of the line inside every ``mid_offset +- rtt/2`` with the widest margin.

    Solved in seconds and microseconds (so the slope is in ppm) around the median offset, for
    conditioning. Inconsistent bounds (a device clock that jumped) still give the line that violates
    them least, since the margin may go negative.
    """
    x_s = x_ns / 1e9
    y0 = float(np.median(mid_offset_ns))
    y_us = (mid_offset_ns - y0) / 1e3
    half_us = rtt_ns / 2e3
    ones = np.ones_like(x_s)
    # variables (offset0_us, drift_ppm, margin_us); maximise the margin
    upper = np.column_stack([ones, x_s, ones])  # line + margin <= y + half
    lower = np.column_stack([-ones, -x_s, ones])  # -(line) + margin <= -(y - half)
    result = linprog(
        c=[0.0, 0.0, -1.0],
        A_ub=np.vstack([upper, lower]),
        b_ub=np.concatenate([y_us + half_us, -(y_us - half_us)]),
        bounds=[(None, None), (-limit_ppm, limit_ppm), (None, float(half_us.max()))],
        method="highs",
    )
    if result.status != 0:  # not expected: the programme is always feasible and bounded
        best = int(np.argmin(rtt_ns))
        return float(mid_offset_ns[best]), 0.0
    offset0_us, drift_ppm, _ = result.x
    return y0 + float(offset0_us) * 1e3, float(drift_ppm)
