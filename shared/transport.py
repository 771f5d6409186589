"""A thin transport layer over Eclipse Zenoh, with the same interface as the in-memory twin.

Services use :func:`open_transport` (a context manager) and these operations only:

* ``publisher(key, congestion)`` declared once, then ``put(payload, attachment)``;
* ``subscribe(key_expr, channel, capacity)``: samples are handed to a bounded :class:`~shared.channels.Channel`
  (``fifo`` or ``ring`` = latest wins) that the service's loop reads; nothing heavy runs in Zenoh's callbacks;
* ``liveliness_token(key)`` and ``liveliness_watch(key_expr)`` (the set of live tokens, kept current);
* ``queryable(key, handler)`` and ``get(key, timeout_s)``.

Multicast scouting is always off and endpoints are always explicit. Sessions must be closed (a session left open
hangs interpreter shutdown): use ``with open_transport(cfg) as t:``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

from shared.channels import Channel, ChannelClosed, ChannelKind
from shared.config import TransportConfig

log = logging.getLogger(__name__)

Congestion = Literal["block", "drop"]
QueryHandler = Callable[[str, str], bytes | None]
"""A queryable's handler: ``(key, parameters) -> reply payload`` (None sends no reply)."""

__all__ = [
    "ChannelClosed",
    "Congestion",
    "LivelinessWatch",
    "Publisher",
    "QueryHandler",
    "Sample",
    "Subscription",
    "Transport",
    "TransportError",
    "ZenohTransport",
    "open_router",
    "open_transport",
    "router_locators",
    "zenoh_config",
]


class TransportError(RuntimeError):
    """The transport could not be opened or an operation failed."""


@dataclass(frozen=True)
class Sample:
    """One received message."""

    key: str
    payload: bytes
    attachment: bytes | None
    received_ns: int


class Publisher(ABC):
    """A publisher declared once on one key."""

    key: str

    @abstractmethod
    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish one payload."""

    @abstractmethod
    def has_subscribers(self) -> bool:
        """True when at least one subscriber matches the key."""

    @abstractmethod
    def close(self) -> None:
        """Undeclare the publisher."""


class Subscription:
    """Samples of one key expression, delivered through a bounded channel.

    Attributes:
        key_expr: the subscribed key expression.
        channel: the bounded channel; ``dropped`` counts samples lost to its capacity.
    """

    def __init__(self, key_expr: str, kind: ChannelKind, capacity: int) -> None:
        self.key_expr = key_expr
        self.channel: Channel[Sample] = Channel(kind, capacity)
        self._undeclare: Callable[[], None] | None = None
        self._wake: threading.Event | None = None

    def _deliver(self, sample: Sample) -> None:
        self.channel.put(sample)
        wake = self._wake
        if wake is not None:
            wake.set()

    def wake_on_arrival(self, event: threading.Event | None) -> None:
        """Set ``event`` whenever a sample arrives (after it is queued), so one thread can wait on many
        subscriptions at once instead of polling them; None stops it."""
        self._wake = event

    def recv(self, timeout_s: float | None = None) -> Sample | None:
        """Next sample, None on timeout. Raises :class:`ChannelClosed` once closed and empty."""
        return self.channel.recv(timeout_s)

    def try_recv(self) -> Sample | None:
        """Next sample if one is queued."""
        return self.channel.try_recv()

    def drain(self) -> list[Sample]:
        """Every queued sample."""
        return self.channel.drain()

    @property
    def dropped(self) -> int:
        """Samples dropped because the channel was full."""
        return self.channel.dropped

    @property
    def received(self) -> int:
        """Samples delivered to the channel (kept or dropped)."""
        return self.channel.received

    def close(self) -> None:
        """Undeclare the subscriber and close the channel."""
        if self._undeclare is not None:
            undeclare, self._undeclare = self._undeclare, None
            try:
                undeclare()
            except Exception as exc:  # the session may already be closed
                log.debug("undeclare of %s failed: %s", self.key_expr, exc)
        self.channel.close()


class LivelinessWatch:
    """The set of live liveliness tokens under a key expression, kept current from join/leave events."""

    def __init__(self, key_expr: str) -> None:
        self.key_expr = key_expr
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self.version = 0
        self._undeclare: Callable[[], None] | None = None
        self._wake: threading.Event | None = None

    def _update(self, key: str, alive: bool) -> None:
        with self._cond:
            before = key in self._alive
            if alive:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            changed = before != alive
            if changed:
                self.version += 1
                self._cond.notify_all()
        wake = self._wake
        if changed and wake is not None:
            wake.set()

    def wake_on_change(self, event: threading.Event | None) -> None:
        """Set ``event`` whenever the set of live tokens changes (after ``version`` moved); None stops it."""
        self._wake = event

    def alive(self) -> set[str]:
        """Keys of the tokens that are alive now."""
        with self._cond:
            return set(self._alive)

    def wait_change(self, version: int, timeout_s: float) -> int:
        """Wait until the watch's version differs from ``version``; returns the current version."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.version == version:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            return self.version

    def close(self) -> None:
        """Stop watching."""
        if self._undeclare is not None:
            undeclare, self._undeclare = self._undeclare, None
            try:
                undeclare()
            except Exception as exc:
                log.debug("undeclare of liveliness watch %s failed: %s", self.key_expr, exc)


