"""The dashboard over a running pipeline (real router, tracker service, counting): API, event stream, and the page
in a real headless Chromium."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry

from services.counting.api import HistoryApi
from services.counting.service import CountingService, CountingServiceConfig
from services.dashboard.app import BackgroundServer, DashboardConfig, create_app
from services.dashboard.hub import DashboardHub
from services.tracker.service import TrackerService, TrackerServiceConfig
from shared import keys
from shared.codec import encode
from shared.config import MetricsConfig, SiteConfig
from shared.messages import HealthStatus
from shared.service import HealthPublisher
from shared.transport import open_transport
from tests.browser import browser
from tests.conftest import REPO_ROOT, client_config
from tests.synthetic import Scene, SimSensor, crowd

pytestmark = pytest.mark.integration

TOKEN = "t0ken"
SITE = SiteConfig.model_validate(
    {
        "site": "hq",
        "sensors": [
            {
                "id": "north",
                "model": "qt128",
                "source": {"kind": "udp", "port": 2368},
                "pose": {"position_m": [4.0, 8.0, 3.0], "rotation_deg": [0.0, 0.0, -90.0]},
            },
            {
                "id": "south",
                "model": "qt128",
                "source": {"kind": "udp", "port": 2369},
                "pose": {"position_m": [4.0, 0.0, 3.0], "rotation_deg": [0.0, 0.0, 90.0]},
            },
        ],
        "zones": [{"id": "lobby", "polygon": [[0.0, 0.0], [8.0, 0.0], [8.0, 8.0], [0.0, 8.0]], "limit": 3}],
        "lines": [{"id": "door", "a": [4.0, 0.5], "b": [4.0, 7.5]}],
    }
)
ANNEX = SiteConfig.model_validate({"site": "annex"})


@dataclass
class Pipeline:
    url: str
    hub: DashboardHub


def _tracker_loop(svc: TrackerService, stop: threading.Event) -> None:
    svc.run(stop)


@pytest.fixture
def pipeline(router: str, tmp_path: Path) -> Iterator[Pipeline]:
    stop = threading.Event()
    threads: list[threading.Thread] = []
    with (
        open_transport(client_config(router)) as t_track,
        open_transport(client_config(router)) as t_count,
        open_transport(client_config(router)) as t_dash,
        open_transport(client_config(router)) as t_pub,
    ):
        tracker = TrackerService(
            TrackerServiceConfig(checkpoint_path=None, metrics=MetricsConfig(enabled=False)), SITE, t_track
        )
        counting = CountingService(
            CountingServiceConfig(
                state_path=tmp_path / "c.json",
                history_path=tmp_path / "h.sqlite",
                metrics=MetricsConfig(enabled=False),
                occupancy_period_s=0.5,
            ),
            [SITE],
            t_count,
        )
        api = HistoryApi(counting.history, counting.counts)
        hub = DashboardHub(t_dash, [SITE, ANNEX], trail_s=5.0)
        server = BackgroundServer(create_app(hub, DashboardConfig(token=TOKEN, history_url=api.url)))
        scene = Scene(
            "hq",
            crowd(6, (0.5, 0.5, 7.5, 7.5), seed=2, speed_mps=1.0),
            [SimSensor("north", (4.0, 8.0), 7.0), SimSensor("south", (4.0, 0.0), 7.0)],
            seed=1,
        )

        def publish() -> None:
            pubs = {s.id: t_pub.publisher(keys.detections_key("hq", s.id)) for s in scene.sensors}
            period_ns = 100_000_000
            epoch = (time.time_ns() // period_ns + 1) * period_ns
            k = 0
            while not stop.is_set():
                target = epoch + k * period_ns + 50_000_000
                delay = (target - time.time_ns()) / 1e9
                if delay > 0:
                    stop.wait(delay)
                for msg in scene.frames(k * 0.1, epoch, time.time_ns()):
                    pubs[msg.sensor].put(encode(msg))
                k += 1

        threads = [
            threading.Thread(target=_tracker_loop, args=(tracker, stop), daemon=True),
            threading.Thread(target=counting.run, args=(stop,), daemon=True),
            threading.Thread(target=publish, daemon=True),
        ]
        for th in threads:
            th.start()
        try:
            yield Pipeline(server.url, hub)
        finally:
            stop.set()
            for th in threads:
                th.join(5)
            server.close()
            hub.close()
            api.close()
            counting.close()
            tracker.close()


def _get(url: str, token: str | None = TOKEN) -> tuple[int, bytes]:
    req = urllib.request.Request(url)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def _wait(cond, timeout_s: float = 10.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.1)
    return bool(cond())


def test_dashboard_api_and_stream(pipeline: Pipeline) -> None:
    url = pipeline.url
    assert _get(f"{url}/", token=None)[0] == 401
    assert _get(f"{url}/api/state?site=hq", token="wrong")[0] == 401
    assert _get(f"{url}/healthz", token=None) == (200, b"ok")
    status, body = _get(f"{url}/")
    assert status == 200 and b'<canvas id="view"' in body
    assert json.loads(_get(f"{url}/api/sites")[1])["sites"] == ["annex", "hq"]

    def tracked() -> bool:
        st = json.loads(_get(f"{url}/api/state?site=hq")[1])
        return st["totals"]["active"] >= 4 and any(len(tr) > 3 for tr in st["trails"].values())

    assert _wait(tracked), json.loads(_get(f"{url}/api/state?site=hq")[1])
    state = json.loads(_get(f"{url}/api/state?site=hq")[1])
    assert {z["id"] for z in state["zones"]} == {"lobby"} and state["lines"][0]["a"] == [4.0, 0.5]
    assert _get(f"{url}/api/state?site=nowhere")[0] == 404

    def services_up() -> bool:
        rows = json.loads(_get(f"{url}/api/services")[1])["services"]
        return {"tracker", "counting"} <= {r["service"] for r in rows if r["up"] and r.get("status")}

    assert _wait(services_up)
    # The event stream pushes the state repeatedly; the token may come as a query parameter.
    with urllib.request.urlopen(f"{url}/events?site=hq&token={TOKEN}", timeout=5) as resp:
        assert resp.headers["Content-Type"].startswith("text/event-stream")
        seqs: list[int] = []
        while len(seqs) < 5:
            line = resp.readline().decode().strip()
            if line.startswith("data: "):
                seqs.append(json.loads(line[6:])["seq"])
        assert seqs[-1] > seqs[0]
    hist = json.loads(_get(f"{url}/api/history?site=hq")[1])
    assert hist["available"] is True and isinstance(hist["series"], list)


@pytest.mark.browser
def test_dashboard_in_headless_chromium(pipeline: Pipeline, tmp_path: Path) -> None:
    out_dir = REPO_ROOT / "test-output"
    out_dir.mkdir(exist_ok=True)
    with browser(tmp_path / "chromium-profile") as ctx:
        page = ctx.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{pipeline.url}/?token={TOKEN}&site=hq")
        page.wait_for_function("document.getElementById('status').textContent === 'connected'", timeout=15000)
        page.wait_for_function("Number(document.getElementById('track-count').textContent) >= 4", timeout=20000)
        first = page.eval_on_selector("#view", "c => [Number(c.dataset.frames), c.dataset.stamp]")
        page.wait_for_function(
            f"Number(document.getElementById('view').dataset.frames) > {first[0] + 5}", timeout=10000
        )
        later = page.eval_on_selector("#view", "c => [Number(c.dataset.frames), c.dataset.stamp]")
        assert later[1] != first[1], "the view did not move on to newer track frames"
        # Pixels were drawn: some of the canvas is track-coloured.
        coloured = page.evaluate(
            """() => { const c = document.getElementById('view'); const g = c.getContext('2d');
               const d = g.getImageData(0, 0, c.width, c.height).data; let n = 0;
               for (let i = 0; i < d.length; i += 4) if (d[i] === 0x4f && d[i+1] === 0xc3 && d[i+2] === 0xf7) n++;
               return n; }"""
        )
        assert coloured > 20
        page.wait_for_function("document.getElementById('health').textContent.includes('tracker')", timeout=10000)
        options = page.eval_on_selector_all("#site option", "os => os.map(o => o.value)")
        assert options == ["annex", "hq"]
        page.wait_for_timeout(500)
        page.screenshot(path=str(out_dir / "dashboard.png"))
        assert not errors, errors
    assert (out_dir / "dashboard.png").stat().st_size > 10_000


# ------------------------------------------------------------------ query validation (real server, real socket)

BAD_HOURS = ["nan", "NaN", "inf", "-inf", "1e309", "-1", "0", "73", "1e30", "abc", "", "0x10", "1_0"]


@pytest.mark.parametrize("hours", BAD_HOURS)
def test_history_rejects_bad_hours_with_a_json_400(pipeline: Pipeline, hours: str) -> None:
    status, body = _get(f"{pipeline.url}/api/history?site=hq&hours={urllib.parse.quote(hours)}")
    assert status == 400, (status, body)
    doc = json.loads(body)
    assert "hours" in doc["error"] and "Traceback" not in doc["error"]


def test_history_accepts_hours_in_range(pipeline: Pipeline) -> None:
    for hours in ("0.1", "6", "72"):
        status, body = _get(f"{pipeline.url}/api/history?site=hq&hours={hours}")
        assert status == 200, (hours, body)
        assert json.loads(body)["hours"] == float(hours)


ENDPOINTS = ["/", "/healthz", "/api/sites", "/api/state", "/api/services", "/api/history", "/events"]
_QUERY_VALUES = st.one_of(
    st.sampled_from(["hq", "annex", "nowhere", "", "nan", "inf", "-inf", "1e309", "-0", "1e-320", "%", "\x00"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(10**30), max_value=10**30).map(str),
    st.text(max_size=40),
)
_QUERY = st.dictionaries(
    st.one_of(st.sampled_from(["site", "hours", "token", "since_s", "limit"]), st.text(min_size=1, max_size=8)),
    _QUERY_VALUES,
    max_size=4,
)


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(path=st.sampled_from(ENDPOINTS), query=_QUERY)
def test_no_query_makes_the_dashboard_fail(pipeline: Pipeline, path: str, query: dict[str, str]) -> None:
    query = {k: v for k, v in query.items() if k != "token"}
    url = f"{pipeline.url}{path}?{urllib.parse.urlencode(query)}"
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {TOKEN}"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            status = r.status
            body = b"" if path == "/events" else r.read()
    except urllib.error.HTTPError as exc:
        status, body = exc.code, exc.read()
    assert status < 500, (url, status, body[:300])
    if status >= 400:
        doc = json.loads(body)
        assert isinstance(doc["error"], str) and "Traceback" not in doc["error"] and "Error(" not in doc["error"]


def test_bad_messages_are_exported_to_prometheus_by_reason(router: str) -> None:
    registry = CollectorRegistry()
    with open_transport(client_config(router)) as t_dash, open_transport(client_config(router)) as t_pub:
        hub = DashboardHub(t_dash, [SITE], registry=registry)
        try:
            time.sleep(0.5)
            pub = t_pub.publisher(keys.tracks_key("hq"))
            for _ in range(3):
                pub.put(b"\x93not msgpack of a frame")

            def counted() -> float:
                return registry.get_sample_value("spb_dashboard_bad_messages_total", {"reason": "decode"}) or 0.0

            assert _wait(lambda: counted() >= 3)
            assert hub.bad_messages() == {"decode": 3}
        finally:
            hub.close()


@pytest.mark.browser
def test_health_panel_shows_a_degraded_reason_in_chromium(router: str, tmp_path: Path) -> None:
    reason = "late drops 9.1 % in the last 10 s"
    with open_transport(client_config(router)) as t_dash, open_transport(client_config(router)) as t_svc:
        hub = DashboardHub(t_dash, [SITE])
        server = BackgroundServer(create_app(hub, DashboardConfig(history_url=None)))
        # What a degraded tracker publishes: its liveliness token and its health, by the services' own publisher.
        token = t_svc.liveliness_token(keys.liveliness_key("hq", "tracker", "trk-1"))
        health = HealthPublisher(t_svc, "hq", "tracker", "trk-1", period_s=0.2).start()
        health.update(status=HealthStatus.DEGRADED, detail=reason, drops={"late": 12, "queue": 0})
        try:
            with browser(tmp_path / "chromium-profile") as ctx:
                page = ctx.new_page()
                page.goto(f"{server.url}/?site=hq")
                page.wait_for_function(
                    "document.querySelector('#health tr.svc[data-service=\"tracker\"]')?.dataset.status === 'degraded'",
                    timeout=20000,
                )
                text = page.inner_text("#health")
                assert reason in text and "late 12" in text, text
                assert "queue 0" not in text  # reasons without a drop are not listed
        finally:
            health.close()
            token.close()
            server.close()
            hub.close()


def test_the_documented_stream_client_follows_the_tracks(pipeline: Pipeline) -> None:
    """docs/examples/sse_client.py, the example of docs/integration.md, run as a user would against the dashboard."""
    url = pipeline.url

    def tracked() -> bool:
        return bool(json.loads(_get(f"{url}/api/state?site=hq")[1])["totals"]["active"] >= 2)

    assert _wait(tracked)
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO_ROOT / "docs" / "examples" / "sse_client.py"),
            f"{url}/events?site=hq",
            "--token",
            TOKEN,
            "--events",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 3
    site, count, rest = lines[-1].split(" ", 2)
    assert site == "hq" and int(count) >= 2 and rest.startswith("[(")
