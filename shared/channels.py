"""Bounded, thread-safe channels between a transport's network thread and a service's loop.

Two policies:

* ``fifo``: first in, first out; when full, the newest item is dropped and counted (the network thread never
  blocks on a slow consumer).
* ``ring``: latest wins; when full, the oldest item is dropped and counted (a slow consumer always sees the most
  recent frames, never a backlog).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Generic, Literal, TypeVar

T = TypeVar("T")

ChannelKind = Literal["fifo", "ring"]


class ChannelClosed(Exception):
    """Raised by :meth:`Channel.recv` after :meth:`Channel.close` once the channel is empty."""


class Channel(Generic[T]):
    """A bounded channel with a drop policy and a drop counter.

    Args:
        kind: ``fifo`` (drop newest when full) or ``ring`` (drop oldest when full).
        capacity: maximum queued items, >= 1.
    """

    def __init__(self, kind: ChannelKind = "fifo", capacity: int = 64) -> None:
        if kind not in ("fifo", "ring"):
            raise ValueError(f"kind must be 'fifo' or 'ring', got {kind!r}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.kind: ChannelKind = kind
        self.capacity = capacity
        self._items: deque[T] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.dropped = 0
        self.received = 0

    def put(self, item: T) -> bool:
        """Queue an item; returns False when an item was dropped to respect the capacity."""
        with self._cond:
            if self._closed:
                return False
            self.received += 1
            kept = True
            if len(self._items) >= self.capacity:
                self.dropped += 1
                kept = False
                if self.kind == "fifo":
                    return False
                self._items.popleft()
            self._items.append(item)
            self._cond.notify()
            return kept

    def recv(self, timeout_s: float | None = None) -> T | None:
        """Wait for the next item; None on timeout.

        Raises:
            ChannelClosed: when the channel was closed and is empty.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._items:
                if self._closed:
                    raise ChannelClosed
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._items.popleft()

    def try_recv(self) -> T | None:
        """The next item if one is queued, else None (never blocks, never raises)."""
        with self._cond:
            return self._items.popleft() if self._items else None

    def drain(self) -> list[T]:
        """Take every queued item at once."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def close(self) -> None:
        """Close the channel: pending items can still be read, then ``recv`` raises ``ChannelClosed``."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
