"""The embedded default's router config listens on loopback only; the production router stays mutual TLS."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from services.router import RouterConfig
from shared.config import load_config

REPO_ROOT = Path(__file__).resolve().parents[2]


def _host(endpoint: str) -> str:
    match = re.fullmatch(r"(\w+)/(.+):(\d+)", endpoint)
    assert match, endpoint
    return match.group(2).strip("[]")


def test_example_router_config_listens_on_loopback_only() -> None:
    cfg = load_config(RouterConfig, REPO_ROOT / "deploy" / "config" / "router.yaml")
    assert cfg.listen, "the example router config listens nowhere"
    for endpoint in cfg.listen:
        assert _host(endpoint) in ("127.0.0.1", "localhost", "::1"), f"{endpoint} is reachable from other machines"
    assert all(_host(e) in ("127.0.0.1", "localhost", "::1") for e in RouterConfig().listen)


def test_production_router_stays_mutual_tls() -> None:
    text = (REPO_ROOT / "deploy" / "zenoh" / "router.json5").read_text(encoding="utf-8")
    # The file is JSON5 with comments; the fields checked here are plain JSON values.
    body = re.sub(r"^\s*//.*$", "", text, flags=re.MULTILINE)
    assert re.search(r'"?protocols"?\s*:\s*\[\s*"tls"\s*\]', body), "link protocols are not restricted to tls"
    assert re.search(r'"?enable_mtls"?\s*:\s*true', body), "mutual TLS is not on"
    assert re.search(r'"?access_control"?\s*:', body), "no access control block"
    assert re.search(r"tls/", body) and not re.search(r'"tcp/', body), "a plain TCP listener is configured"
    # docker-compose mounts the production config for the router other containers reach, never router.yaml.
    compose = yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text(encoding="utf-8"))
    assert "router.yaml" not in json.dumps(compose)
    assert any("router.json5" in json.dumps(svc) for svc in compose["services"].values())
