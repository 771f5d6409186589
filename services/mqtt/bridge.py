"""``spbtrack mqtt``: one site's occupancy, line counts, events and tracks from Zenoh to an MQTT broker.

Inputs: the site's Occupancy (``spb/<site>/zones/*/occupancy``) and Event (``spb/<site>/events/*``) messages, and
optionally its TrackFrames; line totals and the site's people count come from the counting service's HTTP API
(``/api/v1/counts``), polled every ``counts.poll_s`` and shortly after each line crossing, so the bridge repeats the
counting service's own totals (reset schedule and crash consistency included) instead of keeping a second count.

Outputs: the topics of :mod:`services.mqtt.topics`. The bridge keeps the latest state of every retained topic; on
every (re)connect to the broker it publishes its availability, the Home Assistant discovery configs and that whole
state again, so a broker restarted without persistence has the current values within a reconnect. The broker
holds the bridge's last will (``offline`` on the status topic) for an unclean exit.

Reliability: the MQTT client (paho-mqtt, which keeps the connection, its keep-alive and reconnects with back-off)
runs its own network thread; Zenoh samples are read from bounded channels by the bridge's loop, so a slow broker
never slows the Zenoh side. Messages published while the broker is away are queued up to ``broker.max_queued``
(then dropped and counted as ``queue_full``); retained state is republished on reconnect in any case. Every drop
is a Prometheus counter with a reason and shows in health; health is degraded while the broker or the counts API
cannot be reached.
"""

from __future__ import annotations

import contextlib
import json
import logging
import ssl
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Literal

import paho.mqtt.client as mqtt
from prometheus_client import Counter, Gauge, Histogram
from pydantic import BaseModel, ConfigDict, Field, SecretStr, model_validator

from services.mqtt.topics import MqttLayout, Publication
from shared import keys
from shared.codec import CodecError, decode
from shared.config import LogConfig, MetricsConfig, ServiceSettings, SiteConfig, TransportConfig
from shared.messages import Event, EventKind, HealthStatus, Occupancy, TrackFrame
from shared.service import ServiceContext
from shared.transport import ChannelClosed, Sample, Transport

log = logging.getLogger(__name__)


