"""The acceptance report: what the pipeline counted against a reference, per line and direction and per zone.

Pure computation, no files and no pipeline: the inputs are the counted crossings and occupancy of a run and the
reference (manual counts or a generated scene's ground truth), all stamped in nanoseconds since the Unix epoch on
the recording's own clock.

Counts, per line and direction:

* ``counted`` and ``reference`` are the totals; ``|counted - reference|`` summed over every line and direction and
  divided by the reference total is ``count_error_pct``, the figure ``spbtrack eval scene`` reports (a total that
  is right hides a missed crossing balanced by an extra one; the matching below shows those);
* ``matched``, ``missed`` and ``extra`` come from a one-to-one matching in time order: the reference and counted
  crossings of one line and direction are walked together, earliest first, and a counted crossing within
  ``tolerance_s`` of a reference crossing matches it; a reference crossing nothing matches is ``missed``, a counted
  one ``extra``. (On a line, matching each reference crossing to the earliest unmatched counted crossing within the
  tolerance gives the largest possible number of matches.)

Pass/fail: the run passes when ``count_error_pct`` is at most the target and every line's own error (its
directions' ``|counted - reference|`` over its reference total) is at most that line's target (the global target
unless one is given for the line); with an occupancy target, every checked zone's mean absolute error must be at
most it too.

Occupancy, per zone: each reference sample (a ground-truth frame, or a row of a manual occupancy file) is compared
with the pipeline's occupancy nearest in time, within ``max_gap``; the mean and largest absolute differences are
reported. Without reference occupancy the zones are reported as not checked.
"""

from __future__ import annotations

import bisect
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

#: The two crossing directions, in report order.
DIRECTIONS: tuple[str, str] = ("in", "out")


@dataclass(frozen=True)
class Crossing:
    """One line crossing, counted or reference.

    Attributes:
        stamp_ns: when it happened, ns since the Unix epoch (recording clock).
        line: line id.
        direction: ``in`` or ``out``.
    """

    stamp_ns: int
    line: str
    direction: str


@dataclass(frozen=True)
class OccupancySample:
    """The number of people in a zone at one instant.

    Attributes:
        stamp_ns: ns since the Unix epoch (recording clock).
        zone: zone id.
        count: persons.
    """

    stamp_ns: int
    zone: str
    count: int


