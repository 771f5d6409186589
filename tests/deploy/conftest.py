"""Fixtures of the deploy tests: a deployment's certificates and the production router on loopback."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import AbstractContextManager, ExitStack

import pytest

from shared.transport import ZenohTransport, open_transport
from tests.deploy.secure_router import SITE, Certs, Connect, load_make_certs, running_router, tls_client


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    """A deployment's certificates (CA, router for 127.0.0.1/localhost, one per service), from make-certs."""
    out = tmp_path_factory.mktemp("certs")
    written: Certs = load_make_certs().generate(out, SITE, router_dns=["localhost"], router_ips=["127.0.0.1"])
    return written


@pytest.fixture(scope="module")
def rogue_pki(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    """Certificates from another CA, with the same common names as the real ones."""
    out = tmp_path_factory.mktemp("rogue")
    written: Certs = load_make_certs().generate(
        out, SITE, router_dns=["localhost"], router_ips=["127.0.0.1"], services=("tracker",)
    )
    return written


@pytest.fixture
def secure_router(pki: Certs) -> Iterator[str]:
    """The production router config running in this process on a free loopback port; yields its endpoint."""
    with running_router(pki) as endpoint:
        yield endpoint


@pytest.fixture
def connect(secure_router: str, pki: Certs) -> Iterator[Connect]:
    """Opens a client session as ``<service>-hq``; every session is closed in teardown (before the router)."""
    with ExitStack() as stack:

        def open_as(service: str) -> ZenohTransport:
            cert, key = pki[f"{service}-{SITE}"]
            cm: AbstractContextManager[ZenohTransport] = open_transport(
                tls_client(secure_router, pki["ca"][0], cert, key)
            )
            return stack.enter_context(cm)

        yield open_as