class _Fragment(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class BrokerConfig(_Fragment):
    """How the bridge reaches the MQTT broker."""

    host: str = Field("127.0.0.1", min_length=1, description="Broker host name or address")
    port: int = Field(1883, ge=1, le=65535, description="Broker TCP port (8883 is the usual TLS port)")
    client_id: str | None = Field(
        None, max_length=128, description="MQTT client id; spbtrack-<site>-<instance> when unset"
    )
    username: str | None = Field(None, description="User name, when the broker requires one")
    password: SecretStr | None = Field(
        None, description="Password (prefer the environment: SPB_MQTT__BROKER__PASSWORD); never logged"
    )
    tls: bool = Field(False, description="Connect with TLS")
    ca_file: Path | None = Field(None, description="CA certificate (PEM) the broker's certificate is checked against")
    cert_file: Path | None = Field(None, description="Client certificate (PEM), for brokers that require one")
    key_file: Path | None = Field(None, description="Client key (PEM) of cert_file")
    keepalive_s: int = Field(30, ge=5, le=3600, description="MQTT keep-alive interval, seconds")
    qos: Literal[0, 1, 2] = Field(1, description="QoS of every publication")
    reconnect_min_s: float = Field(0.5, gt=0.0, le=60.0, description="First reconnect delay, seconds (doubles)")
    reconnect_max_s: float = Field(10.0, gt=0.0, le=600.0, description="Longest reconnect delay, seconds")
    max_queued: int = Field(
        10_000, ge=1, le=1_000_000, description="Messages queued while the broker is away, before drops"
    )

    @model_validator(mode="after")
    def _check(self) -> BrokerConfig:
        if (self.cert_file is None) != (self.key_file is None):
            raise ValueError("cert_file and key_file go together")
        if (self.ca_file or self.cert_file) and not self.tls:
            raise ValueError("ca_file / cert_file given but tls is false")
        if self.password is not None and self.username is None:
            raise ValueError("password given without username")
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError("reconnect_min_s must not exceed reconnect_max_s")
        return self


class CountsApiConfig(_Fragment):
    """Where the line totals come from: the counting service's HTTP API."""

    url: str | None = Field(
        "http://127.0.0.1:8091",
        description="Base URL of the counting API (without /api/v1); unset publishes no line totals",
    )
    token: SecretStr | None = Field(None, description="Bearer token of the counting API, if it requires one")
    poll_s: float = Field(5.0, gt=0.0, le=3600.0, description="Totals are fetched at least this often, seconds")
    after_event_s: float = Field(
        0.2, ge=0.0, le=60.0, description="Delay of the extra fetch after a line crossing, seconds"
    )
    timeout_s: float = Field(2.0, gt=0.0, le=60.0, description="HTTP timeout, seconds")


class TracksConfig(_Fragment):
    """The optional tracks topic."""

    enabled: bool = Field(False, description="Publish tracks (positions) on <prefix>/<site>/tracks")
    max_rate_hz: float = Field(1.0, gt=0.0, le=20.0, description="At most this many track messages per second")
    include_candidates: bool = Field(False, description="Also publish candidate (unconfirmed) tracks")


class MqttBridgeConfig(ServiceSettings, env_prefix="SPB_MQTT__"):
    """Config of ``spbtrack mqtt``."""

    site: Path | None = Field(None, description="Site config YAML (zones and lines); --site overrides it")
    instance: str | None = Field(None, description="Instance id; <hostname>-<pid> when unset")
    transport: TransportConfig = Field(default_factory=TransportConfig, description="Zenoh connection")
    metrics: MetricsConfig = Field(default_factory=MetricsConfig, description="Prometheus endpoint")
    log: LogConfig = Field(default_factory=LogConfig, description="Logging")
    broker: BrokerConfig = Field(default_factory=BrokerConfig, description="MQTT broker")
    counts: CountsApiConfig = Field(default_factory=CountsApiConfig, description="Counting API for line totals")
    tracks: TracksConfig = Field(default_factory=TracksConfig, description="Optional tracks topic")
    topic_prefix: str = Field("spbtrack", min_length=1, max_length=128, description="Prefix of every topic")
    discovery: bool = Field(True, description="Publish Home Assistant MQTT discovery configs")
    discovery_prefix: str = Field("homeassistant", min_length=1, max_length=128, description="HA discovery prefix")
    input_capacity: int = Field(1024, ge=1, le=100_000, description="Zenoh messages queued before drops")
    health_period_s: float = Field(1.0, gt=0.0, le=60.0, description="Health publishing period, seconds")


class MqttBridge:
    """Bridges one site to an MQTT broker; :meth:`run` until the context's stop is set.

    Args:
        cfg: the bridge config.
        site: the site config.
        transport: an open Zenoh transport.
    """

    def __init__(self, cfg: MqttBridgeConfig, site: SiteConfig, transport: Transport) -> None:
        self.cfg = cfg
        self.site = site
        self.layout = MqttLayout(site, cfg.topic_prefix, cfg.discovery_prefix)
        self._lock = threading.Lock()
        self._state: dict[str, Publication] = {}  # retained topic -> latest publication
        self._connected = False
        self._stopping = False
        self._counts_ok: bool | None = None
        self._counts_wake = threading.Event()
        self._last_tracks = 0.0
        self.drops: dict[str, int] = {}
        self.published = 0
        self.ctx = ServiceContext(
            transport, site.site, "mqtt", cfg.instance, cfg.metrics, cfg.health_period_s, self._health
        )
        self._setup_metrics()
        self._client = self._make_client()
        s = site.site
        self._subs = [
            transport.subscribe(f"{keys.ROOT}/{s}/zones/*/occupancy", "fifo", cfg.input_capacity),
            transport.subscribe(f"{keys.ROOT}/{s}/events/*", "fifo", cfg.input_capacity),
        ]
        if cfg.tracks.enabled:
            self._subs.append(transport.subscribe(keys.tracks_key(s), "ring", 1))
        self._queue_seen = [0] * len(self._subs)
        self._poller = threading.Thread(target=self._poll_counts, name="mqtt-counts", daemon=True)
        self.ctx.start()

    # ------------------------------------------------------------------------------------------- metrics
    def _setup_metrics(self) -> None:
        r = self.ctx.registry
        self.m_published = Counter(
            "spb_mqtt_published", "MQTT messages handed to the client, by kind", ["kind"], registry=r
        )
        self.m_dropped = Counter("spb_mqtt_dropped", "Messages not bridged, by reason", ["reason"], registry=r)
        self.m_connected = Gauge("spb_mqtt_connected", "1 while connected to the broker", registry=r)
        self.m_connects = Counter("spb_mqtt_connects", "Successful connections to the broker", registry=r)
        self.m_latency = Histogram(
            "spb_mqtt_bridge_latency_seconds",
            "Zenoh message received -> handed to the MQTT client",
            registry=r,
            buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5, 1.0),
        )

    def _drop(self, reason: str) -> None:
        with self._lock:
            self.drops[reason] = self.drops.get(reason, 0) + 1
        self.m_dropped.labels(reason).inc()

    def _health(self) -> dict[str, Any]:
        with self._lock:
            connected, counts_ok, drops = self._connected, self._counts_ok, dict(self.drops)
        problems = []
        if not connected:
            problems.append(f"broker {self.cfg.broker.host}:{self.cfg.broker.port} not connected")
        if counts_ok is False:
            problems.append(f"counts API {self.cfg.counts.url} unreachable")
        return {
            "status": HealthStatus.DEGRADED if problems else HealthStatus.OK,
            "drops": drops,
            "detail": "; ".join(problems),
        }

    # ------------------------------------------------------------------------------------------- MQTT client
    def _make_client(self) -> mqtt.Client:
        b = self.cfg.broker
        client_id = b.client_id or f"spbtrack-{self.site.site}-{self.ctx.instance}"[:128]
        client = mqtt.Client(
            callback_api_version=mqtt.CallbackAPIVersion.VERSION2,
            client_id=client_id,
            protocol=mqtt.MQTTv311,
            clean_session=True,
        )
        if b.username is not None:
            client.username_pw_set(b.username, b.password.get_secret_value() if b.password else None)
        if b.tls:
            client.tls_set(
                ca_certs=str(b.ca_file) if b.ca_file else None,
                certfile=str(b.cert_file) if b.cert_file else None,
                keyfile=str(b.key_file) if b.key_file else None,
                cert_reqs=ssl.CERT_REQUIRED,
                tls_version=ssl.PROTOCOL_TLS_CLIENT,
            )
        offline = self.layout.availability(False)
        client.will_set(offline.topic, offline.payload, qos=b.qos, retain=True)
        client.reconnect_delay_set(
            min_delay=max(1, round(b.reconnect_min_s)), max_delay=max(1, round(b.reconnect_max_s))
        )
        client.max_queued_messages_set(b.max_queued)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        return client

    def _on_connect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any, properties: Any) -> None:
        if reason.is_failure:
            log.warning("MQTT broker refused the connection: %s", reason)
            return
        with self._lock:
            self._connected = True
            state = list(self._state.values())
        self.m_connected.set(1)
        self.m_connects.inc()
        log.info("connected to MQTT broker %s:%d", self.cfg.broker.host, self.cfg.broker.port)
        # A broker restarted without persistence has lost every retained message: publish the whole state again.
        self._send(self.layout.availability(True), "status")
        if self.cfg.discovery:
            for p in self.layout.discovery():
                self._send(p, "discovery")
        for p in state:
            self._send(p, "state")

    def _on_disconnect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any, properties: Any) -> None:
        with self._lock:
            was = self._connected
            self._connected = False
        self.m_connected.set(0)
        if was and not self._stopping:
            log.warning("MQTT broker connection lost (%s); reconnecting", reason)

    def _send(self, p: Publication, kind: str) -> None:
        info = self._client.publish(p.topic, p.payload, qos=self.cfg.broker.qos, retain=p.retain)
        if info.rc == mqtt.MQTT_ERR_QUEUE_SIZE:
            self._drop("queue_full")
            return
        if info.rc not in (mqtt.MQTT_ERR_SUCCESS, mqtt.MQTT_ERR_NO_CONN):
            self._drop("publish_error")
            log.warning("MQTT publish on %s failed: %s", p.topic, mqtt.error_string(info.rc))
            return
        self.published += 1
        self.m_published.labels(kind).inc()

    def _set_state(self, p: Publication, kind: str) -> None:
        """Remember a retained topic's latest value and publish it if it changed."""
        with self._lock:
            old = self._state.get(p.topic)
            self._state[p.topic] = p
        if old is None or old.payload != p.payload:
            self._send(p, kind)

    # ------------------------------------------------------------------------------------------- inputs
    def handle_sample(self, sample: Sample) -> None:
        """Bridge one Zenoh sample (Occupancy, Event or TrackFrame), or count why not."""
        try:
            parsed = keys.parse_key(sample.key)
        except ValueError:
            self._drop("key")
            return
        try:
            if parsed.topic == "occupancy":
                occ = decode(sample.payload, Occupancy)
                if occ.site != self.site.site:
                    self._drop("site")
                    return
                self._set_state(self.layout.occupancy(occ), "occupancy")
            elif parsed.topic == "event":
                ev = decode(sample.payload, Event)
                if ev.site != self.site.site:
                    self._drop("site")
                    return
                self._send(self.layout.event(ev), "event")
                if ev.kind == EventKind.LINE_CROSS:
                    self._counts_wake.set()
            elif parsed.topic == "tracks":
                now = time.monotonic()
                if now - self._last_tracks < 1.0 / self.cfg.tracks.max_rate_hz:
                    return  # rate limit: the next frame carries the newer positions
                frame = decode(sample.payload, TrackFrame)
                self._last_tracks = now
                self._send(self.layout.tracks(frame, self.cfg.tracks.include_candidates), "tracks")
            else:
                self._drop("key")
                return
        except CodecError as exc:
            self._drop("decode")
            log.warning("message on %s not bridged: %s", sample.key, exc)
            return
        self.m_latency.observe(max(0.0, (time.time_ns() - sample.received_ns) / 1e9))

    def apply_counts(self, doc: dict[str, Any]) -> None:
        """Publish the line totals and people count of this site from a ``/api/v1/counts`` document."""
        site = doc.get("sites", {}).get(self.site.site)
        if not isinstance(site, dict):
            return
        period = site.get("period")
        for line_id, totals in (site.get("lines") or {}).items():
            try:
                n_in, n_out = int(totals["in"]), int(totals["out"])
            except (KeyError, TypeError, ValueError):
                self._drop("counts_format")
                continue
            self._set_state(self.layout.line_counts(str(line_id), n_in, n_out, period), "counts")
        people = site.get("people")
        if isinstance(people, int):
            stamp = site.get("last_stamp_ns")
            self._set_state(self.layout.people(people, int(stamp) if isinstance(stamp, int) else 0), "people")

    def fetch_counts(self) -> dict[str, Any] | None:
        """GET the counting API's current totals (None when unreachable or invalid, logged on change)."""
        c = self.cfg.counts
        if c.url is None:
            return None
        req = urllib.request.Request(c.url.rstrip("/") + "/api/v1/counts")
        if c.token is not None:
            req.add_header("Authorization", f"Bearer {c.token.get_secret_value()}")
        try:
            with urllib.request.urlopen(req, timeout=c.timeout_s) as r:
                doc = json.loads(r.read())
            ok = isinstance(doc, dict)
        except (OSError, urllib.error.URLError, ValueError) as exc:
            doc, ok = None, False
            if self._counts_ok is not False:
                log.warning("counts API %s unreachable: %s", c.url, exc)
        if ok and self._counts_ok is False:
            log.info("counts API %s reachable again", c.url)
        with self._lock:
            self._counts_ok = ok
        return doc if ok else None

    def _poll_counts(self) -> None:
        c = self.cfg.counts
        while not self.ctx.stop.is_set():
            doc = self.fetch_counts()
            if doc is not None:
                self.apply_counts(doc)
            woke = self._counts_wake.wait(c.poll_s)
            if woke:
                self._counts_wake.clear()
                self.ctx.stop.wait(c.after_event_s)  # let counting commit the crossing first

    # ------------------------------------------------------------------------------------------- loop
    def _count_queue_drops(self) -> None:
        """Turn the input channels' own drop counts into ``queue`` drops (Prometheus and health)."""
        for i, sub in enumerate(self._subs):
            n = sub.dropped - self._queue_seen[i]
            if n > 0:
                self._queue_seen[i] += n
                with self._lock:
                    self.drops["queue"] = self.drops.get("queue", 0) + n
                self.m_dropped.labels("queue").inc(n)

    def _read(self, index: int) -> None:
        """One input's reader thread: blocking reads, so each input is bridged as soon as it arrives."""
        sub = self._subs[index]
        while not self.ctx.stop.is_set():
            try:
                sample = sub.recv(0.2)
            except ChannelClosed:
                return
            if sample is None:
                continue
            try:
                self.handle_sample(sample)
            except Exception:  # a bug must cost one message, never the bridge's input
                log.exception("message on %s not bridged", sample.key)
                self._drop("error")

    def run(self) -> None:
        """Connect (in the background, retrying) and bridge until the context's stop is set."""
        b = self.cfg.broker
        self._client.connect_async(b.host, b.port, keepalive=b.keepalive_s)
        self._client.loop_start()
        if self.cfg.counts.url is not None:
            self._poller.start()
        readers = [
            threading.Thread(target=self._read, args=(i,), name=f"mqtt-in-{i}", daemon=True)
            for i in range(len(self._subs))
        ]
        for r in readers:
            r.start()
        while not self.ctx.stop.wait(0.5):
            self._count_queue_drops()
        for r in readers:
            r.join(timeout=2.0)
        self._count_queue_drops()
        self._stop_client()

    def _stop_client(self) -> None:
        # An orderly stop says offline itself (the will is only for unclean exits).
        self._stopping = True
        if self._connected:
            info = self._client.publish(self.layout.status_topic, b"offline", qos=self.cfg.broker.qos, retain=True)
            with contextlib.suppress(RuntimeError, ValueError):
                info.wait_for_publish(timeout=2.0)
        self._client.disconnect()
        self._client.loop_stop()

    def close(self) -> None:
        """Undeclare the Zenoh subscriptions and close the context."""
        self.ctx.stop.set()
        if self._poller.is_alive():
            self._poller.join(timeout=5.0)
        for sub in self._subs:
            sub.close()
        self.ctx.close()