class Closeable(ABC):
    """Something declared on a transport that must be undeclared."""

    @abstractmethod
    def close(self) -> None:
        """Undeclare it."""


class Transport(ABC):
    """The operations every service uses; implemented over Zenoh and in memory."""

    @abstractmethod
    def publisher(self, key: str, congestion: Congestion = "block") -> Publisher:
        """Declare a publisher on ``key`` with an explicit congestion control."""

    @abstractmethod
    def subscribe(self, key_expr: str, channel: ChannelKind = "fifo", capacity: int = 64) -> Subscription:
        """Subscribe to ``key_expr``; samples go to a bounded channel of the given kind."""

    @abstractmethod
    def liveliness_token(self, key: str) -> Closeable:
        """Declare a liveliness token; closing it (or the process dying) removes it."""

    @abstractmethod
    def liveliness_watch(self, key_expr: str) -> LivelinessWatch:
        """Track the live tokens under ``key_expr``, starting from those alive now."""

    @abstractmethod
    def queryable(self, key: str, handler: QueryHandler) -> Closeable:
        """Answer queries on ``key``; ``handler`` must be quick (it runs on the transport's thread)."""

    @abstractmethod
    def get(self, key: str, timeout_s: float = 2.0) -> list[bytes]:
        """Query ``key`` and return the reply payloads."""

    @abstractmethod
    def liveliness_get(self, key_expr: str, timeout_s: float = 2.0) -> set[str]:
        """Keys of the tokens the router (or bus) reports alive now under ``key_expr`` (a one-off query).

        A session whose link was dropped gets no reply (an empty set) until it has reconnected and redeclared
        its tokens, which is how a resumed process tells that the rest of the site sees it again.
        """

    @abstractmethod
    def close(self) -> None:
        """Close the transport and everything declared on it."""

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


DATA_QUEUE_BATCHES = 16
"""Batches (64 KiB each) a link's data queue holds before drop congestion drops: 1 MiB (Zenoh allows 1-16)."""
CLIENT_DROP_WAIT_US = 50_000
"""How long a client or peer waits for room in a full queue before dropping a drop-congestion message, µs."""