class ValidationTargets(BaseModel):
    """What a run must meet to pass, and how crossings are matched."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    count_error_pct: float = Field(
        5.0, ge=0.0, le=1000.0, description="Largest count error over all lines and directions, percent"
    )
    line_error_pct: dict[str, float] = Field(
        default_factory=dict, description="Per line id, its own largest count error (percent); default the global"
    )
    tolerance_s: float = Field(
        2.0, gt=0.0, le=600.0, description="Largest time between a counted and a reference crossing that match, s"
    )
    occupancy_mae: float | None = Field(
        None, ge=0.0, le=1000.0, description="Largest mean absolute occupancy error per checked zone, persons"
    )


@dataclass(frozen=True)
class MatchResult:
    """The one-to-one matching of one line and direction.

    Attributes:
        matched: ``(reference index, counted index)`` pairs.
        missed: reference indices nothing matched.
        extra: counted indices that matched nothing.
    """

    matched: list[tuple[int, int]]
    missed: list[int]
    extra: list[int]


def match_in_time(reference_ns: list[int], counted_ns: list[int], tolerance_ns: int) -> MatchResult:
    """Match sorted reference stamps to sorted counted stamps one-to-one, in time order, within ``tolerance_ns``.

    Each reference crossing takes the earliest unmatched counted crossing within the tolerance; counted crossings
    too early for it are extra. On a line this greedy order gives the largest number of matches.
    """
    matched: list[tuple[int, int]] = []
    missed: list[int] = []
    extra: list[int] = []
    j = 0
    for i, r in enumerate(reference_ns):
        while j < len(counted_ns) and counted_ns[j] < r - tolerance_ns:
            extra.append(j)
            j += 1
        if j < len(counted_ns) and counted_ns[j] <= r + tolerance_ns:
            matched.append((i, j))
            j += 1
        else:
            missed.append(i)
    extra.extend(range(j, len(counted_ns)))
    return MatchResult(matched, missed, extra)


def error_pct(reference: int, absolute_error: int) -> float:
    """``absolute_error`` as a percentage of ``reference`` (with no reference: 0 when exact, else 100)."""
    if reference:
        return 100.0 * absolute_error / reference
    return 0.0 if absolute_error == 0 else 100.0


def _seconds(stamp_ns: int, start_ns: int) -> float:
    return round((stamp_ns - start_ns) / 1e9, 3)


def count_report(
    counted: list[Crossing],
    reference: list[Crossing],
    lines: list[str],
    targets: ValidationTargets,
    start_ns: int,
) -> dict[str, Any]:
    """The per-line and per-direction count report (see the module doc); times in seconds from ``start_ns``."""
    by_key: dict[tuple[str, str], tuple[list[int], list[int]]] = defaultdict(lambda: ([], []))
    for c in reference:
        by_key[(c.line, c.direction)][0].append(c.stamp_ns)
    for c in counted:
        by_key[(c.line, c.direction)][1].append(c.stamp_ns)
    all_lines = list(dict.fromkeys([*lines, *sorted({k[0] for k in by_key} - set(lines))]))
    tol_ns = round(targets.tolerance_s * 1e9)
    out_lines: dict[str, Any] = {}
    totals = {"reference": 0, "counted": 0, "matched": 0, "missed": 0, "extra": 0}
    abs_err = 0
    for line in all_lines:
        row: dict[str, Any] = {}
        line_ref = line_err = 0
        for direction in DIRECTIONS:
            ref_ns, cnt_ns = (sorted(x) for x in by_key.get((line, direction), ([], [])))
            m = match_in_time(ref_ns, cnt_ns, tol_ns)
            err = abs(len(cnt_ns) - len(ref_ns))
            row[direction] = {
                "reference": len(ref_ns),
                "counted": len(cnt_ns),
                "matched": len(m.matched),
                "missed": len(m.missed),
                "extra": len(m.extra),
                "error_pct": error_pct(len(ref_ns), err),
                "missed_s": [_seconds(ref_ns[i], start_ns) for i in m.missed],
                "extra_s": [_seconds(cnt_ns[j], start_ns) for j in m.extra],
                "reference_s": [_seconds(t, start_ns) for t in ref_ns],
                "counted_s": [_seconds(t, start_ns) for t in cnt_ns],
            }
            for key in ("reference", "counted", "matched", "missed", "extra"):
                totals[key] += row[direction][key]
            line_ref += len(ref_ns)
            line_err += err
        target = targets.line_error_pct.get(line, targets.count_error_pct)
        row["count_error_pct"] = error_pct(line_ref, line_err)
        row["target_pct"] = target
        row["pass"] = row["count_error_pct"] <= target
        out_lines[line] = row
        abs_err += line_err
    overall = error_pct(totals["reference"], abs_err)
    return {
        "lines": out_lines,
        "totals": totals,
        "count_error_pct": overall,
        "match_error_pct": error_pct(totals["reference"], totals["missed"] + totals["extra"]),
        "target_count_error_pct": targets.count_error_pct,
        "tolerance_s": targets.tolerance_s,
        "pass": overall <= targets.count_error_pct and all(r["pass"] for r in out_lines.values()),
    }


def occupancy_report(
    counted: list[tuple[int, dict[str, int]]],
    reference: list[OccupancySample] | None,
    zones: list[str],
    max_gap_ns: int,
    target_mae: float | None = None,
) -> dict[str, Any]:
    """Per zone, the pipeline's occupancy against the reference samples (see the module doc).

    Args:
        counted: the pipeline's ``(stamp_ns, {zone: count})`` per TrackFrame, in time order.
        reference: the reference samples, or None when the reference has no occupancy.
        zones: the site's zones (reported even when no sample falls on them).
        max_gap_ns: largest time between a reference sample and the pipeline sample it is compared with.
        target_mae: with a value, a checked zone passes when its mean absolute error is at most it.
    """
    if reference is None:
        return {"checked": False, "reason": "the reference has no occupancy", "zones": {}, "pass": True}
    stamps = [s for s, _ in counted]
    diffs: dict[str, list[int]] = {z: [] for z in zones}
    for sample in reference:
        i = bisect.bisect_left(stamps, sample.stamp_ns)
        near = [k for k in (i - 1, i) if 0 <= k < len(stamps)]
        if not near:
            continue
        k = min(near, key=lambda k: abs(stamps[k] - sample.stamp_ns))
        if abs(stamps[k] - sample.stamp_ns) > max_gap_ns:
            continue
        diffs.setdefault(sample.zone, []).append(abs(counted[k][1].get(sample.zone, 0) - sample.count))
    out: dict[str, Any] = {}
    for zone, d in diffs.items():
        if not d:
            out[zone] = {"samples": 0, "mae": None, "max_abs_error": None, "pass": True}
            continue
        mae = sum(d) / len(d)
        out[zone] = {
            "samples": len(d),
            "mae": mae,
            "max_abs_error": max(d),
            "pass": target_mae is None or mae <= target_mae,
        }
    return {
        "checked": True,
        "target_mae": target_mae,
        "zones": out,
        "pass": all(z["pass"] for z in out.values()),
    }


def build_report(
    counted: list[Crossing],
    reference: list[Crossing],
    counted_occupancy: list[tuple[int, dict[str, int]]],
    reference_occupancy: list[OccupancySample] | None,
    lines: list[str],
    zones: list[str],
    targets: ValidationTargets,
    start_ns: int,
    end_ns: int,
    occupancy_gap_ns: int,
) -> dict[str, Any]:
    """The whole report: counts, occupancy, the recording's span and the overall pass/fail."""
    counts = count_report(counted, reference, lines, targets, start_ns)
    occupancy = occupancy_report(counted_occupancy, reference_occupancy, zones, occupancy_gap_ns, targets.occupancy_mae)
    return {
        "recording_start_ns": start_ns,
        "duration_s": _seconds(end_ns, start_ns),
        "counts": counts,
        "occupancy": occupancy,
        "pass": bool(counts["pass"] and occupancy["pass"]),
    }
