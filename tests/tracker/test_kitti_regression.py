"""Accuracy pins on the kit's KITTI data (skipped without the kit).

- A small subset against the checked-in baseline (tolerances, so tuning within noise does not need an update).
- The whole val split under both evaluators (the stated rule and AB3DMOT's published script), for the tracker
  and for AB3DMOT's own result files: the figures every peer table in the docs is built from.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import pytest

from services.tracker.core import TrackerConfig
from services.tracker.kitti.run import list_sequences, load_sequence, run_kitti, score_results, track_sequence
from shared.kitti.track_eval import EVALUATORS, SequenceData, evaluate

BASELINE = Path(__file__).parent / "data" / "kitti_baseline.json"
VAL_FIGURES = Path(__file__).parent / "data" / "kitti_val_figures.json"
PEER_DIRS = {10: "ab3dmot_pointrcnn_val_10hz", 5: "ab3dmot_pointrcnn_val_5hz"}


def kitti_data(kit: Path) -> Path:
    data = kit / "data" / "kitti"
    if not (data / "labels").is_dir():
        pytest.skip(f"KITTI data not present under {data}")
    return data


@pytest.mark.kitti
@pytest.mark.parametrize("hz", [10, 5])
def test_kitti_subset_matches_baseline(kit: Path, hz: int) -> None:
    base = json.loads(BASELINE.read_text())
    data = kitti_data(kit)
    metrics = run_kitti(data, base["sequences"], hz).metrics
    ref = base[f"{hz}hz"]
    tol = base["tolerance"]
    # Regressions fail; improvements beyond the tolerance also fail, so the baseline gets updated with them.
    for key in ("samota", "mota", "hota"):
        assert metrics[key] == pytest.approx(ref[key], abs=tol[key]), key
    assert abs(metrics["ids"] - ref["ids"]) <= tol["ids"]


@functools.lru_cache(maxsize=2)
def tracked_val(data: Path, hz: int) -> list[SequenceData]:
    """The default tracker's output on the whole val split, tracked once per rate for this module."""
    cfg = TrackerConfig()
    return [track_sequence(load_sequence(data, s, hz), cfg).data for s in list_sequences(data)]


def assert_figures(metrics: dict[str, float], pins: dict[str, float], tol: float, what: str) -> None:
    for key, want in pins.items():
        if key in ("ids", "frag"):
            assert metrics[key] == want, f"{what}: {key}"
        else:
            assert metrics[key] == pytest.approx(want, abs=tol), f"{what}: {key} {metrics[key]:.4f} vs {want}"


@pytest.mark.timeout(1800)  # the whole val split; a shared machine can be slow
@pytest.mark.kitti
@pytest.mark.parametrize("hz", [10, 5])
def test_val_split_figures_under_both_evaluators(kit: Path, hz: int) -> None:
    figures = json.loads(VAL_FIGURES.read_text())
    data = kitti_data(kit)
    seqs = tracked_val(data, hz)
    for evaluator in EVALUATORS:
        m = evaluate(seqs, with_hota=False, evaluator=evaluator)
        assert_figures(m, figures["spbtrack"][f"{hz}hz"][evaluator], figures["tolerance"], f"{hz} Hz {evaluator}")


@pytest.mark.timeout(1800)  # the whole val split; a shared machine can be slow
@pytest.mark.kitti
@pytest.mark.parametrize("hz", [10, 5])
def test_ab3dmot_result_files_give_its_published_figures(kit: Path, hz: int) -> None:
    figures = json.loads(VAL_FIGURES.read_text())
    data = kitti_data(kit)
    peer = data / "peer_results" / PEER_DIRS[hz]
    if not peer.is_dir():
        pytest.skip(f"no peer results under {peer}")
    for evaluator in EVALUATORS:
        m = score_results(data, list_sequences(data), hz, peer, with_hota=False, evaluator=evaluator).metrics
        pins = figures["ab3dmot"][f"{hz}hz"][evaluator]
        assert_figures(m, pins, figures["tolerance"], f"AB3DMOT {hz} Hz {evaluator}")
