"""The report's text and HTML forms, from a report built by the pure core (no pipeline run)."""

from __future__ import annotations

import base64
import re
from typing import Any

import pytest

from services.validate.core import Crossing, OccupancySample, ValidationTargets, build_report
from services.validate.render import format_html, format_text

S = 1_000_000_000
T0 = 1_767_258_000 * S


def _report(occupancy: list[OccupancySample] | None, targets: ValidationTargets) -> dict[str, Any]:
    reference = [Crossing(T0 + t * S, "door", "in") for t in (3, 9, 20)] + [Crossing(T0 + 30 * S, "door", "out")]
    counted = [Crossing(T0 + t * S, "door", "in") for t in (3, 10, 25)] + [Crossing(T0 + 31 * S, "door", "out")]
    counted_occ = [(T0 + k * S, {"room": 2, "hall": 0}) for k in range(40)]
    rep = build_report(
        counted, reference, counted_occ, occupancy, ["door", "side"], ["room", "hall"], targets, T0, T0 + 40 * S, S
    )
    if occupancy is None:
        rep["occupancy"]["reason"] = "no --occupancy file was given"
    return {
        "site": "hq<1>",
        "recording": "/data/hq",
        "reference": {"kind": "csv", "description": "the manual counts counts.csv"},
        "recording_start_iso": "2026-01-01T09:00:00.000+00:00",
        "generated_iso": "2026-12-17T10:00:00+00:00",
        **rep,
    }


def test_text_lists_every_line_the_missed_and_extra_times_and_the_verdict() -> None:
    text = format_text(_report(None, ValidationTargets()))
    assert "door: error 0.0 % (target 5 %) PASS" in text  # 3 of 3 in, 1 of 1 out: the totals are right
    assert "missed at 20.0 s" in text and "extra at 25.0 s" in text
    assert "side: error 0.0 % (target 5 %) PASS" in text
    assert "zone occupancy: not checked (no --occupancy file was given)" in text
    assert text.endswith("result: PASS")


def test_text_with_occupancy_and_a_target() -> None:
    occ = [OccupancySample(T0 + 10 * S, "room", 3), OccupancySample(T0 + 20 * S, "room", 2)]
    text = format_text(_report(occ, ValidationTargets(occupancy_mae=0.2)))
    assert "room: mean absolute error 0.50, largest 1 over 2 samples FAIL" in text
    assert "hall: no reference sample" in text
    assert text.endswith("result: FAIL")


def test_html_is_self_contained_escaped_and_carries_a_png_plot() -> None:
    pytest.importorskip("matplotlib")
    occ = [OccupancySample(T0 + 10 * S, "room", 3)]
    page = format_html(_report(occ, ValidationTargets(occupancy_mae=2.0)))
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert "hq&lt;1&gt;" in page and "hq<1>" not in page
    assert "<script" not in page and "http://" not in page and "https://" not in page
    m = re.search(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert m is not None
    assert base64.b64decode(m.group(1)).startswith(b"\x89PNG\r\n\x1a\n")
    assert "not checked" in page  # the hall has no reference sample
    assert page.count("verdict pass") >= 3  # overall, the two lines, the room
