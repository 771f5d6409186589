"""The real headless browser of the tests: Debian's chromium driven by Playwright (never a downloaded browser)."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

#: Flags for chromium as root on a machine without network (no sandbox, no background connections).
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


def chromium_path() -> str:
    """Debian's chromium (or ``$SPBTRACK_CHROMIUM``); skips the test with a message when it is absent."""
    path = os.environ.get("SPBTRACK_CHROMIUM", "/usr/bin/chromium")
    if Path(path).exists():
        return path
    found = shutil.which("chromium")
    if found is None:
        pytest.skip(
            f"chromium not found at {path}: install it with 'apt-get install -y chromium chromium-driver' "
            "(or set SPBTRACK_CHROMIUM); the browser test runs in CI"
        )
    return found


@contextmanager
def browser(profile_dir: Path, width: int = 1400, height: int = 900) -> Iterator[Any]:
    """A Playwright browser context on chromium with a fresh profile in ``profile_dir``; closed on exit."""
    executable = chromium_path()
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e .[dev])")
    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(profile_dir),
            executable_path=executable,
            headless=True,
            args=list(CHROMIUM_FLAGS),
            viewport={"width": width, "height": height},
        )
        try:
            yield ctx
        finally:
            ctx.close()
