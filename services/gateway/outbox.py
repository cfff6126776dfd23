"""What the gateway has to send one device's WebSocket, drained by that connection's one writer task.

Three lanes, drained in this order, so a burst of anchors never delays a clock ping or a request's answer:

* control (welcome, pings, keyframe requests, close): bounded; when full a new message is refused
  (``asyncio.QueueFull``) and the caller counts it;
* results (``anchor_result``): at most one per outstanding request, which the gateway bounds, so never refused;
* state (alignment, anchors, anchors_synced): the newest message per key, in the order the keys first came.
  A device that reads slowly gets the latest state of each anchor instead of every step, and the lane holds at
  most one message per live anchor of its space: nothing a device must know is dropped.

Used from the event loop's thread only.
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict, deque


class Outbox:
    def __init__(self, control_size: int):
        self._control_size = control_size
        self._control: deque[dict] = deque()
        self._results: deque[dict] = deque()
        self._state: OrderedDict[str, dict] = OrderedDict()
        self._ready = asyncio.Event()

    def put_nowait(self, message: dict) -> None:
        """Queue a control message; ``asyncio.QueueFull`` when the control lane is full."""
        if len(self._control) >= self._control_size:
            raise asyncio.QueueFull
        self._control.append(message)
        self._ready.set()

    def put_result(self, message: dict) -> None:
        self._results.append(message)
        self._ready.set()

    def put_state(self, key: str, message: dict) -> None:
        """Queue ``message`` as the newest state of ``key``, replacing one of the same key not yet sent."""
        self._state[key] = message
        self._ready.set()

    def __len__(self) -> int:
        return len(self._control) + len(self._results) + len(self._state)

    async def get(self) -> dict:
        while True:
            if self._control:
                return self._control.popleft()
            if self._results:
                return self._results.popleft()
            if self._state:
                return self._state.popitem(last=False)[1]
            self._ready.clear()
            await self._ready.wait()
