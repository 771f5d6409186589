"""The references a run is validated against: CSV files of manual counts, or a generated scene's ground truth.

Manual counts (``--counts FILE``): a CSV file with a header row naming at least the columns ``time``, ``line`` and
``direction`` (any order, any case; other columns such as a note are ignored). Blank lines and lines starting with
``#`` are skipped. Each row is one person crossing one line:

* ``time``: either a number, the seconds since the start of the recording (its first scan), or an ISO-8601
  date and time (``2026-12-17T09:30:05.2+01:00``, ``...Z``); a time without an offset is read in the site's
  ``timezone`` (``site.yaml``, default UTC);
* ``line``: a line id of the site config;
* ``direction``: ``in`` or ``out`` (as the counting service names them: ``in`` is a right-to-left crossing of the
  line ``a -> b``).

Manual occupancy (``--occupancy FILE``, optional): the same rules with the columns ``time``, ``zone`` and ``count``
(persons in the zone at that instant, a whole number >= 0).

A bad row is an error naming the file and its line number; so is a row outside the recording's span.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from services.simulator.groundtruth import GroundTruth
from services.validate.core import DIRECTIONS, Crossing, OccupancySample


class ReferenceInputError(ValueError):
    """A reference file is missing or malformed; the message names the file (and the line)."""


@dataclass(frozen=True)
class TimeValue:
    """A parsed ``time`` cell: an absolute stamp, or seconds since the recording start."""

    stamp_ns: int | None = None
    offset_s: float | None = None

    def resolve(self, start_ns: int) -> int:
        """The absolute stamp, ns since the Unix epoch."""
        if self.stamp_ns is not None:
            return self.stamp_ns
        assert self.offset_s is not None
        return start_ns + round(self.offset_s * 1e9)


@dataclass(frozen=True)
class CountRow:
    """One row of a manual counts file, with its line number in the file."""

    lineno: int
    time: TimeValue
    line: str
    direction: str


@dataclass(frozen=True)
class OccupancyRow:
    """One row of a manual occupancy file, with its line number in the file."""

    lineno: int
    time: TimeValue
    zone: str
    count: int


def parse_time(text: str, tz: ZoneInfo) -> TimeValue:
    """A ``time`` cell: seconds since the recording start (a number >= 0) or an ISO-8601 date and time.

    Raises:
        ValueError: neither.
    """
    text = text.strip()
    if not text:
        raise ValueError("time is empty")
    try:
        seconds = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(seconds) or seconds < 0:
            raise ValueError(f"time {text!r}: seconds from the recording start must be a finite number >= 0")
        return TimeValue(offset_s=seconds)
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(
            f"time {text!r} is neither seconds from the recording start nor an ISO-8601 date and time "
            "(e.g. 2026-12-17T09:30:05+01:00)"
        ) from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=tz)
    # Whole microseconds as integers: a float timestamp would lose sub-microsecond steps of a 2026 epoch value.
    epoch = datetime(1970, 1, 1, tzinfo=ZoneInfo("UTC"))
    delta = when - epoch
    return TimeValue(stamp_ns=(delta.days * 86400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000)


def site_zone(name: str) -> ZoneInfo:
    """The site's IANA time zone.

    Raises:
        ReferenceInputError: unknown zone name.
    """
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError) as exc:
        raise ReferenceInputError(f"site timezone {name!r} is not a known IANA time zone") from exc


def _rows(path: Path, required: tuple[str, ...]) -> list[tuple[int, dict[str, str]]]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ReferenceInputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ReferenceInputError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from exc
    numbered = [
        (n, line) for n, line in enumerate(text.splitlines(), start=1) if line.strip() and not line.startswith("#")
    ]
    if not numbered:
        raise ReferenceInputError(f"{path}: empty; expected a header row with the columns {', '.join(required)}")
    try:
        parsed = list(csv.reader([line for _, line in numbered], strict=True))
    except csv.Error as exc:
        raise ReferenceInputError(f"{path}: not CSV: {exc}") from exc
    header = [h.strip().lower() for h in parsed[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise ReferenceInputError(
            f"{path}:{numbered[0][0]}: the header row lacks the column(s) {', '.join(missing)} "
            f"(expected {', '.join(required)}; got {', '.join(header) or 'nothing'})"
        )
    if len(set(header)) != len(header):
        raise ReferenceInputError(f"{path}:{numbered[0][0]}: the header row repeats a column name")
    out = []
    for (n, _), cells in zip(numbered[1:], parsed[1:], strict=True):
        if len(cells) != len(header):
            raise ReferenceInputError(f"{path}:{n}: {len(cells)} fields, the header has {len(header)}")
        out.append((n, {h: c.strip() for h, c in zip(header, cells, strict=True)}))
    return out


def load_counts_csv(path: Path | str, lines: list[str], tz: ZoneInfo) -> list[CountRow]:
    """Read a manual counts file (see the module doc); ``lines`` are the site's line ids.

    Raises:
        ReferenceInputError: naming the file and the line of the first bad row.
    """
    p = Path(path)
    out = []
    for n, row in _rows(p, ("time", "line", "direction")):
        try:
            when = parse_time(row["time"], tz)
        except ValueError as exc:
            raise ReferenceInputError(f"{p}:{n}: {exc}") from None
        if row["line"] not in lines:
            known = ", ".join(lines) or "none"
            raise ReferenceInputError(f"{p}:{n}: line {row['line']!r} is not a line of the site (lines: {known})")
        direction = row["direction"].lower()
        if direction not in DIRECTIONS:
            raise ReferenceInputError(f"{p}:{n}: direction {row['direction']!r} must be 'in' or 'out'")
        out.append(CountRow(n, when, row["line"], direction))
    return out


def load_occupancy_csv(path: Path | str, zones: list[str], tz: ZoneInfo) -> list[OccupancyRow]:
    """Read a manual occupancy file (see the module doc); ``zones`` are the site's zone ids.

    Raises:
        ReferenceInputError: naming the file and the line of the first bad row.
    """
    p = Path(path)
    out = []
    for n, row in _rows(p, ("time", "zone", "count")):
        try:
            when = parse_time(row["time"], tz)
        except ValueError as exc:
            raise ReferenceInputError(f"{p}:{n}: {exc}") from None
        if row["zone"] not in zones:
            known = ", ".join(zones) or "none"
            raise ReferenceInputError(f"{p}:{n}: zone {row['zone']!r} is not a zone of the site (zones: {known})")
        try:
            count = int(row["count"])
        except ValueError:
            count = -1
        if count < 0:
            raise ReferenceInputError(f"{p}:{n}: count {row['count']!r} must be a whole number >= 0")
        out.append(OccupancyRow(n, when, row["zone"], count))
    return out


def _check_span(path: Path | str, lineno: int, stamp_ns: int, start_ns: int, end_ns: int, slack_ns: int) -> None:
    if not start_ns - slack_ns <= stamp_ns <= end_ns + slack_ns:
        at = (stamp_ns - start_ns) / 1e9
        raise ReferenceInputError(
            f"{path}:{lineno}: the time is {at:.1f} s from the recording start, outside the recording "
            f"(0 to {(end_ns - start_ns) / 1e9:.1f} s); check the time zone or the time base"
        )


def resolve_counts(path: Path | str, rows: list[CountRow], start_ns: int, end_ns: int, slack_ns: int) -> list[Crossing]:
    """The rows as crossings on the recording's clock.

    Raises:
        ReferenceInputError: a row outside ``[start_ns - slack_ns, end_ns + slack_ns]``.
    """
    out = []
    for r in rows:
        stamp = r.time.resolve(start_ns)
        _check_span(path, r.lineno, stamp, start_ns, end_ns, slack_ns)
        out.append(Crossing(stamp, r.line, r.direction))
    return out


def resolve_occupancy(
    path: Path | str, rows: list[OccupancyRow], start_ns: int, end_ns: int, slack_ns: int
) -> list[OccupancySample]:
    """The rows as occupancy samples on the recording's clock (same span check as :func:`resolve_counts`)."""
    out = []
    for r in rows:
        stamp = r.time.resolve(start_ns)
        _check_span(path, r.lineno, stamp, start_ns, end_ns, slack_ns)
        out.append(OccupancySample(stamp, r.zone, r.count))
    return out


def ground_truth_crossings(gt: GroundTruth) -> list[Crossing]:
    """A generated scene's true line crossings."""
    return [Crossing(c.stamp_ns, c.line, c.direction) for c in gt.crossings]


def ground_truth_occupancy(gt: GroundTruth) -> list[OccupancySample]:
    """A generated scene's true occupancy: every frame, every zone of the scene (0 where nobody is)."""
    zones = list(gt.meta.get("zones", []))
    return [OccupancySample(f.stamp_ns, z, f.occupancy.get(z, 0)) for f in gt.frames for z in zones]
