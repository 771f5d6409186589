"""Fixtures of the fault suite: a router process per test, and every started service stopped in teardown."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.faults.harness import Proc, RouterProc


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "tests/faults/" in str(item.fspath).replace("\\", "/"):
            item.add_marker(pytest.mark.faults)
            item.add_marker(pytest.mark.integration)


@pytest.fixture
def router_proc(tmp_path: Path) -> Iterator[RouterProc]:
    """A Zenoh router in its own process on a free loopback port."""
    r = RouterProc(tmp_path / "router").start()
    try:
        yield r
    finally:
        r.kill()


@pytest.fixture
def procs() -> Iterator[list[Proc]]:
    """Append started processes here; each is stopped (SIGCONT, SIGTERM, then SIGKILL) in teardown."""
    started: list[Proc] = []
    try:
        yield started
    finally:
        for p in reversed(started):
            p.stop()
