"""One contract suite, run against the in-memory twin and a real Zenoh router on loopback."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest

from shared.channels import ChannelClosed
from shared.transport import Transport


def settle(is_zenoh: bool) -> None:
    """Give a real router time to propagate declarations."""
    if is_zenoh:
        time.sleep(0.3)


def _is_zenoh(t: Transport) -> bool:
    return type(t).__name__ == "ZenohTransport"


def test_pub_sub_roundtrip_with_attachment(transport_factory: Callable[[], Transport]) -> None:
    a, b = transport_factory(), transport_factory()
    sub = b.subscribe("spb/hq/*/points", channel="fifo", capacity=16)
    settle(_is_zenoh(a))
    pub = a.publisher("spb/hq/s1/points", congestion="block")
    for i in range(5):
        pub.put(f"frame-{i}".encode(), attachment=b"meta" if i % 2 else None)
    got = [sub.recv(timeout_s=2.0) for _ in range(5)]
    assert all(s is not None for s in got)
    assert [s.payload for s in got if s] == [f"frame-{i}".encode() for i in range(5)]
    assert [s.attachment for s in got if s] == [None, b"meta", None, b"meta", None]
    assert all(s.key == "spb/hq/s1/points" for s in got if s)
    assert sub.recv(timeout_s=0.2) is None


def test_wildcards_do_not_cross_sites(transport_factory: Callable[[], Transport]) -> None:
    a, b = transport_factory(), transport_factory()
    sub = b.subscribe("spb/hq/**")
    settle(_is_zenoh(a))
    a.publisher("spb/other/s1/points").put(b"x")
    a.publisher("spb/hq/tracks").put(b"y")
    s = sub.recv(timeout_s=2.0)
    assert s is not None and s.payload == b"y"
    assert sub.recv(timeout_s=0.3) is None


def test_ring_channel_keeps_latest_and_counts_drops(transport_factory: Callable[[], Transport]) -> None:
    a, b = transport_factory(), transport_factory()
    sub = b.subscribe("spb/hq/s1/points", channel="ring", capacity=2)
    settle(_is_zenoh(a))
    pub = a.publisher("spb/hq/s1/points")
    for i in range(10):
        pub.put(bytes([i]))
    deadline = time.monotonic() + 3.0
    while sub.received < 10 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert sub.received == 10
    assert sub.dropped == 8
    assert [s.payload for s in sub.drain()] == [bytes([8]), bytes([9])]


def test_fifo_channel_keeps_oldest_and_counts_drops(transport_factory: Callable[[], Transport]) -> None:
    a, b = transport_factory(), transport_factory()
    sub = b.subscribe("spb/hq/s1/points", channel="fifo", capacity=3)
    settle(_is_zenoh(a))
    pub = a.publisher("spb/hq/s1/points")
    for i in range(6):
        pub.put(bytes([i]))
    deadline = time.monotonic() + 3.0
    while sub.received < 6 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert sub.dropped == 3
    assert [s.payload for s in sub.drain()] == [bytes([0]), bytes([1]), bytes([2])]


def test_one_event_wakes_on_any_of_several_subscriptions(transport_factory: Callable[[], Transport]) -> None:
    """A thread can wait on many subscriptions at once: the event is set after a sample of any of them is queued."""
    a, b = transport_factory(), transport_factory()
    wake = threading.Event()
    subs = [b.subscribe(f"spb/hq/s{i}/points", channel="ring", capacity=1) for i in range(3)]
    for sub in subs:
        sub.wake_on_arrival(wake)
    settle(_is_zenoh(a))
    assert not wake.is_set()
    a.publisher("spb/hq/s2/points").put(b"x")
    assert wake.wait(2.0)
    assert subs[2].try_recv() is not None and subs[0].try_recv() is None  # set after the sample was queued
    wake.clear()
    subs[1].wake_on_arrival(None)
    a.publisher("spb/hq/s1/points").put(b"y")
    s = subs[1].recv(timeout_s=2.0)
    assert s is not None and s.payload == b"y"
    assert not wake.is_set()


def test_liveliness_change_sets_the_watch_event(transport_factory: Callable[[], Transport]) -> None:
    watcher, w1 = transport_factory(), transport_factory()
    watch = watcher.liveliness_watch("spb/@live/hq/detector/*")
    wake = threading.Event()
    watch.wake_on_change(wake)
    version = watch.version
    token = w1.liveliness_token("spb/@live/hq/detector/w1")
    assert wake.wait(3.0)
    assert watch.version != version
    wake.clear()
    token.close()
    assert wake.wait(3.0)
    assert watch.alive() == set()


def test_liveliness_join_and_leave(transport_factory: Callable[[], Transport]) -> None:
    watcher, w1, w2 = transport_factory(), transport_factory(), transport_factory()
    t1 = w1.liveliness_token("spb/@live/hq/detector/w1")
    settle(_is_zenoh(watcher))
    watch = watcher.liveliness_watch("spb/@live/hq/detector/*")
    deadline = time.monotonic() + 3.0
    while watch.alive() != {"spb/@live/hq/detector/w1"} and time.monotonic() < deadline:
        time.sleep(0.02)
    assert watch.alive() == {"spb/@live/hq/detector/w1"}, "history: a token alive before the watch is seen"
    v = watch.version
    w2.liveliness_token("spb/@live/hq/detector/w2")
    watch.wait_change(v, 3.0)
    assert watch.alive() == {"spb/@live/hq/detector/w1", "spb/@live/hq/detector/w2"}
    v = watch.version
    t1.close()
    watch.wait_change(v, 3.0)
    assert watch.alive() == {"spb/@live/hq/detector/w2"}
    v = watch.version
    w2.close()
    watch.wait_change(v, 3.0)
    assert watch.alive() == set(), "closing a transport removes its tokens"


def test_queryable_replies(transport_factory: Callable[[], Transport]) -> None:
    server, client = transport_factory(), transport_factory()
    seen = []

    def handler(key: str, params: str) -> bytes:
        seen.append(key)
        return b"snapshot:" + key.encode()

    server.queryable("spb/hq/tracks/snapshot", handler)
    settle(_is_zenoh(server))
    replies = client.get("spb/hq/tracks/snapshot", timeout_s=2.0)
    assert replies == [b"snapshot:spb/hq/tracks/snapshot"]
    assert client.get("spb/other/tracks/snapshot", timeout_s=0.5) == []


def test_publisher_matching(transport_factory: Callable[[], Transport]) -> None:
    a, b = transport_factory(), transport_factory()
    pub = a.publisher("spb/hq/tracks")
    settle(_is_zenoh(a))
    assert not pub.has_subscribers()
    b.subscribe("spb/*/tracks")
    deadline = time.monotonic() + 3.0
    while not pub.has_subscribers() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert pub.has_subscribers()


def test_closed_subscription_raises_on_recv(transport_factory: Callable[[], Transport]) -> None:
    t = transport_factory()
    sub = t.subscribe("spb/hq/tracks")
    sub.close()
    with pytest.raises(ChannelClosed):
        sub.recv(timeout_s=1.0)


def test_bad_congestion_is_rejected(transport_factory: Callable[[], Transport]) -> None:
    t = transport_factory()
    with pytest.raises(ValueError, match="congestion"):
        t.publisher("spb/hq/tracks", congestion="fast")  # type: ignore[arg-type]


def test_liveliness_get_reports_the_tokens_alive_now(transport_factory: Callable[[], Transport]) -> None:
    asker, w1 = transport_factory(), transport_factory()
    token = w1.liveliness_token("spb/@live/hq/detector/w1")
    settle(_is_zenoh(asker))
    assert asker.liveliness_get("spb/@live/hq/detector/*", 2.0) == {"spb/@live/hq/detector/w1"}
    assert w1.liveliness_get("spb/@live/hq/detector/w1", 2.0) == {"spb/@live/hq/detector/w1"}  # its own token
    token.close()
    settle(_is_zenoh(asker))
    assert asker.liveliness_get("spb/@live/hq/detector/*", 2.0) == set()
