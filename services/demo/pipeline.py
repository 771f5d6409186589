"""Run the whole pipeline as separate processes over a Zenoh router in this process.

:class:`Pipeline` starts a router on a free loopback port, writes one config per service into a run folder,
starts ``spbtrack detect``, ``track``, ``count`` (and ``dashboard``) as child processes, waits for their liveliness
tokens, then starts ``spbtrack ingest`` replaying the site's recordings. While it runs, the router's own session
records what the services publish (tracks, line crossings, occupancy, detections for the replay offset) for the
live display and for the accuracy summary. :meth:`Pipeline.stop` ends every child with SIGTERM (then SIGKILL).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml

from services.demo.inputs import check_recordings
from shared import keys
from shared.codec import CodecError, decode
from shared.config import KittiSource, PcapSource, SiteConfig, load_site
from shared.messages import DetectionFrame, Event, EventKind, Health, HealthStatus, Occupancy, TrackFrame
from shared.transport import Subscription, ZenohTransport, open_router, router_locators

log = logging.getLogger(__name__)

SERVICES_BEFORE_INGEST = ("detector", "tracker", "counting")

#: Thread-pool sizes of the math libraries (OpenMP, OpenBLAS, MKL, numexpr, Accelerate) for each service process.
SINGLE_THREAD_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
}


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free now on ``host``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class PipelineOptions:
    """How to run the pipeline.

    Attributes:
        site_path: the site config (sensors with their replay sources, zones, lines).
        run_dir: folder for the generated service configs, logs, checkpoints and the count history.
        speed: replay speed factor for every recorded source (1 = real time, 0 = as fast as possible); None keeps
            the site config's own.
        dashboard: also run the web dashboard.
        dashboard_port: its HTTP port (0 = any free port).
        detector_backend: detector backend name.
        detector_workers: detector worker processes in the pool.
        detector_queue: frames queued per sensor in each worker (1 = latest frame wins: a worker that falls
            behind skips to the newest frame, counted as ``skipped``).
        tracker_reorder_window_ms: how long the tracker waits for a sensor's frame of a slot once another
            sensor's later frame is in; on a machine shared with other work the sensors' detections arrive further
            apart than on an idle one, and a frame after its slot was released is lost (``late``).
        tracker_idle_step_s: silence after which the tracker steps empty slots; above the stalls of a busy
            machine, or the frames of the stalled stage arrive after their slots were stepped over.
        start_timeout_s: how long the services may take to come up (their liveliness tokens) before the run fails.
        thread_env: environment that caps each service's math-library thread pools at one thread (every
            service is its own process; pools sized to the machine oversubscribe its cores).
        lockstep: the ingest waits for each frame's detections before sending the next (flow control), so a
            fast replay never makes the detector skip frames.
        loop: replay the recordings in a loop (a soak); the run then ends only when stopped.
        keep_history: keep every TrackFrame and occupancy received (for the accuracy summary); off keeps only the
            newest (a long run).
        tracker_preset: the tracker's ``tracker_preset`` (None: the service's default).
    """

    site_path: Path
    run_dir: Path
    speed: float | None = None
    dashboard: bool = True
    dashboard_port: int = 8090
    detector_backend: str = "geometric"
    detector_workers: int = 1
    detector_queue: int = 1
    tracker_reorder_window_ms: float | None = None
    tracker_idle_step_s: float | None = None
    thread_env: dict[str, str] = field(default_factory=lambda: dict(SINGLE_THREAD_ENV))
    start_timeout_s: float = 180.0
    lockstep: bool = False
    loop: bool = False
    keep_history: bool = True
    tracker_preset: str | None = None


@dataclass
class Recording:
    """What the services published during a run (filled by :meth:`Pipeline.poll`)."""

    track_frames: list[TrackFrame] = field(default_factory=list)
    crossings: list[Event] = field(default_factory=list)
    occupancy: dict[str, Occupancy] = field(default_factory=dict)
    occupancy_history: list[Occupancy] = field(default_factory=list)
    detection_offsets_ns: list[int] = field(default_factory=list)
    detection_frames: int = 0
    detection_seqs: dict[int, int] = field(default_factory=dict)
    bad_messages: int = 0
    in_count: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    out_count: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    health: dict[tuple[str, str], Health] = field(default_factory=dict)
    track_latency_ms: list[float] = field(default_factory=list)


#: The stamps a lock-step replay may carry: they follow the recording at the pipeline's pace, so on a loaded machine
#: they fall behind the host clock by as much as the replay is slower than real time (a minute on an 8 s scene), and
#: on an idle one they run ahead of it by as much as it is faster (3 s on a 5 s scene once the ingest got cheaper,
#: when the 2 s default dropped a fifth of the frames as ``clock``).
LOCKSTEP_CLOCK: dict[str, float] = {"ahead_s": 3600.0, "behind_s": 3600.0}

#: The pipeline's stages in order, by the service name in their Health messages.
STAGES: dict[str, str] = {"ingest": "ingestor", "detect": "detector", "track": "tracker", "count": "counting"}


def stage_losses(healths: list[Health]) -> dict[str, dict[str, int]]:
    """Inputs each stage dropped, by reason, summed over the stage's instances (each instance's latest totals).

    The ingest stage reports per-sensor reasons (``<sensor>.<reason>``, datagrams or flow-control timeouts); the
    other stages count frames. Reasons with no drop are left out; every stage is present.
    """
    latest: dict[tuple[str, str], Health] = {}
    for h in healths:
        key = (h.service, h.instance)
        if key not in latest or h.stamp_ns >= latest[key].stamp_ns:
            latest[key] = h
    out: dict[str, dict[str, int]] = {stage: {} for stage in STAGES}
    by_service = {service: stage for stage, service in STAGES.items()}
    for (service, _), h in sorted(latest.items()):
        stage = by_service.get(service)
        if stage is None:
            continue
        for reason, n in h.drops.items():
            if n > 0:
                out[stage][reason] = out[stage].get(reason, 0) + int(n)
    return out


def degraded_services(healths: list[Health]) -> dict[str, str]:
    """``service/instance`` -> reason for each instance whose latest Health is not ok."""
    latest: dict[tuple[str, str], Health] = {}
    for h in healths:
        key = (h.service, h.instance)
        if key not in latest or h.stamp_ns >= latest[key].stamp_ns:
            latest[key] = h
    return {
        f"{svc}/{inst}": (h.detail or h.status.value)
        for (svc, inst), h in sorted(latest.items())
        if h.status != HealthStatus.OK
    }


class Pipeline:
    """The router plus one process per service; use as a context manager."""

    def __init__(self, options: PipelineOptions, gt_first_stamp_ns: int | None = None, gt_period_ns: int = 0):
        self.options = options
        self.run_dir = Path(options.run_dir)
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config").mkdir(parents=True, exist_ok=True)
        site = load_site(options.site_path)
        check_recordings(site)
        self.site = self._prepare_site(site)
        self.site_id = self.site.site
        self.gt_first_stamp_ns = gt_first_stamp_ns
        self.gt_period_ns = gt_period_ns
        self.record = Recording()
        self.endpoint = ""
        self.dashboard_url: str | None = None
        self.history_url = ""
        self._procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: list[IO[bytes]] = []
        self._router_cm: Any = None
        self._router: ZenohTransport | None = None
        self._subs: dict[str, Subscription] = {}
        self._lock = threading.Lock()
        self._stopping = False
        self.degraded_during_replay: dict[str, str] = {}
        self._last_detection_mono = -1e9

    def _prepare_site(self, site: SiteConfig) -> SiteConfig:
        sensors = []
        for s in site.sensors:
            src = s.source
            if self.options.speed is not None and isinstance(src, PcapSource | KittiSource):
                src = src.model_copy(update={"speed": self.options.speed, "loop": self.options.loop})
            sensors.append(s.model_copy(update={"source": src}))
        site = site.model_copy(update={"sensors": sensors})
        path = self.run_dir / "config" / "site.yaml"
        path.write_text(yaml.safe_dump(site.model_dump(mode="json"), sort_keys=False), encoding="utf-8")
        self.site_file = path
        return site

    # ------------------------------------------------------------------ start and stop

    def __enter__(self) -> Pipeline:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _write_config(self, name: str, body: dict[str, Any]) -> Path:
        path = self.run_dir / "config" / f"{name}.yaml"
        path.write_text(yaml.safe_dump(body, sort_keys=False), encoding="utf-8")
        return path

    def _common(self) -> dict[str, Any]:
        return {
            "transport": {"mode": "client", "connect": [self.endpoint], "connect_timeout_ms": 20_000},
            "log": {"level": "INFO", "format": "json"},
            "metrics": {"enabled": True, "host": "127.0.0.1", "port": 0},
        }

    def _tracker_config(self, common: dict[str, Any], site: str) -> dict[str, Any]:
        body: dict[str, Any] = {
            **common,
            "site": site,
            "checkpoint_path": str(self.run_dir / "tracker-checkpoint.msgpack"),
        }
        if self.options.tracker_reorder_window_ms is not None:
            body["reorder_window_ms"] = self.options.tracker_reorder_window_ms
        if self.options.tracker_idle_step_s is not None:
            body["idle_step_s"] = self.options.tracker_idle_step_s
        if self.options.lockstep:
            body["clock"] = LOCKSTEP_CLOCK
        if self.options.tracker_preset is not None:
            body["tracker_preset"] = self.options.tracker_preset
        return body

    def _spawn(self, name: str, command: str, config: Path, extra: list[str] | None = None) -> None:
        logf = (self.run_dir / "logs" / f"{name}.log").open("wb")
        self._logs.append(logf)
        argv = [sys.executable, "-m", "services", command, "--config", str(config), *(extra or [])]
        env = dict(os.environ)
        for key, value in self.options.thread_env.items():
            env.setdefault(key, value)  # a user's own setting wins
        self._procs[name] = subprocess.Popen(
            argv, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=self.run_dir
        )

    def start(self) -> None:
        """Start the router and every service; returns once the replay has started."""
        self._router_cm = open_router(["tcp/127.0.0.1:0"])
        self._router = self._router_cm.__enter__()
        self.endpoint = router_locators(self._router)[0]
        t = self._router
        self._subs = {
            "tracks": t.subscribe(keys.tracks_key(self.site_id), capacity=100_000),
            "events": t.subscribe(keys.event_key(self.site_id, EventKind.LINE_CROSS), capacity=100_000),
            "occupancy": t.subscribe(f"spb/{self.site_id}/zones/*/occupancy", capacity=100_000),
            "detections": t.subscribe(keys.all_sensors_key(self.site_id, "detections"), capacity=100_000),
            "health": t.subscribe(f"{keys.ROOT}/{self.site_id}/health/**", capacity=10_000),
        }
        watch = t.liveliness_watch(keys.liveliness_pattern(self.site_id))
        common = self._common()
        site = str(self.site_file)
        det_cfg = self._write_config(
            "detect",
            {
                **common,
                "site": site,
                "backend": self.options.detector_backend,
                "input_capacity": self.options.detector_queue,
                "background_dir": str(self.run_dir / "background"),
            },
        )
        for i in range(self.options.detector_workers):
            self._spawn(f"detector-{i}", "detect", det_cfg, ["--instance", f"demo-det-{i}"])
        self._spawn(
            "tracker",
            "track",
            self._write_config("track", self._tracker_config(common, site)),
        )
        api_port = free_port()
        # The counting service's base URL: the dashboard and users add the API path (/api/v1/...) to it.
        self.history_url = f"http://127.0.0.1:{api_port}"
        self._spawn(
            "counting",
            "count",
            self._write_config(
                "count",
                {
                    **common,
                    "sites": [site],
                    **({"clock": LOCKSTEP_CLOCK} if self.options.lockstep else {}),
                    "state_path": str(self.run_dir / "counting-state.json"),
                    "history_path": str(self.run_dir / "history.sqlite"),
                    "api": {"enabled": True, "host": "127.0.0.1", "port": api_port},
                },
            ),
        )
        expected = {"detector", "tracker", "counting"}
        if self.options.dashboard:
            port = self.options.dashboard_port or free_port()
            self.dashboard_url = f"http://127.0.0.1:{port}/"
            self._spawn(
                "dashboard",
                "dashboard",
                self._write_config(
                    "dashboard",
                    {**common, "sites": [site], "host": "127.0.0.1", "port": port, "history_url": self.history_url},
                ),
            )
            expected.add("dashboard")
        self._wait_live(watch, expected, timeout_s=self.options.start_timeout_s)
        watch.close()
        if self.dashboard_url:
            # Its liveliness token comes before its web server listens: the banner's address must answer.
            self._wait_http(f"{self.dashboard_url.rstrip('/')}/healthz", "dashboard", self.options.start_timeout_s)
        ingest: dict[str, Any] = {**common, "site": site, "exit_at_end": True}
        if self.options.lockstep:
            ingest["flow_control"] = {
                "max_in_flight_frames": self.options.detector_queue,
                "timeout_s": 2.0,
                "align_sensors": True,
            }
        self._spawn("ingestor", "ingest", self._write_config("ingest", ingest))

    def _wait_live(self, watch: Any, services: set[str], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            up = {key.split("/")[3] for key in watch.alive()}
            if services <= up:
                return
            for name, proc in self._procs.items():
                if proc.poll() is not None:
                    raise RuntimeError(
                        f"service {name} exited with code {proc.returncode} at start; see "
                        f"{self.run_dir / 'logs' / (name + '.log')}"
                    )
            if time.monotonic() > deadline:
                raise RuntimeError(f"services not up after {timeout_s:.0f} s: {sorted(services - up)}")
            watch.wait_change(watch.version, 0.2)

    def _wait_http(self, url: str, name: str, timeout_s: float) -> None:
        import urllib.error
        import urllib.request

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(url, timeout=2.0):
                    return
            except (urllib.error.URLError, OSError):
                pass
            proc = self._procs.get(name)
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(
                    f"service {name} exited with code {proc.returncode} at start; see {self.log_path(name)}"
                )
            if time.monotonic() > deadline:
                raise RuntimeError(f"{name} not answering on {url} after {timeout_s:.0f} s")
            time.sleep(0.2)

    def ingest_running(self) -> bool:
        """True while the replay is still going."""
        p = self._procs.get("ingestor")
        return p is not None and p.poll() is None

    def failed(self) -> list[tuple[str, int]]:
        """Services (other than a finished ingestor) that exited unexpectedly, with their exit codes."""
        out = []
        for name, proc in self._procs.items():
            rc = proc.poll()
            if rc is not None and not (name == "ingestor" and rc == 0) and not self._stopping:
                out.append((name, rc))
        return out

    def pids(self) -> dict[str, int]:
        """Process id of each service still running."""
        return {name: p.pid for name, p in self._procs.items() if p.poll() is None}

    def log_path(self, name: str) -> Path:
        """The log file of service ``name`` (``detector-0``, ``tracker``, ...)."""
        return self.run_dir / "logs" / f"{name}.log"

    def service_names(self) -> list[str]:
        """The services this run starts, in start order (for the banner)."""
        names = ["detector" if self.options.detector_workers == 1 else f"{self.options.detector_workers} detectors"]
        names += ["tracker", "counting"]
        if self.options.dashboard:
            names.append("dashboard")
        names.append("ingestor")
        return names

    def stop(self) -> None:
        """SIGTERM every child (waiting up to 10 s each, then SIGKILL), then close the router."""
        self._stopping = True
        for proc in self._procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10.0
        for proc in self._procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        for f in self._logs:
            f.close()
        self._logs.clear()
        if self._router_cm is not None:
            cm, self._router_cm = self._router_cm, None
            self.poll()
            self._subs = {}
            cm.__exit__(None, None, None)

    # ------------------------------------------------------------------ what the services publish

    def poll(self) -> None:
        """Take what arrived since the last call into :attr:`record`."""
        rec = self.record
        with self._lock:
            for s in self._subs.get("tracks", _EMPTY).drain():
                try:
                    tf = decode(s.payload, TrackFrame)
                except CodecError:
                    rec.bad_messages += 1
                    continue
                rec.track_frames.append(tf)
                # Sensor stamp to the tracker's publication: the pipeline's latency (negative = stamp ahead).
                if tf.published_ns:
                    rec.track_latency_ms.append((tf.published_ns - tf.stamp_ns) / 1e6)
            if not self.options.keep_history:
                del rec.track_frames[:-1]
            for s in self._subs.get("events", _EMPTY).drain():
                try:
                    ev = decode(s.payload, Event)
                except CodecError:
                    rec.bad_messages += 1
                    continue
                rec.crossings.append(ev)
                if ev.line and ev.direction == "in":
                    rec.in_count[ev.line] += 1
                elif ev.line and ev.direction == "out":
                    rec.out_count[ev.line] += 1
            for s in self._subs.get("occupancy", _EMPTY).drain():
                try:
                    occ = decode(s.payload, Occupancy)
                except CodecError:
                    rec.bad_messages += 1
                    continue
                rec.occupancy[occ.zone] = occ
                if self.options.keep_history:
                    rec.occupancy_history.append(occ)
            for s in self._subs.get("health", _EMPTY).drain():
                try:
                    h = decode(s.payload, Health)
                except CodecError:
                    rec.bad_messages += 1
                    continue
                if h.status == HealthStatus.DOWN and (h.service, h.instance) in rec.health:
                    # The last message at shutdown: keep its totals, not its status.
                    h = h.model_copy(update={"status": rec.health[(h.service, h.instance)].status})
                rec.health[(h.service, h.instance)] = h
            for s in self._subs.get("detections", _EMPTY).drain():
                try:
                    det = decode(s.payload, DetectionFrame)
                except CodecError:
                    rec.bad_messages += 1
                    continue
                rec.detection_frames += 1
                self._last_detection_mono = time.monotonic()
                if self.options.keep_history:
                    rec.detection_seqs[det.stamp_ns] = det.seq  # a replayed frame's number, by its stamp
                if (
                    self.gt_first_stamp_ns is not None
                    and self.gt_period_ns
                    and (self.options.keep_history or len(rec.detection_offsets_ns) < 1000)
                ):
                    rec.detection_offsets_ns.append(
                        det.stamp_ns - (self.gt_first_stamp_ns + det.seq * self.gt_period_ns)
                    )
        # Only while frames flow: once a replay has sent its last frame the services rightly report its sensors
        # down and the tracks stopped, which says nothing about the run.
        if self.ingest_running() and time.monotonic() - self._last_detection_mono < 1.0:
            for name, reason in self.degraded().items():
                self.degraded_during_replay.setdefault(name, reason)

    def latest_tracks(self) -> TrackFrame | None:
        """The newest TrackFrame received."""
        return self.record.track_frames[-1] if self.record.track_frames else None

    def replay_offset_ns(self) -> int | None:
        """Published stamp minus scan time of the recording (the replay shift), from the detections' ``seq``.

        Every replayed sensor shares one shift, but a sensor whose recording starts with a partial scan numbers its
        frames one higher, so the estimates differ by whole frame periods; the smallest is returned (exact up to
        whole periods, which :func:`services.demo.cli.best_alignment` settles).
        """
        offs = self.record.detection_offsets_ns
        return min(offs) if offs else None

    def losses(self) -> dict[str, dict[str, int]]:
        """Inputs each stage dropped so far, by reason (from the services' Health messages)."""
        return stage_losses(list(self.record.health.values()))

    def degraded(self) -> dict[str, str]:
        """Service instances reporting degraded (or down) health now, with their reasons (see also
        :attr:`degraded_during_replay`: the first reason of each instance degraded while the replay ran)."""
        return degraded_services(list(self.record.health.values()))


class _Empty:
    def drain(self) -> list[Any]:
        return []


_EMPTY: Any = _Empty()
