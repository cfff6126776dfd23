"""A device clock as seen from the server: offset and drift from ping exchanges, minimum round-trip filtered.

Each exchange gives a triple: the server sends a ping at ``server_send_ns``, the device stamps it with
its clock (``device_ns``) and answers, the server receives the answer at ``server_recv_ns``. The device
stamped somewhere between the two server stamps, so every exchange bounds the offset at that time:
``device_ns - server_recv_ns <= offset <= device_ns - server_send_ns``, a hard bound whatever the delays
of the two legs (queueing makes a leg long, never negative). The exchange with the smallest round trip
of each window bounds it tightest, so those are kept. The line
``offset(server_ns) = offset0 + drift * (server_ns - reference)`` is the least-absolute-deviation fit of
their midpoints among the lines inside all their bounds (a linear programme): the bounds keep a slow leg
from pulling the line, the median-like fit keeps the extreme exchanges from setting it. (The line with
the widest margin inside the bounds, set by the few extreme exchanges alone, was measured worse on real
WebSocket pings: drift error p95 19.9 against 7.4 ppm after 5 s.) Inconsistent bounds (a device clock
that jumped) make the oldest windows go until the rest agree. Pure: stamps in, estimates out.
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
        self.clock_jumps = 0  # windows forgotten because no line fitted them with the newer ones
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

    def _kept(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept exchanges: server midpoints (ns, from the newest), midpoint offsets (ns), round trips (ns)."""
        kept = list(self._windows.values())
        mids = np.array([s.server_mid_ns for s in kept], dtype=np.int64)
        x = (mids - mids[-1]).astype(np.float64)
        y = np.array([s.device_ns - s.server_mid_ns for s in kept], dtype=np.float64)
        rtt = np.array([s.rtt_ns for s in kept], dtype=np.float64)
        return x, y, rtt

    def _fit(self) -> None:
        """Refit; if no line fits every kept bound, the device clock jumped: the oldest windows go until one does."""
        self._ref_ns = next(reversed(self._windows.values())).server_mid_ns
        while True:
            x, y, rtt = self._kept()
            if len(x) < 3 or -x[0] < self.min_drift_span_ns:
                best = int(np.argmin(rtt))
                self._offset0, self._drift = float(y[best]), 0.0
                return
            line = _bounded_median_line(x, y, rtt, self.max_drift_ppm)
            if line is not None:
                self._offset0, self._drift = line[0], line[1] * 1e-6
                return
            self._windows.popitem(last=False)
            self.clock_jumps += 1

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

    def drift_bounds_ppm(self) -> tuple[float, float] | None:
        """The lowest and highest drift any line inside every kept exchange's bounds has: all the stamps allow.

        None before the drift is fitted.
        """
        x, y, rtt = self._kept() if self.ready else (np.empty(0),) * 3
        if len(x) < 3 or -x[0] < self.min_drift_span_ns:
            return None
        return _feasible_drift_ppm(x, y, rtt, self.max_drift_ppm)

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


def _bounded_median_line(
    x_ns: np.ndarray, mid_offset_ns: np.ndarray, rtt_ns: np.ndarray, limit_ppm: float
) -> tuple[float, float] | None:
    """(offset at x=0 in ns, drift in ppm): least absolute deviations from the midpoints, inside every ``+- rtt/2``.

    None if no line lies inside every bound.

    Solved in seconds and microseconds (so the slope is in ppm) around the median offset, for conditioning.
    """
    x_s, y_us, half_us, y0 = _conditioned(x_ns, mid_offset_ns, rtt_ns)
    n = len(x_s)
    ones, eye = np.ones(n), np.eye(n)
    line = np.column_stack([ones, x_s])
    # variables (offset0_us, drift_ppm, deviation_1..n); minimise the summed deviation
    deviation = [np.hstack([line, -eye]), np.hstack([-line, -eye])]  # |y - line| <= deviation
    inside = [np.hstack([line, 0 * eye]), np.hstack([-line, 0 * eye])]  # |y - line| <= half
    bounds = [(None, None), (-limit_ppm, limit_ppm)] + [(0, None)] * n
    cost = np.concatenate([[0.0, 0.0], np.ones(n)])
    result = linprog(
        cost,
        A_ub=np.vstack(deviation + inside),
        b_ub=np.concatenate([y_us, -y_us, y_us + half_us, half_us - y_us]),
        bounds=bounds,
        method="highs",
    )
    if result.status != 0:  # infeasible: the bounds contradict each other
        return None
    return y0 + float(result.x[0]) * 1e3, float(result.x[1])


def _feasible_drift_ppm(x_ns: np.ndarray, mid_offset_ns: np.ndarray, rtt_ns: np.ndarray, limit_ppm: float):
    """(lowest, highest) drift in ppm of a line inside every ``mid_offset +- rtt/2``; None if there is none."""
    x_s, y_us, half_us, _ = _conditioned(x_ns, mid_offset_ns, rtt_ns)
    line = np.column_stack([np.ones_like(x_s), x_s])
    a_ub, b_ub = np.vstack([line, -line]), np.concatenate([y_us + half_us, half_us - y_us])
    ends = []
    for sign in (1.0, -1.0):
        result = linprog(
            [0.0, sign], A_ub=a_ub, b_ub=b_ub, bounds=[(None, None), (-limit_ppm, limit_ppm)], method="highs"
        )
        if result.status != 0:
            return None
        ends.append(float(result.x[1]))
    return ends[0], ends[1]


def _conditioned(x_ns: np.ndarray, mid_offset_ns: np.ndarray, rtt_ns: np.ndarray):
    """Seconds, microseconds around the median offset, half round trips in microseconds, and that median."""
    y0 = float(np.median(mid_offset_ns))
    return x_ns / 1e9, (mid_offset_ns - y0) / 1e3, rtt_ns / 2e3, y0
