"""A bounded per-sensor outgoing queue that drops the oldest message rather than grow."""

from __future__ import annotations

import asyncio
from collections import deque

from api.messages import _Msg


class Outbox:
    """Event-loop only (not thread-safe). `put` never blocks; `get` waits for a message."""

    def __init__(self, maxlen: int) -> None:
        self._items: deque[_Msg] = deque()
        self._maxlen = maxlen
        self._ready = asyncio.Event()
        self.dropped_total = 0

    def put(self, message: _Msg) -> bool:
        """Queue a message; False when the oldest one had to be dropped to make room."""
        dropped = len(self._items) >= self._maxlen
        if dropped:
            self._items.popleft()
            self.dropped_total += 1
        self._items.append(message)
        self._ready.set()
        return not dropped

    async def get(self) -> _Msg:
        while not self._items:
            self._ready.clear()
            await self._ready.wait()
        return self._items.popleft()

    def __len__(self) -> int:
        return len(self._items)
