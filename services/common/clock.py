"""A device clock as seen from the server: offset and drift from ping exchanges, minimum round-trip filtered.

Each exchange gives a triple: the server sends a ping at ``server_send_ns``, the device stamps it with
its clock (``device_ns``) and answers, the server receives the answer at ``server_recv_ns``. The device
stamp belongs to the midpoint of the two server stamps, within half the round trip; the exchange with
the smallest round trip of each window is the most exact, so only those are fitted:
``device_ns - server_ns = offset + drift * (server_ns - reference)`` (weighted least squares, one pass of
outlier rejection). Pure: stamps in, estimates out.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np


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
        if best is None or sample.rtt_ns < best.rtt_ns:
            self._windows[index] = sample
            self._windows = OrderedDict(sorted(self._windows.items()))
            while len(self._windows) > self.max_windows:
                self._windows.popitem(last=False)
        self.samples_added += 1
        self._newest_mid_ns = max(self._newest_mid_ns, sample.server_mid_ns)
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
        w = 1.0 / (rtt + 20_000.0) ** 2  # an exchange's error is at most half its round trip
        inliers = np.ones(len(kept), bool)
        for _ in range(2):
            offset0, drift = _weighted_line(x[inliers], y[inliers], w[inliers])
            residual = np.abs(y - (offset0 + drift * x))
            mad = float(np.median(residual[inliers]))
            bound = max(4.0 * 1.4826 * mad, 20_000.0)
            if np.count_nonzero(residual <= bound) < 3:
                break
            inliers = residual <= bound
        limit = self.max_drift_ppm * 1e-6
        self._offset0, self._drift = float(offset0), float(np.clip(drift, -limit, limit))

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


def _weighted_line(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """(intercept, slope) of the weighted least-squares line through (x, y)."""
    sw = w.sum()
    mx, my = (w * x).sum() / sw, (w * y).sum() / sw
    sxx = (w * (x - mx) ** 2).sum()
    if sxx <= 0.0:
        return float(my), 0.0
    slope = (w * (x - mx) * (y - my)).sum() / sxx
    return float(my - slope * mx), float(slope)
