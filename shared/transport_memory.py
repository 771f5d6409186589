"""The in-memory twin of :class:`shared.transport.ZenohTransport`, for unit tests and single-process runs.

A :class:`MemoryBus` stands for the router; each :class:`MemoryTransport` on it stands for one session. Key
expressions follow Zenoh's rules for ``*`` (one chunk) and ``**`` (any number of chunks). Delivery is synchronous
into the subscribers' bounded channels, so the channel policies behave exactly as over Zenoh.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from shared.channels import ChannelKind
from shared.transport import (
    Closeable,
    Congestion,
    LivelinessWatch,
    Publisher,
    QueryHandler,
    Sample,
    Subscription,
    Transport,
    TransportError,
)


def key_matches(key_expr: str, key: str) -> bool:
    """True when the concrete ``key`` matches ``key_expr`` (``*`` = one chunk, ``**`` = zero or more chunks)."""
    return _match(key_expr.split("/"), key.split("/"))


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head = pattern[0]
    if head == "**":
        return any(_match(pattern[1:], chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    if head == "*" or head == chunks[0]:
        return _match(pattern[1:], chunks[1:])
    if "*" in head:
        prefix, _, suffix = head.partition("*")
        c = chunks[0]
        return (
            c.startswith(prefix)
            and c.endswith(suffix)
            and len(c) >= len(prefix) + len(suffix)
            and _match(pattern[1:], chunks[1:])
        )
    return False


class MemoryBus:
    """The shared state of in-memory transports: subscribers, tokens and queryables."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.subscribers: list[Subscription] = []
        self.tokens: dict[int, str] = {}
        self.watches: list[LivelinessWatch] = []
        self.queryables: dict[int, tuple[str, QueryHandler]] = {}
        self._next = 0

    def next_id(self) -> int:
        """A fresh handle id."""
        with self.lock:
            self._next += 1
            return self._next

    def deliver(self, key: str, payload: bytes, attachment: bytes | None) -> int:
        """Hand a sample to every matching subscriber; returns how many matched."""
        with self.lock:
            targets = [s for s in self.subscribers if key_matches(s.key_expr, key)]
        now = time.time_ns()
        for sub in targets:
            sub._deliver(Sample(key, bytes(payload), None if attachment is None else bytes(attachment), now))
        return len(targets)

    def token_changed(self, key: str, alive: bool) -> None:
        """Tell every matching watch that a token appeared or vanished."""
        with self.lock:
            watches = [w for w in self.watches if key_matches(w.key_expr, key)]
            still_alive = key in self.tokens.values()
        for w in watches:
            w._update(key, alive or still_alive)


class _MemoryPublisher(Publisher):
    def __init__(self, owner: MemoryTransport, key: str) -> None:
        self._owner = owner
        self.key = key

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        self._owner._check_open()
        self._owner.bus.deliver(self.key, payload, attachment)

    def has_subscribers(self) -> bool:
        with self._owner.bus.lock:
            return any(key_matches(s.key_expr, self.key) for s in self._owner.bus.subscribers)

    def close(self) -> None:
        pass


class _Handle(Closeable):
    def __init__(self, on_close: Any) -> None:
        self._on_close = on_close

    def close(self) -> None:
        if self._on_close is not None:
            fn, self._on_close = self._on_close, None
            fn()


class MemoryTransport(Transport):
    """:class:`shared.transport.Transport` on a :class:`MemoryBus`."""

    def __init__(self, bus: MemoryBus) -> None:
        self.bus = bus
        self._handles: list[Closeable | Subscription | LivelinessWatch] = []
        self._closed = False

    def _check_open(self) -> None:
        if self._closed:
            raise TransportError("transport is closed")

    def publisher(self, key: str, congestion: Congestion = "block") -> Publisher:
        self._check_open()
        if congestion not in ("block", "drop"):
            raise ValueError(f"congestion must be 'block' or 'drop', got {congestion!r}")
        return _MemoryPublisher(self, key)

    def subscribe(self, key_expr: str, channel: ChannelKind = "fifo", capacity: int = 64) -> Subscription:
        self._check_open()
        sub = Subscription(key_expr, channel, capacity)
        with self.bus.lock:
            self.bus.subscribers.append(sub)

        def undeclare() -> None:
            with self.bus.lock:
                if sub in self.bus.subscribers:
                    self.bus.subscribers.remove(sub)

        sub._undeclare = undeclare
        self._handles.append(sub)
        return sub

    def liveliness_token(self, key: str) -> Closeable:
        self._check_open()
        tid = self.bus.next_id()
        with self.bus.lock:
            self.bus.tokens[tid] = key
        self.bus.token_changed(key, True)

        def remove() -> None:
            with self.bus.lock:
                self.bus.tokens.pop(tid, None)
            self.bus.token_changed(key, False)

        handle = _Handle(remove)
        self._handles.append(handle)
        return handle

    def liveliness_watch(self, key_expr: str) -> LivelinessWatch:
        self._check_open()
        watch = LivelinessWatch(key_expr)
        with self.bus.lock:
            self.bus.watches.append(watch)
            alive = [k for k in self.bus.tokens.values() if key_matches(key_expr, k)]
        for k in alive:
            watch._update(k, True)

        def undeclare() -> None:
            with self.bus.lock:
                if watch in self.bus.watches:
                    self.bus.watches.remove(watch)

        watch._undeclare = undeclare
        self._handles.append(watch)
        return watch

    def queryable(self, key: str, handler: QueryHandler) -> Closeable:
        self._check_open()
        qid = self.bus.next_id()
        with self.bus.lock:
            self.bus.queryables[qid] = (key, handler)

        def remove() -> None:
            with self.bus.lock:
                self.bus.queryables.pop(qid, None)

        handle = _Handle(remove)
        self._handles.append(handle)
        return handle

    def get(self, key: str, timeout_s: float = 2.0) -> list[bytes]:
        self._check_open()
        key_path, _, params = key.partition("?")
        with self.bus.lock:
            targets = [(k, h) for k, h in self.bus.queryables.values() if key_matches(key_path, k)]
        out = []
        for k, handler in targets:
            reply = handler(k, params)
            if reply is not None:
                out.append(bytes(reply))
        return out

    def liveliness_get(self, key_expr: str, timeout_s: float = 2.0) -> set[str]:
        self._check_open()
        with self.bus.lock:
            return {k for k in self.bus.tokens.values() if key_matches(key_expr, k)}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        handles, self._handles = self._handles, []
        for h in reversed(handles):
            h.close()
