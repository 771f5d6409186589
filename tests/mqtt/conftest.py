"""Fixtures of the MQTT tests: a real mosquitto broker (skipped with a message when it is not installed)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.mqtt.broker import MOSQUITTO, Mosquitto


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Mosquitto]:
    """mosquitto on a free loopback port."""
    if MOSQUITTO is None:
        pytest.skip("mosquitto is not installed (Debian package 'mosquitto'; make test installs it as root)")
    b = Mosquitto(tmp_path / "broker").start()
    try:
        yield b
    finally:
        b.kill()