def zenoh_config(cfg: TransportConfig) -> Any:
    """Build a ``zenoh.Config`` from our config: explicit endpoints, multicast scouting off."""
    import zenoh

    conf = zenoh.Config()

    def put(path: str, value: Any) -> None:
        conf.insert_json5(path, json.dumps(value))

    put("mode", cfg.mode)
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", cfg.mode != "client")
    put("scouting/delay", 0)
    if cfg.connect:
        put("connect/endpoints", cfg.connect)
    if cfg.listen:
        put("listen/endpoints", cfg.listen)
    put("transport/link/tx/lease", cfg.lease_ms)
    put("transport/link/rx/max_message_size", cfg.max_message_size_bytes)
    put("transport/shared_memory/enabled", cfg.shared_memory)
    # Drop congestion without losing frames to a scheduling hiccup: each link's data queue holds most of a large
    # frame (16 batches of 64 KiB), and a client waits up to CLIENT_DROP_WAIT_US for room before dropping (only a
    # stalled router makes it wait). The router keeps Zenoh's 1 ms: it must never hold up every link behind one
    # stopped consumer; it allocates its queues up front (a lazily allocated queue made the first large frame on a
    # new link miss that 1 ms and be dropped).
    put("transport/link/tx/queue/size/data", DATA_QUEUE_BATCHES)
    if cfg.mode != "router":
        put("transport/link/tx/queue/congestion_control/drop/wait_before_drop", CLIENT_DROP_WAIT_US)
    else:
        put("transport/link/tx/queue/allocation/mode", "init")
    if cfg.mode == "router":
        put("adminspace/enabled", True)
        put("adminspace/permissions/read", True)
    if cfg.tls_root_ca is not None:
        put("transport/link/tls/root_ca_certificate", str(cfg.tls_root_ca))
    if cfg.tls_cert is not None and cfg.tls_key is not None:
        put("transport/link/tls/enable_mtls", True)
        put("transport/link/tls/connect_certificate", str(cfg.tls_cert))
        put("transport/link/tls/connect_private_key", str(cfg.tls_key))
    return conf


def _now_ns() -> int:
    return time.time_ns()


