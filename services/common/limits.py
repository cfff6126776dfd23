"""Bounds of the contract that more than one service checks (the bus messages' comments state them too)."""

from __future__ import annotations

MAX_ANCHORS_PER_SPACE = 10_000  # live anchors a space holds at most, whatever its quota says
MAX_ANCHOR_PAYLOAD_BYTES = 4096  # an anchor's application payload
MAX_ANCHOR_ATTRIBUTES = 32
MAX_ANCHOR_ATTRIBUTE_CHARS = 256
# No coordinate of a local or global frame is farther out: finite ones beyond overflow the squares and sums of
# the graph, the matcher and the selector's fusion before anything could notice
MAX_COORDINATE_M = 1e5
MAX_SIGMA_M = 1e3  # an uncertainty a message may state
MAX_SIGMA_DEG = 180.0
