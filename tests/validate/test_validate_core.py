"""The acceptance report's pure parts: matching in time, the count and occupancy figures, the CSV references."""

from __future__ import annotations

from pathlib import Path
from zoneinfo import ZoneInfo

import pytest

from services.validate.core import (
    Crossing,
    OccupancySample,
    ValidationTargets,
    build_report,
    count_report,
    match_in_time,
    occupancy_report,
)
from services.validate.reference import (
    ReferenceInputError,
    load_counts_csv,
    load_occupancy_csv,
    parse_time,
    resolve_counts,
)

S = 1_000_000_000
T0 = 1_767_258_000 * S  # 2026-01-01T09:00:00Z
UTC = ZoneInfo("UTC")


def _c(t_s: float, line: str = "door", direction: str = "in") -> Crossing:
    return Crossing(T0 + round(t_s * S), line, direction)


# --- matching ---------------------------------------------------------------------------------------------------


def test_matching_is_one_to_one_within_the_tolerance() -> None:
    m = match_in_time([10 * S, 20 * S, 30 * S], [11 * S, 12 * S, 29 * S, 45 * S], 2 * S)
    assert m.matched == [(0, 0), (2, 2)]
    assert m.missed == [1]  # 20 s: the counted 12 s is 8 s away
    assert m.extra == [1, 3]  # 12 s (its neighbour took 10 s's match) and 45 s


def test_matching_takes_the_largest_number_of_pairs() -> None:
    # A greedy "nearest first" would pair 10 with 11 and leave 12 unmatched; in time order both pair.
    m = match_in_time([10 * S, 12 * S], [11 * S, 13 * S], 2 * S)
    assert m.matched == [(0, 0), (1, 1)] and not m.missed and not m.extra


def test_matching_tolerance_is_inclusive_and_counted_before_reference_is_extra() -> None:
    m = match_in_time([10 * S], [8 * S], 2 * S)
    assert m.matched == [(0, 0)]
    assert match_in_time([10 * S], [12 * S], 2 * S).matched == [(0, 0)]
    assert match_in_time([10 * S], [12 * S + 1], 2 * S).missed == [0]
    m = match_in_time([10 * S], [8 * S - 1], 2 * S)
    assert m.matched == [] and m.missed == [0] and m.extra == [0]
    assert match_in_time([], [], S).matched == []


# --- count report -----------------------------------------------------------------------------------------------


def test_count_report_figures_per_line_and_direction() -> None:
    reference = [_c(5), _c(10), _c(20, direction="out"), _c(30, line="side")]
    counted = [_c(5.5), _c(11), _c(12), _c(21, direction="out")]
    rep = count_report(counted, reference, ["door", "side"], ValidationTargets(), T0)
    door_in = rep["lines"]["door"]["in"]
    assert (door_in["reference"], door_in["counted"], door_in["matched"]) == (2, 3, 2)
    assert (door_in["missed"], door_in["extra"], door_in["extra_s"]) == (0, 1, [12.0])
    assert rep["lines"]["door"]["out"]["matched"] == 1
    side_in = rep["lines"]["side"]["in"]
    assert (side_in["missed"], side_in["missed_s"], side_in["error_pct"]) == (1, [30.0], 100.0)
    # |3 - 2| + |1 - 1| + |0 - 1| over 4 reference crossings.
    assert rep["count_error_pct"] == pytest.approx(50.0)
    assert rep["match_error_pct"] == pytest.approx(50.0)
    assert rep["totals"] == {"reference": 4, "counted": 4, "matched": 3, "missed": 1, "extra": 1}
    assert rep["lines"]["door"]["count_error_pct"] == pytest.approx(100 / 3)
    assert not rep["pass"]


def test_a_balanced_total_hides_nothing_in_the_matching() -> None:
    # One missed and one extra on the same line and direction: the total is right, the matching shows both.
    rep = count_report([_c(5), _c(40)], [_c(5), _c(20)], ["door"], ValidationTargets(), T0)
    assert rep["count_error_pct"] == 0.0 and rep["pass"]
    assert rep["totals"]["missed"] == 1 and rep["totals"]["extra"] == 1
    assert rep["match_error_pct"] == pytest.approx(100.0)


