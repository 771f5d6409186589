"""The two evaluators of ``spbtrack eval kitti`` on a synthetic fixture where they differ, in memory and on files.

Four pedestrians walk through ten frames, each tracked perfectly by its own track; the tracks' box scores are
0.875, 0.75 and 0.625 (sums of these are exact in binary) and 0.6. Ten additions of 0.6 give 5.999999999999999, so
the fourth track's average is 0.5999999999999999, and averaging that average again (what the published script does
on every threshold pass) gives a value just below it. The thresholds come from the first pass, so at the ten
thresholds the fourth track defines, the script removes it: its recall stops at 0.75. By the stated rule the track
stays, and every threshold keeps the recall it asks for.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.cli import main as cli_main
from shared.kitti.track_eval import PublishedScriptState, SequenceData, evaluate
from tests.kitti.test_track_eval import CALIB_TEXT, frame

N_FRAMES = 10
SCORES = (0.875, 0.75, 0.625, 0.6)
STABLE_SCORES = (0.875, 0.75, 0.625, 0.5625)
POSITIONS_M = (0.0, 5.0, 10.0, 15.0)


def script_average(values: list[float]) -> float:
    """``sum(values) / float(len(values))`` with sequential double additions."""
    acc = 0.0
    for v in values:
        acc += v
    return acc / float(len(values))


def fixture_sequence(scores: tuple[float, ...] = SCORES) -> SequenceData:
    gt = [(k + 1, x) for k, x in enumerate(POSITIONS_M)]
    trk = [(k + 11, x) for k, x in enumerate(POSITIONS_M)]
    return SequenceData("0000", [frame(gt, trk, scores=list(scores)) for _ in range(N_FRAMES)])


def expected_script_samota() -> float:
    # 39 recall points (the 0 point dropped). 29 thresholds of the first three tracks keep their recall; at the
    # point r = 30/40 the three tracks alone reach it; at r = (30 + j) / 40, j = 1..9, FN = 10 gives
    # sMOTA = 1 - (10 - (1 - r) 40) / (r 40) = 30 / (30 + j).
    return 100 * (30 + sum(30 / (30 + j) for j in range(1, 10))) / 40


def test_the_drift_the_fixture_relies_on() -> None:
    first = script_average([0.6] * N_FRAMES)
    assert first == 0.5999999999999999
    assert script_average([first] * N_FRAMES) < first
    for s in STABLE_SCORES:
        assert script_average([s] * N_FRAMES) == s


def test_script_state_reaverages_on_every_pass() -> None:
    seq = fixture_sequence()
    state = PublishedScriptState([seq])
    first = state.next_pass([seq])[0][0][3]
    second = state.next_pass([seq])[0][0][3]
    assert first == script_average([0.6] * N_FRAMES)
    assert second == script_average([first] * N_FRAMES) < first
    assert state.passes == 2
    # Every box of the track carries the written-back average.
    assert all(float(sc[3]) == second for sc in state.scores[0])


def test_rule_and_published_script_differ_on_the_fixture() -> None:
    rule = evaluate([fixture_sequence()], evaluator="rule")
    script = evaluate([fixture_sequence()], evaluator="published-script")
    # The rule: every threshold keeps what it asks for; perfect tracking scores 1 at all 39 recall points.
    assert rule["samota"] == pytest.approx(97.5, abs=1e-9)
    assert (rule["mota"], rule["recall"], rule["fn"], rule["ids"]) == (100.0, 100.0, 0, 0)
    # The script: the fourth track vanishes at its own thresholds and never counts; the best MOTA keeps three.
    assert script["samota"] == pytest.approx(expected_script_samota(), abs=1e-9)
    assert script["samota"] < rule["samota"] - 2.0
    assert script["mota"] == pytest.approx(75.0) and script["recall"] == pytest.approx(75.0)
    assert (script["fn"], script["fp"], script["ids"]) == (10, 0, 0)
    assert script["best_threshold"] == 0.625
    # HOTA does not depend on the scores.
    assert script["hota"] == rule["hota"]


def test_evaluators_agree_when_the_averages_do_not_drift() -> None:
    rule = evaluate([fixture_sequence(STABLE_SCORES)], evaluator="rule")
    script = evaluate([fixture_sequence(STABLE_SCORES)], evaluator="published-script")
    for key in ("samota", "amota", "amotp", "mota", "motp", "ids", "frag", "recall", "precision", "fp", "fn"):
        assert script[key] == rule[key], key


def test_unknown_evaluator_is_an_error() -> None:
    with pytest.raises(ValueError, match="evaluator"):
        evaluate([fixture_sequence()], evaluator="nearly-published")


def write_kitti_fixture(root: Path, scores: tuple[float, ...] = SCORES) -> Path:
    """The fixture as KITTI files: labels + calibration in ``root``, the tracker's result file in root/results."""
    for sub in ("calib", "labels", "results"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "calib" / "0000.txt").write_text(CALIB_TEXT + "\n")
    labels, results = [], []
    for f in range(N_FRAMES):
        for k, (x, s) in enumerate(zip((-4.5, -1.5, 1.5, 4.5), scores, strict=True)):
            cam = f"1.75 0.6 0.8 {x:.4f} 1.65 15.0000 0.0"
            b2 = f"{500 + 60 * k} 150 {540 + 60 * k} 250"
            labels.append(f"{f} {k + 1} Pedestrian 0 0 -10 {b2} {cam}")
            results.append(f"{f} {k + 11} Pedestrian 0 0 -10 {b2} {cam} {s:.6f}")
        labels.append(f"{f} -1 DontCare -1 -1 -10 0 0 20 20 -1000 -1000 -1000 -10 -1 -1 -1")
    (root / "labels" / "0000.txt").write_text("\n".join(labels) + "\n")
    (root / "results" / "0000.txt").write_text("\n".join(results) + "\n")
    return root / "results"


