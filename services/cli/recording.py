"""Recorded bus traffic: samples (key expression, payload) with the time they were heard, in one file.

Format: ``ARCREC1\\n``, then per sample: f8 seconds since the first sample, u2 key length, key (UTF-8), u4 payload
length, payload (little-endian). What ``arcoord bench coordination --record`` writes and ``arcoord bench
globalmap`` replays: a space's keyframes and engine poses, pixel-free by construction.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from arcoord.common.errors import ArcoordError

MAGIC = b"ARCREC1\n"
_HEAD = struct.Struct("<dH")
_LEN = struct.Struct("<I")


class RecordingWriter:
    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("wb")
        self._file.write(MAGIC)
        self._lock = threading.Lock()
        self._t0: float | None = None

    def write(self, key: str, payload: bytes) -> None:
        now = time.monotonic()
        with self._lock:
            if self._t0 is None:
                self._t0 = now
            k = key.encode()
            self._file.write(_HEAD.pack(now - self._t0, len(k)) + k + _LEN.pack(len(payload)) + payload)

    def close(self) -> None:
        with self._lock:
            self._file.close()


def read_recording(path: Path) -> Iterator[tuple[float, str, bytes]]:
    """(seconds, key, payload) of every sample, in order."""
    with Path(path).open("rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise ArcoordError(f"{path} is not a recording of arcoord bus samples")
        while True:
            head = f.read(_HEAD.size)
            if not head:
                return
            t, n = _HEAD.unpack(head)
            key = f.read(n).decode()
            (size,) = _LEN.unpack(f.read(_LEN.size))
            yield t, key, f.read(size)
