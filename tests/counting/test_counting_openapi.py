"""The count history API's OpenAPI document against the running server: the same routes, the same parameters,
answers that validate against the documented schemas, and the documented refusals."""

from __future__ import annotations

import json
import urllib.parse
from typing import Any

import jsonschema
import pytest

from services.counting.api import HistoryApi
from services.counting.openapi import ENDPOINTS, openapi_document
from tests.counting.test_counting_api import api, request  # noqa: F401  (the module's fixture: a server with data)

EXAMPLES: dict[str, str] = {
    "resolution": "hour",
    "since_s": "0",
    "until_s": "4398046511104",
    "site": "hq",
    "kind": "line",
    "target": "door",
    "format": "json",
    "limit": "5",
}


def _doc(api: HistoryApi) -> dict[str, Any]:  # noqa: F811
    status, ctype, body = request(api, "GET", "/openapi.json")
    assert status == 200 and ctype.startswith("application/json")
    doc = json.loads(body)
    assert doc == json.loads(json.dumps(openapi_document(api.url)))
    return doc


def test_the_document_is_served_and_names_exactly_the_implemented_routes(api: HistoryApi) -> None:  # noqa: F811
    doc = _doc(api)
    assert doc["openapi"] == "3.1.0" and doc["servers"] == [{"url": api.url}]
    for path in doc["paths"]:
        assert request(api, "GET", path)[0] == 200, path
    for path in ("/api/v1/count", "/api/v2/counts", "/openapi.yaml", "/"):
        assert request(api, "GET", path)[0] == 404, path


@pytest.mark.parametrize("endpoint", ENDPOINTS, ids=[e.path for e in ENDPOINTS])
def test_each_documented_parameter_is_taken_and_an_undocumented_one_refused(
    api: HistoryApi,  # noqa: F811
    endpoint: Any,
) -> None:
    doc = _doc(api)
    op = doc["paths"][endpoint.path]["get"]
    names = [p["name"] for p in op["parameters"]]
    query = urllib.parse.urlencode({n: EXAMPLES[n] for n in names})
    status, ctype, body = request(api, "GET", endpoint.path + ("?" + query if query else ""))
    assert status == 200, body
    media = op["responses"]["200"]["content"]
    assert ctype.split(";")[0] in media
    if ctype.startswith("application/json"):
        jsonschema.validate(json.loads(body), media["application/json"]["schema"])
    for p in op["parameters"]:
        if "enum" in p["schema"] or "maximum" in p["schema"]:
            bad = "nope" if "enum" in p["schema"] else str(p["schema"]["maximum"] * 10)
            status, _, body = request(api, "GET", f"{endpoint.path}?{p['name']}={bad}")
            assert status == 400, (p["name"], body)
            jsonschema.validate(json.loads(body), op["responses"]["400"]["content"]["application/json"]["schema"])
    status, _, _ = request(api, "GET", f"{endpoint.path}?undocumented=1")
    assert status == 400


def test_a_csv_history_is_documented_and_served(api: HistoryApi) -> None:  # noqa: F811
    op = _doc(api)["paths"]["/api/v1/history"]["get"]
    assert "text/csv" in op["responses"]["200"]["content"]
    status, ctype, body = request(api, "GET", "/api/v1/history?format=csv&since_s=0")
    assert status == 200 and ctype.startswith("text/csv") and body.splitlines()[0].startswith(b"site,")