@pytest.mark.parametrize("compat", ["rule", "published-script"])
def test_cli_scores_a_results_folder_under_both_evaluators(tmp_path: Path, compat: str) -> None:
    res = write_kitti_fixture(tmp_path)
    out = tmp_path / "m.json"
    argv = ["eval", "kitti", "--data", str(tmp_path), "--results-in", str(res), "--compat", compat, "--json", str(out)]
    assert cli_main(argv) == 0
    m = json.loads(out.read_text())
    assert m["evaluator"] == compat and m["source"] == str(res)
    expected = 97.5 if compat == "rule" else expected_script_samota()
    assert m["samota"] == pytest.approx(expected, abs=1e-9)
    assert m["mota"] == pytest.approx(100.0 if compat == "rule" else 75.0)
    assert m["loca"] == pytest.approx(100.0) and m["hota"] == pytest.approx(100.0)
    assert set(m["per_sequence"]) == {"0000"}
    assert m["per_sequence"]["0000"]["samota"] == pytest.approx(m["samota"])


def test_cli_rejects_bad_result_folders(tmp_path: Path) -> None:
    res = write_kitti_fixture(tmp_path)
    base = ["eval", "kitti", "--data", str(tmp_path)]
    assert cli_main([*base, "--results-in", str(tmp_path / "missing")]) == 2
    assert cli_main([*base, "--results-in", str(res), "--seqs", "0000", "0001"]) == 2  # no 0001.txt
    assert cli_main([*base, "--results-in", str(res), "--results", str(tmp_path / "out")]) == 2
    lines = (res / "0000.txt").read_text().splitlines()
    (res / "0000.txt").write_text("\n".join([*lines, lines[0]]) + "\n")  # a track id twice in frame 0
    assert cli_main([*base, "--results-in", str(res)]) == 2
    (res / "0000.txt").write_text("0 11 Pedestrian 0 0\n")
    assert cli_main([*base, "--results-in", str(res)]) == 2


def test_other_classes_in_result_files_are_skipped(tmp_path: Path) -> None:
    res = write_kitti_fixture(tmp_path)
    car = "0 99 Car 0 0 -10 100 100 200 200 1.5 1.6 3.9 0.0 1.65 8.0 0.0 0.99"
    (res / "0000.txt").write_text((res / "0000.txt").read_text() + car + "\n")
    out = tmp_path / "m.json"
    assert cli_main(["eval", "kitti", "--data", str(tmp_path), "--results-in", str(res), "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["fp"] == 0 and m["samota"] == pytest.approx(97.5)


def test_tracker_run_and_its_written_files_score_identically(tmp_path: Path) -> None:
    from tests.tracker.test_kitti_pipeline import write_folder

    data = tmp_path / "kitti"
    write_folder(data)
    res = tmp_path / "res"
    for compat in ("rule", "published-script"):
        a, b = tmp_path / f"a-{compat}.json", tmp_path / f"b-{compat}.json"
        argv = ["eval", "kitti", "--data", str(data), "--compat", compat]
        assert cli_main([*argv, "--results", str(res), "--json", str(a)]) == 0
        assert cli_main([*argv, "--results-in", str(res), "--json", str(b)]) == 0
        ma, mb = json.loads(a.read_text()), json.loads(b.read_text())
        for key in ("samota", "amota", "amotp", "mota", "motp", "ids", "frag", "hota", "deta", "assa", "loca"):
            assert ma[key] == mb[key], (compat, key)
        assert ma["per_sequence"] == mb["per_sequence"]
    assert np.isfinite(ma["samota"])


def test_table_and_json_carry_loca_and_per_sequence_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    res = write_kitti_fixture(tmp_path)
    # A second sequence without ground truth: one false positive track; its rates are undefined, its FP count is not.
    (tmp_path / "calib" / "0001.txt").write_text(CALIB_TEXT + "\n")
    (tmp_path / "labels" / "0001.txt").write_text(
        "\n".join(f"{f} -1 DontCare -1 -1 -10 0 0 20 20 -1000 -1000 -1000 -10 -1 -1 -1" for f in range(N_FRAMES)) + "\n"
    )
    fp_rows = [f"{f} 77 Pedestrian 0 0 -10 600 150 640 250 1.75 0.6 0.8 1.0 1.65 12.0 0.0 0.9" for f in range(3)]
    (res / "0001.txt").write_text("\n".join(fp_rows) + "\n")
    out = tmp_path / "m.json"
    assert cli_main(["eval", "kitti", "--data", str(tmp_path), "--results-in", str(res), "--json", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    header = next(ln for ln in printed if ln.split()[:1] == ["seq"])
    assert "loca" in header.split() and "fp" in header.split()
    rows = {ln.split()[0]: ln.split() for ln in printed if ln.split()[:1] in (["all"], ["0000"], ["0001"])}
    assert set(rows) == {"all", "0000", "0001"}
    cols = header.split()
    assert rows["0001"][cols.index("mota")] == "-" and rows["0001"][cols.index("fp")] == "3"
    m = json.loads(out.read_text())
    assert m["per_sequence"]["0001"]["mota"] is None and m["per_sequence"]["0001"]["samota"] is None
    assert m["per_sequence"]["0001"]["fp"] == 3 and m["per_sequence"]["0001"]["hota"] == 0.0
    assert m["per_sequence"]["0000"]["loca"] == pytest.approx(100.0)
    # The false positives count in the total: every threshold keeps the FP track (0.9, above every true track).
    assert m["fp"] == 3 and m["mota"] == pytest.approx(100 * (1 - 3 / 40))
