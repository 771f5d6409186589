"""Accuracy regression on a small KITTI subset against the checked-in baseline (needs ../shared/data)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.tracker.kitti.run import run_kitti

BASELINE = Path(__file__).parent / "data" / "kitti_baseline.json"


@pytest.mark.kitti
@pytest.mark.parametrize("hz", [10, 5])
def test_kitti_subset_matches_baseline(kit: Path, hz: int) -> None:
    base = json.loads(BASELINE.read_text())
    data = kit / "data" / "kitti"
    if not (data / "labels").is_dir():
        pytest.skip(f"KITTI data not present under {data}")
    metrics = run_kitti(data, base["sequences"], hz).metrics
    ref = base[f"{hz}hz"]
    tol = base["tolerance"]
    # Regressions fail; improvements beyond the tolerance also fail, so the baseline gets updated with them.
    for key in ("samota", "mota", "hota"):
        assert metrics[key] == pytest.approx(ref[key], abs=tol[key]), key
    assert abs(metrics["ids"] - ref["ids"]) <= tol["ids"]
