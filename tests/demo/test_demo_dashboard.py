"""The dashboard as the demo wires it: its history panel gets the counting service's history, and in a real
headless Chromium the page shows it with each service's health."""

from __future__ import annotations

import json
import os
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.demo.cli import cached_scene
from services.demo.pipeline import Pipeline, PipelineOptions
from tests.browser import browser

pytestmark = pytest.mark.integration

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Pipeline]:
    """The demo's own pipeline (router, services as processes, dashboard) on a 40 s scene, polled in a thread."""
    tmp = tmp_path_factory.mktemp("demo-dashboard")
    old = os.environ.get("SPBTRACK_CACHE_DIR")
    os.environ["SPBTRACK_CACHE_DIR"] = str(tmp / "cache")
    try:
        scene = cached_scene("office", 5, 40.0, 4)
    finally:
        if old is None:
            os.environ.pop("SPBTRACK_CACHE_DIR", None)
        else:
            os.environ["SPBTRACK_CACHE_DIR"] = old
    options = PipelineOptions(
        site_path=scene / "site.yaml", run_dir=tmp / "run", speed=1.0, dashboard=True, dashboard_port=0
    )
    stop = threading.Event()
    with Pipeline(options) as p:

        def poll() -> None:
            while not stop.wait(0.2):
                p.poll()

        th = threading.Thread(target=poll, daemon=True)
        th.start()
        try:
            yield p
        finally:
            stop.set()
            th.join(5)


def _json(url: str) -> dict:  # type: ignore[type-arg]
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return json.loads(r.read())  # type: ignore[no-any-return]
    except OSError as exc:  # a loaded machine: the next poll may answer
        return {"error": str(exc)}


def _wait(cond, timeout_s: float) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.5)
    return bool(cond())


def test_demo_dashboard_history_has_data(demo: Pipeline) -> None:
    assert demo.dashboard_url
    url = f"{demo.dashboard_url.rstrip('/')}/api/history?site={demo.site_id}"
    last: dict = {}  # type: ignore[type-arg]

    def has_data() -> bool:
        nonlocal last
        last = _json(url)
        return bool(last.get("available")) and len(last.get("series", [])) > 0

    assert _wait(has_data, 40.0), last


@pytest.mark.browser
def test_demo_dashboard_in_headless_chromium(demo: Pipeline, tmp_path: Path) -> None:
    assert demo.dashboard_url
    with browser(tmp_path / "chromium-profile") as ctx:
        page = ctx.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{demo.dashboard_url}?site={demo.site_id}")
        page.wait_for_function("document.getElementById('status').textContent === 'connected'", timeout=20000)
        # The history panel shows minutes with data (it refreshes while the page is open).
        page.wait_for_function(
            "/^[1-9][0-9]* minutes? with data/.test(document.getElementById('history-note').textContent)",
            timeout=45000,
        )
        # Each service of the demo is listed with its health status.
        page.wait_for_function(
            """() => { const rows = [...document.querySelectorAll('#health tr.svc')];
               const names = new Set(rows.map(r => r.dataset.service));
               return ['detector', 'tracker', 'counting', 'ingestor'].every(n => names.has(n))
                 && rows.every(r => ['ok', 'degraded', 'down'].includes(r.dataset.status)); }""",
            timeout=20000,
        )
        out_dir = REPO_ROOT / "test-output"
        out_dir.mkdir(exist_ok=True)
        page.screenshot(path=str(out_dir / "demo-dashboard.png"))
        assert not errors, errors
