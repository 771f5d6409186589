"""Reading a generated scene's ground truth (the ``ground_truth/`` folder beside its pcaps).

``load_ground_truth(scene_dir)`` returns the frames as arrays (ids, boxes in the site frame, zone membership,
returns per sensor), the counting-line crossings, the people and the generation metadata; ``frame_at(stamp_ns)``
finds the frame nearest a point-frame stamp, and ``true_counts()`` the in/out totals per line.
"""

from __future__ import annotations

import bisect
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt


class GroundTruthError(ValueError):
    """A ground-truth folder is missing or malformed; the message names the file."""


@dataclass(frozen=True)
class GroundTruthFrame:
    """The people of one frame.

    Attributes:
        frame: frame index.
        stamp_ns: the frame's instant (rotation start of every sensor), ns since the Unix epoch.
        ids: int64 (N,) person ids.
        boxes: float64 (N, 7) ``(x, y, z, l, w, h, yaw)`` in the site frame, z the box centre.
        zones: per person, the zones containing its box centre.
        hits: per sensor id, int64 (N,) returns on each person in that sensor's rotation.
        standing: bool (N,) the person is stopped at a spot.
        occupancy: people per zone.
    """

    frame: int
    stamp_ns: int
    ids: npt.NDArray[np.int64]
    boxes: npt.NDArray[np.float64]
    zones: list[list[str]]
    hits: dict[str, npt.NDArray[np.int64]]
    standing: npt.NDArray[np.bool_]
    occupancy: dict[str, int]

    def visible(self, min_hits: int = 1) -> npt.NDArray[np.bool_]:
        """People with at least ``min_hits`` returns on some sensor."""
        if not self.hits:
            return np.zeros(len(self.ids), dtype=bool)
        total = np.max(np.stack(list(self.hits.values())), axis=0)
        return np.asarray(total >= min_hits)


@dataclass(frozen=True)
class Crossing:
    """A person crossing a counting line between frames ``frame - 1`` and ``frame``."""

    frame: int
    stamp_ns: int
    line: str
    id: int
    direction: str


@dataclass
class GroundTruth:
    """A generated scene's ground truth."""

    meta: dict[str, Any]
    frames: list[GroundTruthFrame]
    crossings: list[Crossing]
    people: list[dict[str, Any]]
    _stamps: list[int] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self._stamps = [f.stamp_ns for f in self.frames]

    @property
    def period_ns(self) -> int:
        """Frame period, ns."""
        return int(self.meta["period_ns"])

    def frame_at(self, stamp_ns: int, tolerance_ns: int | None = None) -> GroundTruthFrame | None:
        """The frame whose stamp is nearest ``stamp_ns``, if within ``tolerance_ns`` (default half a period)."""
        if not self.frames:
            return None
        tol = self.period_ns // 2 if tolerance_ns is None else tolerance_ns
        i = bisect.bisect_left(self._stamps, stamp_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(self.frames)), key=lambda j: abs(self._stamps[j] - stamp_ns))
        return self.frames[best] if abs(self._stamps[best] - stamp_ns) <= tol else None

    def true_counts(self) -> dict[tuple[str, str], int]:
        """Number of crossings per ``(line, direction)``, every line of the metadata with both directions."""
        counts = {(line, d): 0 for line in self.meta.get("lines", []) for d in ("in", "out")}
        for c in self.crossings:
            counts[(c.line, c.direction)] = counts.get((c.line, c.direction), 0) + 1
        return counts


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise GroundTruthError(f"cannot read {path}: {exc.strerror or exc}") from exc
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise GroundTruthError(f"{path}:{n}: not JSON: {exc}") from exc
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise GroundTruthError(f"cannot read {path}: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise GroundTruthError(f"{path}: not JSON: {exc}") from exc


def load_ground_truth(scene_dir: Path | str) -> GroundTruth:
    """Load ``<scene_dir>/ground_truth``.

    Raises:
        GroundTruthError: a file is missing or malformed.
    """
    gt_dir = Path(scene_dir) / "ground_truth"
    meta = _read_json(gt_dir / "scene.json")
    people = _read_json(gt_dir / "people.json")
    sensors = list(meta.get("sensors", []))
    frames = []
    for rec in _read_jsonl(gt_dir / "frames.jsonl"):
        try:
            persons = rec["people"]
            boxes = np.array([p["box"] for p in persons], dtype=np.float64).reshape(-1, 7)
            frames.append(
                GroundTruthFrame(
                    frame=int(rec["frame"]),
                    stamp_ns=int(rec["stamp_ns"]),
                    ids=np.array([p["id"] for p in persons], dtype=np.int64),
                    boxes=boxes,
                    zones=[list(p["zones"]) for p in persons],
                    hits={s: np.array([p["hits"][s] for p in persons], dtype=np.int64) for s in sensors},
                    standing=np.array([p["standing"] for p in persons], dtype=bool),
                    occupancy={str(k): int(v) for k, v in rec["occupancy"].items()},
                )
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise GroundTruthError(f"{gt_dir / 'frames.jsonl'}: frame record malformed: {exc!r}") from exc
    crossings = []
    for rec in _read_jsonl(gt_dir / "crossings.jsonl"):
        try:
            crossings.append(
                Crossing(
                    int(rec["frame"]), int(rec["stamp_ns"]), str(rec["line"]), int(rec["id"]), str(rec["direction"])
                )
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise GroundTruthError(f"{gt_dir / 'crossings.jsonl'}: crossing record malformed: {exc!r}") from exc
    return GroundTruth(meta=meta, frames=frames, crossings=crossings, people=people)