class _ZenohPublisher(Publisher):
    def __init__(self, pub: Any, key: str) -> None:
        self._pub = pub
        self.key = key

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        if attachment is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=attachment)

    def has_subscribers(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception as exc:
            log.debug("publisher undeclare failed: %s", exc)


class _Undeclarer(Closeable):
    def __init__(self, obj: Any) -> None:
        self._obj: Any | None = obj

    def close(self) -> None:
        if self._obj is not None:
            obj, self._obj = self._obj, None
            try:
                obj.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %s", exc)


class ZenohTransport(Transport):
    """:class:`Transport` over a Zenoh session (client, peer or router mode)."""

    def __init__(self, session: Any) -> None:
        self._session = session
        self._declared: list[Closeable | Subscription | LivelinessWatch | Publisher] = []
        self._lock = threading.Lock()
        self._closed = False

    @property
    def session(self) -> Any:
        """The underlying ``zenoh.Session``."""
        return self._session

    def _track(self, obj: Any) -> Any:
        with self._lock:
            self._declared.append(obj)
        return obj

    def publisher(self, key: str, congestion: Congestion = "block") -> Publisher:
        import zenoh

        if congestion not in ("block", "drop"):
            raise ValueError(f"congestion must be 'block' or 'drop', got {congestion!r}")
        cc = zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
        pub = self._session.declare_publisher(key, congestion_control=cc)
        return self._track(_ZenohPublisher(pub, key))

    def subscribe(self, key_expr: str, channel: ChannelKind = "fifo", capacity: int = 64) -> Subscription:
        sub = Subscription(key_expr, channel, capacity)

        def on_sample(s: Any) -> None:
            att = s.attachment
            sub._deliver(
                Sample(
                    str(s.key_expr),
                    s.payload.to_bytes(),
                    att.to_bytes() if att is not None else None,
                    _now_ns(),
                )
            )

        zsub = self._session.declare_subscriber(key_expr, on_sample)
        sub._undeclare = zsub.undeclare
        return self._track(sub)

    def liveliness_token(self, key: str) -> Closeable:
        token = self._session.liveliness().declare_token(key)
        return self._track(_Undeclarer(token))

    def liveliness_watch(self, key_expr: str) -> LivelinessWatch:
        import zenoh

        watch = LivelinessWatch(key_expr)

        def on_sample(s: Any) -> None:
            watch._update(str(s.key_expr), s.kind == zenoh.SampleKind.PUT)

        zsub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        watch._undeclare = zsub.undeclare
        return self._track(watch)

    def queryable(self, key: str, handler: QueryHandler) -> Closeable:
        def on_query(q: Any) -> None:
            try:
                reply = handler(str(q.key_expr), str(q.parameters))
            except Exception:
                log.exception("queryable %s handler failed", key)
                return
            if reply is not None:
                q.reply(key, reply)

        zq = self._session.declare_queryable(key, on_query)
        return self._track(_Undeclarer(zq))

    def get(self, key: str, timeout_s: float = 2.0) -> list[bytes]:
        out = []
        for reply in self._session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
        return out

    def liveliness_get(self, key_expr: str, timeout_s: float = 2.0) -> set[str]:
        keys = set()
        for reply in self._session.liveliness().get(key_expr, timeout=timeout_s):
            if reply.ok is not None:
                keys.add(str(reply.ok.key_expr))
        return keys

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            declared, self._declared = self._declared, []
        for obj in reversed(declared):
            obj.close()
        try:
            self._session.close()
        except Exception as exc:
            log.debug("session close failed: %s", exc)


def _open_session(cfg: TransportConfig) -> Any:
    import zenoh

    conf = zenoh_config(cfg)
    deadline = time.monotonic() + cfg.connect_timeout_ms / 1000.0
    attempt = 0
    while True:
        attempt += 1
        try:
            return zenoh.open(conf)
        except Exception as exc:  # zenoh.ZError: router not up yet, endpoint busy
            if cfg.connect_timeout_ms and time.monotonic() >= deadline:
                raise TransportError(
                    f"cannot open a Zenoh {cfg.mode} session (connect={cfg.connect}, listen={cfg.listen}) "
                    f"after {attempt} attempts: {exc}"
                ) from exc
            log.info("zenoh open failed (attempt %d): %s; retrying", attempt, exc)
            time.sleep(cfg.connect_retry_ms / 1000.0)
            conf = zenoh_config(cfg)


_log_initialised = False


def _init_zenoh_logging() -> None:
    global _log_initialised
    if not _log_initialised:
        import zenoh

        zenoh.init_log_from_env_or("error")
        _log_initialised = True


@contextmanager
def open_transport(cfg: TransportConfig) -> Iterator[ZenohTransport]:
    """Open a Zenoh session per ``cfg`` (retrying until ``connect_timeout_ms``) and close it on exit.

    Raises:
        TransportError: when no session could be opened in time.
    """
    _init_zenoh_logging()
    transport = ZenohTransport(_open_session(cfg))
    try:
        yield transport
    finally:
        transport.close()


def router_locators(transport: ZenohTransport, timeout_s: float = 2.0) -> list[str]:
    """The endpoints a router session actually listens on (a ``:0`` port resolved), from the admin space."""
    zid = str(transport.session.zid())
    for payload in transport.get(f"@/{zid}/router", timeout_s):
        data = json.loads(payload)
        locators = data.get("locators", [])
        if locators:
            return [str(x) for x in locators]
    raise TransportError("the router's admin space did not report its locators")


@contextmanager
def open_router(listen: list[str], connect: list[str] | None = None) -> Iterator[ZenohTransport]:
    """Run a Zenoh router in this process (the embedded default); yields its transport.

    Args:
        listen: endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]`` (port 0 picks a free port; see
            :func:`router_locators`).
        connect: other routers to link with (router-to-router between buildings).
    """
    cfg = TransportConfig(mode="router", listen=listen, connect=connect or [], connect_timeout_ms=2000)
    with open_transport(cfg) as t:
        yield t
