"""The KITTI evaluator on tiny hand-made sequences, and the KITTI box conversions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared.kitti.io import (
    Calibration,
    boxes_to_camera,
    camera_to_boxes,
    project_boxes_2d,
    read_calibration,
)
from shared.kitti.track_eval import FrameData, SequenceData, clear_metrics, evaluate, hota_metrics


def box(x: float) -> list[float]:
    return [x, 0.0, 0.9, 0.8, 0.6, 1.8, 0.0]


def frame(
    gt: list[tuple[int, float]],
    trk: list[tuple[int, float]],
    *,
    ignored: list[bool] | None = None,
    heights_px: list[float] | None = None,
    dc: list[list[float]] | None = None,
    scores: list[float] | None = None,
) -> FrameData:
    nt = len(trk)
    hpx = heights_px or [100.0] * nt
    b2 = np.array([[100.0, 100.0, 150.0, 100.0 + h] for h in hpx]).reshape(-1, 4)
    return FrameData(
        gt_ids=np.array([g[0] for g in gt], dtype=np.int64),
        gt_ignored=np.array(ignored or [False] * len(gt), dtype=bool),
        gt_boxes=np.array([box(g[1]) for g in gt]).reshape(-1, 7),
        dc_boxes=np.array(dc or [], dtype=np.float64).reshape(-1, 4),
        trk_ids=np.array([t[0] for t in trk], dtype=np.int64),
        trk_boxes=np.array([box(t[1]) for t in trk]).reshape(-1, 7),
        trk_box2d=b2,
        trk_scores=np.array(scores or [1.0] * nt),
    )


def test_perfect_tracking() -> None:
    # 50 GT boxes: enough for every 1/40 recall step (the reference steps one matched box at a time).
    seq = SequenceData("s", [frame([(1, 0.0), (2, 5.0)], [(7, 0.0), (8, 5.0)]) for _ in range(25)])
    r = clear_metrics([seq], None)
    assert (r.tp, r.fp, r.fn, r.ids, r.frag) == (50, 0, 0, 0, 0)
    assert r.mota == 1.0 and np.isclose(r.motp, 1.0) and r.mt == 1.0
    m = evaluate([seq])
    assert np.isclose(m["samota"], 100.0) and np.isclose(m["hota"], 100.0)


def test_id_switch_fp_fn() -> None:
    frames = [
        frame([(1, 0.0)], [(7, 0.0)]),
        frame([(1, 0.0)], [(7, 0.0), (9, 20.0)]),  # FP far away
        frame([(1, 0.0)], [(8, 0.0)]),  # ID switch 7 -> 8
        frame([(1, 0.0)], []),  # FN
        frame([(1, 0.0)], [(8, 0.3)]),  # IoU of 0.5 m shift on 0.8 m: (0.3*0.6)/(0.96-0.18) -> too low? check
    ]
    r = clear_metrics([SequenceData("s", frames)], None)
    assert r.ids == 1
    assert r.fp >= 1 and r.fn >= 1
    assert r.tp + r.fn == 5
    assert r.mota == pytest.approx(1 - (r.fn + r.fp + r.ids) / 5)


def test_iou_threshold_quarter() -> None:
    # Shift along the 0.8 m length: IoU = (0.8 - d) / (0.8 + d); 0.25 at d = 0.48.
    ok = clear_metrics([SequenceData("s", [frame([(1, 0.0)], [(7, 0.47)])])], None)
    bad = clear_metrics([SequenceData("s", [frame([(1, 0.0)], [(7, 0.49)])])], None)
    assert (ok.tp, ok.fp) == (1, 0)
    assert (bad.tp, bad.fp, bad.fn) == (0, 1, 1)


def test_dontcare_and_25px_rules() -> None:
    dc = [[90.0, 90.0, 200.0, 300.0]]  # covers the tracker's 2D box fully
    f_dc = frame([], [(7, 30.0)], dc=dc)
    f_small = frame([], [(8, 30.0)], heights_px=[25.0])
    f_tall = frame([], [(9, 30.0)], heights_px=[26.0])
    r = clear_metrics([SequenceData("s", [f_dc, f_small, f_tall])], None)
    assert r.fp == 1  # only the 26 px box counts
    # Half-covered DontCare (exactly 0.5 of the box area) does not ignore it: the rule is > 0.5.
    half = frame([], [(7, 30.0)], dc=[[100.0, 100.0, 125.0, 200.0]])
    assert clear_metrics([SequenceData("s", [half])], None).fp == 1
    # A matched tracker box inside DontCare still counts as TP.
    matched = frame([(1, 0.0)], [(7, 0.0)], dc=dc)
    r2 = clear_metrics([SequenceData("s", [matched])], None)
    assert (r2.tp, r2.fp) == (1, 0)


def test_ignored_ground_truth() -> None:
    f = frame([(1, 0.0), (2, 5.0)], [(7, 0.0)], ignored=[True, True])
    r = clear_metrics([SequenceData("s", [f])], None)
    # Matched ignored GT: neither FP nor FN; unmatched ignored GT: not a FN.
    assert (r.fp, r.fn, r.n_gt) == (0, 0, 0)


def test_score_thresholds_and_average_scores() -> None:
    # A good track (score 0.9) and a false one (0.2): the best-MOTA threshold drops the false one.
    frames = [frame([(1, 0.0)], [(7, 0.0), (8, 10.0)], scores=[0.9, 0.2]) for _ in range(50)]
    m = evaluate([SequenceData("s", frames)])
    assert m["mota"] == pytest.approx(100.0)
    assert m["fp"] == 0 and m["ids"] == 0
    assert m["samota"] == pytest.approx(100.0)


def test_hota_counts_association() -> None:
    good = [frame([(1, 0.0)], [(7, 0.0)]) for _ in range(4)]
    swapped = [frame([(1, 0.0)], [(7 if k < 2 else 8, 0.0)]) for k in range(4)]
    hg = hota_metrics([SequenceData("a", good)])
    hs = hota_metrics([SequenceData("b", swapped)])
    assert np.isclose(hg["assa"], 1.0)
    assert np.isclose(hs["assa"], 0.5)
    assert np.isclose(hs["deta"], hg["deta"])


CALIB_TEXT = "\n".join(
    [
        "P0: 7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.728540e+02 0 0 0 1 0",
        "P2: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03",
        "R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 "
        "7.402527e-03 4.351614e-03 9.999631e-01",
        "Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 "
        "-9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01",
    ]
)


def test_camera_box_round_trip_and_projection(tmp_path: Path) -> None:
    p = tmp_path / "calib.txt"
    p.write_text(CALIB_TEXT)
    calib: Calibration = read_calibration(p)
    cam = np.array([[1.7, 0.6, 0.8, 2.0, 1.6, 15.0, 0.4], [1.6, 0.7, 0.9, -4.0, 1.7, 30.0, -2.5]])
    ours = camera_to_boxes(cam, calib)
    # Camera z (forward) is LiDAR x; camera x (right) is LiDAR -y; the centre is above the bottom.
    assert ours[0, 0] > 14 and ours[0, 1] < -1.5
    assert ours[0, 2] > -1.5  # centre z of a person standing on the road 1.7 m below the camera
    back = boxes_to_camera(ours, calib)
    d = back - cam
    d[:, 6] = (d[:, 6] + np.pi) % (2 * np.pi) - np.pi
    assert np.allclose(d[:, :6], 0.0, atol=1e-6)
    # The heading is projected onto the LiDAR ground plane: the calibration's small tilt costs < 1e-4 rad.
    assert np.allclose(d[:, 6], 0.0, atol=1e-4)
    b2, valid = project_boxes_2d(cam, calib, (1242, 375))
    assert valid.all()
    u_centre = 721.5377 * 2.0 / 15.0 + 609.5593 + 44.85728 / 15.0
    assert b2[0, 0] < u_centre < b2[0, 2]
    behind = cam.copy()
    behind[:, 5] = -5.0
    assert not project_boxes_2d(behind, calib, (1242, 375))[1].any()
