"""Real processes for the fault suite: a router on a free loopback port, services as `spbtrack` subprocesses.

Everything runs as an operator would run it: each service is its own OS process started with the project's own
command line and a YAML config, talking through a real Zenoh router process (explicit endpoint, multicast off);
faults are real signals (SIGKILL, SIGSTOP/SIGCONT) and real restarts. A :class:`Proc` keeps its process's log in
the test's folder and reads the Prometheus endpoint the service announced in its log (metrics on port 0).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
from prometheus_client.parser import text_string_to_metric_families

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(cond: Callable[[], Any], timeout_s: float, what: str, interval_s: float = 0.05) -> Any:
    """Poll ``cond`` until it returns a truthy value (returned) or ``timeout_s`` passes (AssertionError)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(interval_s)


def transport_doc(endpoint: str, **extra: Any) -> dict[str, Any]:
    """The ``transport`` block of a service config for a test router (client, explicit endpoint, quick lease)."""
    return {"mode": "client", "connect": [endpoint], "connect_timeout_ms": 10000, "lease_ms": 1000, **extra}


class Proc:
    """One service process: ``spbtrack <argv...>`` in ``folder`` with its log in ``folder/<name>.log``.

    Args:
        name: a short name for the log file and messages.
        argv: the arguments after ``spbtrack``.
        folder: the working directory (configs and state files live there).
        env: extra environment variables.
    """

    def __init__(self, name: str, argv: list[str], folder: Path, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = argv
        self.folder = folder
        self.env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), **(env or {})}
        self.log_path = folder / f"{name}.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    def start(self) -> Proc:
        """Start (or restart) the process; its output is appended to the log."""
        folder = self.folder
        folder.mkdir(parents=True, exist_ok=True)
        self._log_offset = self.log_path.stat().st_size if self.log_path.exists() else 0
        with open(self.log_path, "ab") as log_file:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services", *self.argv],
                cwd=folder,
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
            )
        self.starts += 1
        return self

    @property
    def pid(self) -> int:
        """The running process's pid."""
        assert self.proc is not None, f"{self.name} was never started"
        return self.proc.pid

    def alive(self) -> bool:
        """True while the process runs (a stopped process is alive)."""
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: signal.Signals) -> None:
        """Send ``sig`` to the process."""
        os.kill(self.pid, sig)

    def kill(self) -> None:
        """SIGKILL and reap."""
        if self.alive():
            self.signal(signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait(timeout=10)

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """SIGTERM (SIGCONT first, in case it is stopped), wait, SIGKILL if it hangs; returns the exit code."""
        if self.proc is None:
            return None
        if self.alive():
            self.signal(signal.SIGCONT)
            self.signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode

    def log_text(self, since_start: bool = False) -> str:
        """The log so far (of every start, or only of the latest)."""
        if not self.log_path.exists():
            return ""
        data = self.log_path.read_bytes()
        if since_start:
            data = data[self._log_offset :]
        return data.decode("utf-8", "replace")

    def log_records(self, since_start: bool = True) -> list[dict[str, Any]]:
        """The JSON log lines (services log JSON when not on a terminal)."""
        out = []
        for line in self.log_text(since_start).splitlines():
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except ValueError:
                    continue
        return out

    def metrics_port(self, timeout_s: float = 30.0) -> int:
        """The Prometheus port this start announced in its log."""

        def find() -> int | None:
            for rec in self.log_records():
                if "metrics_port" in rec:
                    return int(rec["metrics_port"])
            if not self.alive():
                raise AssertionError(f"{self.name} exited ({self.proc and self.proc.returncode}):\n{self.log_text()}")
            return None

        return int(wait_until(find, timeout_s, f"{self.name}'s metrics port"))

    def metrics(self) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        """A scrape of the Prometheus endpoint: ``{(sample name, sorted labels): value}``."""
        port = self.metrics_port()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            text = r.read().decode()
        out = {}
        for family in text_string_to_metric_families(text):
            for s in family.samples:
                out[(s.name, tuple(sorted(s.labels.items())))] = float(s.value)
        return out

    def metric(self, name: str, **labels: str) -> float:
        """The sum of every sample named ``name`` whose labels include ``labels`` (0 when none)."""
        total = 0.0
        for (sample, lbls), value in self.metrics().items():
            if sample == name and all((k, v) in lbls for k, v in labels.items()):
                total += value
        return total

    def __enter__(self) -> Proc:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class RouterProc(Proc):
    """A Zenoh router as its own process on a free loopback port (so that it can be killed and restarted)."""

    def __init__(self, folder: Path, port: int | None = None) -> None:
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        super().__init__("router", ["router", "--listen", self.endpoint], folder)

    def start(self) -> RouterProc:
        """Start the router and wait until it accepts connections."""
        super().start()

        def accepting() -> bool:
            if not self.alive():
                raise AssertionError(f"router exited:\n{self.log_text()}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return True
            except OSError:
                return False

        wait_until(accepting, 30.0, "the router to listen")
        return self


def write_yaml(path: Path, doc: dict[str, Any]) -> Path:
    """Write ``doc`` as YAML to ``path``; returns the path."""
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path
