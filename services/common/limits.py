"""Bounds of the contract that more than one service checks (the bus messages' comments state them too)."""

from __future__ import annotations

MAX_ANCHORS_PER_SPACE = 10_000  # live anchors a space holds at most, whatever its quota says
MAX_ANCHOR_PAYLOAD_BYTES = 4096  # an anchor's application payload
MAX_ANCHOR_ATTRIBUTES = 32
MAX_ANCHOR_ATTRIBUTE_CHARS = 256