def test_pass_needs_the_overall_and_every_line_target() -> None:
    reference = [_c(t) for t in range(1, 21)] + [_c(50, line="side")]
    counted = [_c(t) for t in range(1, 21)]  # side missed: 1 of 21 overall (4.8 %), 100 % on side
    rep = count_report(counted, reference, ["door", "side"], ValidationTargets(), T0)
    assert rep["count_error_pct"] <= 5.0
    assert not rep["lines"]["side"]["pass"] and not rep["pass"]
    targets = ValidationTargets(line_error_pct={"side": 100.0})
    rep = count_report(counted, reference, ["door", "side"], targets, T0)
    assert rep["lines"]["side"]["target_pct"] == 100.0 and rep["pass"]


def test_lines_without_any_crossing_pass_and_unknown_counted_lines_are_reported() -> None:
    rep = count_report([_c(3, line="other")], [], ["door"], ValidationTargets(), T0)
    assert list(rep["lines"]) == ["door", "other"]
    assert rep["lines"]["door"]["pass"] and rep["lines"]["door"]["count_error_pct"] == 0.0
    assert rep["lines"]["other"]["count_error_pct"] == 100.0 and not rep["pass"]


# --- occupancy --------------------------------------------------------------------------------------------------


def test_occupancy_against_the_nearest_pipeline_sample() -> None:
    counted = [(T0 + k * S // 10, {"room": k // 10}) for k in range(100)]  # 0..9 people over 10 s
    reference = [
        OccupancySample(T0 + 2 * S, "room", 2),  # exact
        OccupancySample(T0 + 5 * S + 20_000_000, "room", 7),  # pipeline 5: error 2
        OccupancySample(T0 + 60 * S, "room", 0),  # outside the recording: no pipeline sample within the gap
    ]
    occ = occupancy_report(counted, reference, ["room", "hall"], 100_000_000, target_mae=0.5)
    assert occ["checked"]
    assert occ["zones"]["room"] == {"samples": 2, "mae": 1.0, "max_abs_error": 2, "pass": False}
    assert occ["zones"]["hall"]["samples"] == 0 and occ["zones"]["hall"]["pass"]
    assert not occ["pass"]
    assert occupancy_report(counted, reference, ["room"], 100_000_000)["pass"]


def test_occupancy_without_reference_is_not_checked_and_passes() -> None:
    rep = build_report([], [], [(T0, {"room": 1})], None, [], ["room"], ValidationTargets(), T0, T0 + 10 * S, S)
    assert rep["occupancy"]["checked"] is False and rep["pass"]
    assert rep["duration_s"] == 10.0


# --- CSV references ---------------------------------------------------------------------------------------------


def _write(tmp_path: Path, text: str, name: str = "counts.csv") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_counts_csv_both_time_forms_comments_and_extra_columns(tmp_path: Path) -> None:
    p = _write(
        tmp_path,
        "# counted at the east door by hand\n"
        "Direction,Time,Line,Note\n"
        "in,12.5,door,\n"
        "\n"
        "OUT,2026-01-01T10:00:20.250+01:00,door,pram\n"
        "in,2026-01-01T09:00:30Z,door,\n"
        "in,2026-01-01 09:00:40,door,naive: site time zone\n",
    )
    rows = load_counts_csv(p, ["door"], UTC)
    assert [r.lineno for r in rows] == [3, 5, 6, 7]
    got = resolve_counts(p, rows, T0, T0 + 60 * S, 2 * S)
    assert [(c.stamp_ns - T0) / S for c in got] == [12.5, 20.25, 30.0, 40.0]
    assert [c.direction for c in got] == ["in", "out", "in", "in"]
    # The same naive time in a site at UTC+1 is an hour earlier.
    berlin = load_counts_csv(p, ["door"], ZoneInfo("Europe/Berlin"))
    assert berlin[3].time.resolve(T0) == T0 + 40 * S - 3600 * S


@pytest.mark.parametrize(
    ("text", "where", "what"),
    [
        ("time,line,direction\n1.0,door,in\nsoon,door,in\n", ":3:", "neither seconds"),
        ("time,line,direction\n1.0,door,in\n-4,door,in\n", ":3:", ">= 0"),
        ("time,line,direction\nnan,door,in\n", ":2:", "finite"),
        ("time,line,direction\n1.0,window,in\n", ":2:", "'window' is not a line of the site (lines: door)"),
        ("time,line,direction\n1.0,door,up\n", ":2:", "'in' or 'out'"),
        ("time,line,direction\n1.0,door\n", ":2:", "2 fields, the header has 3"),
        ("# comment\ntime,line\n1.0,door\n", ":2:", "lacks the column(s) direction"),
        ("time,time,line,direction\n", ":1:", "repeats a column"),
        ("\n# only comments\n", "", "empty"),
        ('time,line,direction\n"1.0,door,in\n', "", "not CSV"),
    ],
)
def test_bad_counts_csv_names_the_file_and_line(tmp_path: Path, text: str, where: str, what: str) -> None:
    p = _write(tmp_path, text)
    with pytest.raises(ReferenceInputError) as err:
        load_counts_csv(p, ["door"], UTC)
    assert f"{p}{where}" in str(err.value) and what in str(err.value)


def test_missing_counts_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(ReferenceInputError, match=r"nowhere\.csv: no such file"):
        load_counts_csv(tmp_path / "nowhere.csv", ["door"], UTC)


def test_a_row_outside_the_recording_names_its_line(tmp_path: Path) -> None:
    p = _write(tmp_path, "time,line,direction\n5,door,in\n2026-01-01T10:00:05Z,door,in\n")
    rows = load_counts_csv(p, ["door"], UTC)
    with pytest.raises(ReferenceInputError, match=r"counts.csv:3: the time is 3605.0 s .*time zone"):
        resolve_counts(p, rows, T0, T0 + 60 * S, 2 * S)


def test_occupancy_csv(tmp_path: Path) -> None:
    p = _write(tmp_path, "time,zone,count\n10,room,3\n20,room,x\n", "occ.csv")
    with pytest.raises(ReferenceInputError, match=r"occ.csv:3: count 'x' must be a whole number"):
        load_occupancy_csv(p, ["room"], UTC)
    p = _write(tmp_path, "time,zone,count\n10,room,3\n20,hall,1\n", "occ.csv")
    with pytest.raises(ReferenceInputError, match=r"occ.csv:3: zone 'hall' is not a zone of the site"):
        load_occupancy_csv(p, ["room"], UTC)
    p = _write(tmp_path, "time,zone,count\n10,room,3\n", "occ.csv")
    assert load_occupancy_csv(p, ["room"], UTC)[0].count == 3


def test_parse_time_keeps_microseconds_exact() -> None:
    v = parse_time("2026-01-01T09:00:00.000001Z", UTC)
    assert v.stamp_ns == T0 + 1000
    assert parse_time(" 0 ", UTC).offset_s == 0.0


def test_the_documented_example_files_parse() -> None:
    fixtures = Path(__file__).resolve().parents[1] / "fixtures" / "validate"
    rows = load_counts_csv(fixtures / "office-manual-counts.csv", ["door_west", "door_east"], UTC)
    assert len(rows) == 11 and rows[0].lineno == 5
    got = resolve_counts(fixtures / "office-manual-counts.csv", rows, T0, T0 + 60 * S, 2 * S)
    assert (got[2].stamp_ns - T0) / S == 28.0  # 10:00:28+01:00 is 28 s after 09:00:00Z
    occ = load_occupancy_csv(fixtures / "office-manual-occupancy.csv", ["room", "desks"], UTC)
    assert [(r.zone, r.count) for r in occ[:2]] == [("room", 11), ("desks", 2)]
