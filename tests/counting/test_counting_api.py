"""The counting HTTP API over a real socket: every bad query is a 400 with a JSON error, never a 5xx."""

from __future__ import annotations

import http.client
import json
import time
import urllib.parse
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.counting.api import HistoryApi
from services.counting.service import CountingService, CountingServiceConfig
from shared.codec import encode
from shared.config import MetricsConfig, SiteConfig
from shared.messages import Track, TrackFrame, TrackState
from shared.transport_memory import MemoryBus, MemoryTransport

SITE = SiteConfig.model_validate(
    {
        "site": "hq",
        "lines": [{"id": "door", "a": [0.0, -2.0], "b": [0.0, 2.0]}],
        "zones": [{"id": "hall", "polygon": [[-6.0, -3.0], [-1.0, -3.0], [-1.0, 3.0], [-6.0, 3.0]]}],
    }
)
ENDPOINTS = ["/api/v1/counts", "/api/v1/history", "/api/v1/events"]
PARAMS = ["since_s", "until_s", "limit", "site", "kind", "target", "resolution", "format", "other"]


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[HistoryApi]:
    tmp: Path = tmp_path_factory.mktemp("api")
    cfg = CountingServiceConfig(
        sites=[], state_path=tmp / "s.json", history_path=tmp / "h.sqlite", metrics=MetricsConfig(enabled=False)
    )
    svc = CountingService(cfg, [SITE], MemoryTransport(MemoryBus()))
    now = time.time_ns()
    for k in range(12):
        box = (3.0 - 0.5 * k, 0.0, 0.85, 0.5, 0.5, 1.7, 0.0)
        t = Track(
            id=1,
            state=TrackState.ACTIVE,
            box=box,
            velocity_mps=(0.0, 0.0),
            acceleration_mps2=(0.0, 0.0),
            score=0.9,
            age_s=1.0,
            hits=5,
            since_update_s=0.0,
        )
        svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=now - (12 - k) * 100_000_000, seq=k + 1, tracks=[t])))
    server = HistoryApi(svc.history, svc.counts)
    try:
        yield server
    finally:
        server.close()
        svc.close()


def request(api: HistoryApi, method: str, path: str) -> tuple[int, str, bytes]:
    conn = http.client.HTTPConnection(api.address[0], api.address[1], timeout=10)
    try:
        conn.request(method, path)
        resp = conn.getresponse()
        return resp.status, resp.getheader("Content-Type") or "", resp.read()
    finally:
        conn.close()


@pytest.mark.parametrize(
    "path",
    [
        "/api/v1/events?since_s=inf",
        "/api/v1/events?since_s=1e30",
        "/api/v1/events?limit=1e309",
        "/api/v1/events?since_s=nan",
        "/api/v1/events?until_s=-inf",
        "/api/v1/events?limit=0",
        "/api/v1/events?limit=abc",
        "/api/v1/events?limit=2.5",
        "/api/v1/events?since_s=5&until_s=1",
        "/api/v1/history?since_s=inf",
        "/api/v1/history?until_s=1e30",
        "/api/v1/history?since_s=1&since_s=2",
        "/api/v1/history?resolution=week",
        "/api/v1/history?site=..%2Fetc",
        "/api/v1/history?target=" + "x" * 300,
        "/api/v1/history?format=xml",
        "/api/v1/history?color=red",
        "/api/v1/counts?since_s=1",
    ],
)
def test_bad_query_parameters_are_a_400_with_a_json_error(api: HistoryApi, path: str) -> None:
    status, ctype, body = request(api, "GET", path)
    assert status == 400, (path, status, body)
    assert ctype.startswith("application/json")
    error = json.loads(body)["error"]
    assert isinstance(error, str) and error
    assert "Traceback" not in error and "Error" not in error  # a message for the client, no exception text


def test_unknown_routes_and_methods_are_json(api: HistoryApi) -> None:
    status, ctype, body = request(api, "GET", "/api/v2/nothing")
    assert status == 404 and ctype.startswith("application/json") and json.loads(body)["error"]
    status, ctype, body = request(api, "POST", "/api/v1/counts")
    assert status == 405 and ctype.startswith("application/json") and json.loads(body)["error"]


def test_good_queries_still_answer(api: HistoryApi) -> None:
    now = int(time.time())
    status, _, body = request(api, "GET", f"/api/v1/history?since_s={now - 600}&until_s={now + 60}&kind=line")
    assert status == 200 and sum(r["n_in"] for r in json.loads(body)["rows"]) == 1
    status, _, body = request(api, "GET", f"/api/v1/events?since_s={now - 600}&limit=10")
    assert status == 200 and len(json.loads(body)["events"]) >= 1
    status, _, body = request(api, "GET", "/api/v1/counts")
    assert status == 200 and json.loads(body)["sites"]["hq"]["lines"]["door"]["in"] == 1
    status, _, body = request(api, "GET", "/api/v1/history?since_s=0&until_s=1000.0&format=csv")
    assert status == 200 and body.startswith(b"site,kind,target")


_numbers = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["inf", "-inf", "nan", "NaN", "1e309", "1e30", "-0", "0x10", "1_000", " 5", "", "+3"]),
)
_values = st.one_of(_numbers, st.text(max_size=40), st.sampled_from(["line", "zone", "minute", "hour", "csv", "hq"]))
_query = st.lists(st.tuples(st.sampled_from(PARAMS), _values), max_size=6)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(endpoint=st.sampled_from(ENDPOINTS), query=_query)
def test_no_query_makes_the_server_fail(api: HistoryApi, endpoint: str, query: list[tuple[str, str]]) -> None:
    path = endpoint + ("?" + urllib.parse.urlencode(query) if query else "")
    status, ctype, body = request(api, "GET", path)
    assert status < 500, (path, status, body)
    assert ctype.startswith(("application/json", "text/csv")), (path, ctype)
    if status >= 400:
        assert json.loads(body)["error"]
