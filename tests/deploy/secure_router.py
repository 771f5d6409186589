"""A router running ``deploy/zenoh/router.json5`` on loopback, and the certificates from ``make-certs.py``."""

from __future__ import annotations

import importlib.util
import json
import socket
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Any

import json5
import zenoh

from shared.config import TransportConfig
from shared.transport import ZenohTransport

REPO_ROOT = Path(__file__).resolve().parents[2]
ROUTER_CONFIG = REPO_ROOT / "deploy" / "zenoh" / "router.json5"
MAKE_CERTS = REPO_ROOT / "deploy" / "certs" / "make-certs.py"
SITE = "hq"
SERVICES = ("ingestor", "detector", "tracker", "counting", "dashboard", "mqtt")

Certs = dict[str, tuple[Path, Path]]
"""``name -> (certificate, key)`` as ``make-certs.generate`` returns them."""


def load_make_certs() -> ModuleType:
    """The production certificate script, imported as a module."""
    spec = importlib.util.spec_from_file_location("spb_make_certs", MAKE_CERTS)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve the module by name
    spec.loader.exec_module(module)
    return module


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def production_router_config() -> dict[str, Any]:
    """``deploy/zenoh/router.json5`` as a dict."""
    data = json5.loads(ROUTER_CONFIG.read_text(encoding="utf-8"))
    assert isinstance(data, dict)
    return data


def router_config_for_test(certs: Certs, port: int) -> dict[str, Any]:
    """The production router config with this test's certificates and a loopback port; nothing else changed."""
    cfg = production_router_config()
    cfg["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    tls = cfg["transport"]["link"]["tls"]
    router_cert, router_key = certs["router"]
    tls["root_ca_certificate"] = str(certs["ca"][0])
    tls["listen_certificate"] = str(router_cert)
    tls["listen_private_key"] = str(router_key)
    tls["connect_certificate"] = str(router_cert)
    tls["connect_private_key"] = str(router_key)
    return cfg


def router_config_for_site(
    certs: Certs, port: int, site: str, linked: list[str], connect: list[str] | None = None
) -> dict[str, Any]:
    """The production router config turned into another site's, as the file's header tells operators to do.

    Every ``hq`` key segment and ``-hq`` common name becomes ``site``; the linked routers' names are ``linked``;
    ``connect`` lists the routers this one links to.
    """
    cfg = router_config_for_test(certs, port)
    acl = cfg["access_control"]
    for rule in acl["rules"]:
        rule["key_exprs"] = ["/".join(site if p == SITE else p for p in ke.split("/")) for ke in rule["key_exprs"]]
    for subject in acl["subjects"]:
        if subject["id"] == "linked-routers":
            subject["cert_common_names"] = list(linked)
        else:
            subject["cert_common_names"] = [
                cn.removesuffix(f"-{SITE}") + f"-{site}" for cn in subject["cert_common_names"]
            ]
    cfg["connect"]["endpoints"] = list(connect or [])
    return cfg


def tls_client(endpoint: str, ca: Path, cert: Path | None, key: Path | None, timeout_ms: int = 5000) -> TransportConfig:
    """A client transport config with mutual TLS."""
    return TransportConfig(
        mode="client",
        connect=[endpoint],
        connect_timeout_ms=timeout_ms,
        connect_retry_ms=100,
        lease_ms=1000,
        tls_root_ca=ca,
        tls_cert=cert,
        tls_key=key,
    )


Connect = Callable[[str], ZenohTransport]


def wait_until(predicate: Callable[[], bool], timeout_s: float, period_s: float = 0.02) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return predicate()
        time.sleep(period_s)


@contextmanager
def running_router(certs: Certs, config: dict[str, Any] | None = None, port: int | None = None) -> Iterator[str]:
    """A router in this process on loopback, by default the production config on a free port; yields its endpoint.

    Args:
        certs: the certificates it uses (when ``config`` is None).
        config: a full router config (its listen port must be ``port``).
        port: the listen port of ``config``.
    """
    if config is None:
        port = free_port()
        config = router_config_for_test(certs, port)
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
    try:
        yield f"tls/127.0.0.1:{port}"
    finally:
        session.close()
