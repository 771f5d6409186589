"""Synthetic people walking through overlapping sensor views: DetectionFrames with known ground truth.

A test helper (the site tests and the site benchmarks use it) to drive the tracker service over a real transport.
Each person walks a straight segment at constant speed; each sensor sees the people within ``range_m`` of its
position and reports a noisy box for each (independent noise per sensor, an optional miss rate), so overlapping
sensors report the same person twice, as real ones do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.messages import DetectionFrame


@dataclass(frozen=True)
class Walker:
    """A person walking from ``start`` to ``end`` (site frame, metres) at ``speed_mps``, from ``t0_s``."""

    pid: int
    start: tuple[float, float]
    end: tuple[float, float]
    speed_mps: float = 1.2
    t0_s: float = 0.0

    def position(self, t_s: float) -> tuple[float, float] | None:
        """Where the person is at scene time ``t_s``; None before the start or after the end."""
        dx, dy = self.end[0] - self.start[0], self.end[1] - self.start[1]
        length = math.hypot(dx, dy)
        travelled = (t_s - self.t0_s) * self.speed_mps
        if travelled < 0 or travelled > length:
            return None
        f = travelled / length if length else 0.0
        return self.start[0] + f * dx, self.start[1] + f * dy

    def heading_rad(self) -> float:
        """Walking direction, radians."""
        return math.atan2(self.end[1] - self.start[1], self.end[0] - self.start[0])


@dataclass(frozen=True)
class SimSensor:
    """A sensor at ``xy`` seeing people within ``range_m``; its scans start ``phase_s`` after the slot boundary."""

    id: str
    xy: tuple[float, float]
    range_m: float = 6.5
    noise_m: float = 0.05
    miss_rate: float = 0.0
    phase_s: float = 0.0


class Scene:
    """People and sensors; :meth:`frames` gives every sensor's DetectionFrame at one scene time."""

    def __init__(self, site: str, walkers: list[Walker], sensors: list[SimSensor], seed: int = 0) -> None:
        self.site = site
        self.walkers = walkers
        self.sensors = sensors
        self.rng = np.random.default_rng(seed)
        self._seq = dict.fromkeys((s.id for s in sensors), 0)

    def truth(self, t_s: float) -> dict[int, tuple[float, float]]:
        """Ground-truth positions of the people present at ``t_s``."""
        out = {}
        for w in self.walkers:
            p = w.position(t_s)
            if p is not None:
                out[w.pid] = p
        return out

    def boxes(self, sensor: SimSensor, t_s: float) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Noisy boxes and scores of the people ``sensor`` sees at ``t_s``."""
        rows = []
        for w in self.walkers:
            p = w.position(t_s)
            if p is None or math.hypot(p[0] - sensor.xy[0], p[1] - sensor.xy[1]) > sensor.range_m:
                continue
            if sensor.miss_rate and self.rng.random() < sensor.miss_rate:
                continue
            nx, ny = self.rng.normal(0.0, sensor.noise_m, 2)
            rows.append([p[0] + nx, p[1] + ny, 0.85, 0.5, 0.6, 1.7, w.heading_rad()])
        boxes = np.array(rows, dtype=np.float32).reshape(-1, 7)
        scores = np.clip(self.rng.normal(0.85, 0.05, len(rows)), 0.3, 1.0).astype(np.float32)
        return boxes, scores

    def frames(self, t_s: float, epoch_ns: int, now_ns: int) -> list[DetectionFrame]:
        """Every sensor's DetectionFrame for the scan starting at scene time ``t_s`` (+ its phase).

        Args:
            t_s: scene time of the slot.
            epoch_ns: wall-clock time of scene time 0.
            now_ns: host time to stamp as received by the detector.
        """
        out = []
        for s in self.sensors:
            ts = t_s + s.phase_s
            boxes, scores = self.boxes(s, ts)
            self._seq[s.id] += 1
            out.append(
                DetectionFrame(
                    site=self.site,
                    sensor=s.id,
                    seq=self._seq[s.id],
                    stamp_ns=epoch_ns + int(ts * 1e9),
                    detector="synthetic",
                    detector_version="1",
                    boxes=boxes,
                    scores=scores,
                    received_ns=now_ns,
                    inference_ms=0.0,
                )
            )
        return out


def crowd(
    n: int, area_m: tuple[float, float, float, float], seed: int = 0, speed_mps: float = 1.2, duration_s: float = 60.0
) -> list[Walker]:
    """``n`` people crossing the rectangle ``(x0, y0, x1, y1)`` back and forth on random straight paths."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = area_m
    walkers: list[Walker] = []
    for pid in range(n):
        a = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
        ang = float(rng.uniform(-math.pi, math.pi))
        length = speed_mps * duration_s
        b = (a[0] + length * math.cos(ang), a[1] + length * math.sin(ang))
        walkers.append(_Bouncing(pid, a, b, speed_mps, 0.0, area_m))
    return walkers


@dataclass(frozen=True)
class _Bouncing(Walker):
    area_m: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)

    def position(self, t_s: float) -> tuple[float, float] | None:
        if t_s < self.t0_s:
            return None
        x0, y0, x1, y1 = self.area_m
        d = self.speed_mps * (t_s - self.t0_s)
        ang = self.heading_rad()
        px = self.start[0] + d * math.cos(ang) - x0
        py = self.start[1] + d * math.sin(ang) - y0
        return x0 + _fold(px, x1 - x0), y0 + _fold(py, y1 - y0)


def _fold(v: float, size: float) -> float:
    period = 2 * size
    r = v % period
    return r if r <= size else period - r
