"""People in view scored against labels (services/demo/truth.py), and ``spbtrack demo --kitti-dir`` printing it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.demo.truth import (
    FrameCount,
    KittiTruth,
    LabelError,
    LiveScore,
    PeopleTally,
    SceneTruth,
    find_kitti_labels,
    match_pairs,
    match_shown,
    score_frames,
    shown_people,
    summary_text,
)
from services.simulator.groundtruth import GroundTruth, GroundTruthFrame
from shared.messages import Track, TrackFrame, TrackState

REPO_ROOT = Path(__file__).resolve().parents[2]
KIT_SEQ = Path(os.environ.get("SPBTRACK_KIT_DIR", str(REPO_ROOT.parent / "shared"))) / "data" / "kitti_seq0000"

# A camera looking along LiDAR +x: camera x = -y, camera y = -z, camera z = x; 1242 x 375 image, centre (621, 187).
CALIB = """P0: 700 0 621 0 0 700 187 0 0 0 1 0
P1: 700 0 621 0 0 700 187 0 0 0 1 0
P2: 700 0 621 0 0 700 187 0 0 0 1 0
P3: 700 0 621 0 0 700 187 0 0 0 1 0
R_rect 1 0 0 0 1 0 0 0 1
Tr_velo_cam 0 -1 0 0 0 0 -1 0 1 0 0 0
Tr_imu_velo 1 0 0 0 0 1 0 0 0 0 1 0
"""


def _label_row(frame: int, tid: int, kind: str, x_fwd: float, y_left: float, bbox: str = "0 0 10 10") -> str:
    # Camera frame bottom centre: (-y, +0.85 below the 1.7 m box centre at LiDAR z = 0, x).
    return f"{frame} {tid} {kind} 0 0 0 {bbox} 1.7 0.6 0.8 {-y_left:.3f} 0.85 {x_fwd:.3f} 0\n"


def _sequence(tmp_path: Path, rows: list[str], frames: int = 3) -> Path:
    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    for k in range(frames):
        np.zeros((10, 4), np.float32).tofile(seq / "velodyne" / f"{k:06d}.bin")
    (seq / "label_0000.txt").write_text("".join(rows))
    (seq / "calib_0000.txt").write_text(CALIB)
    return seq


def _truth(seq: Path) -> KittiTruth:
    files = find_kitti_labels(seq)
    assert files is not None
    return KittiTruth.load(files, seq / "velodyne")


def _box(x: float, y: float) -> list[float]:
    return [x, y, 0.0, 0.8, 0.6, 1.7, 0.0]


def _track(i: int, x: float, y: float, score: float = 0.9, state: TrackState = TrackState.ACTIVE) -> Track:
    return Track(
        id=i,
        state=state,
        box=tuple(_box(x, y)),  # type: ignore[arg-type]
        velocity_mps=(0.0, 0.0),
        acceleration_mps2=(0.0, 0.0),
        score=score,
        age_s=1.0,
        hits=10,
        since_update_s=0.0,
    )


def test_matching_is_one_to_one_within_the_gate_and_maximises_matches() -> None:
    truth = np.array([[0.0, 0.0], [1.0, 0.0]])
    # The nearest pairing (shown 0 to truth 0 at 0.4 m) would leave truth 1 unmatched; the gate allows both.
    shown = np.array([[0.6, 0.0], [-0.7, 0.0], [5.0, 5.0]])
    hit = match_shown(truth, shown, 0.8)
    assert hit.tolist() == [True, True, False]
    assert match_shown(truth, np.array([[0.5, 0.0]]), 0.8).sum() == 1  # one shown person matches one label only
    assert not match_shown(truth, np.array([[3.0, 0.0]]), 1.0).any()
    assert match_shown(np.zeros((0, 2)), shown, 1.0).tolist() == [False, False, False]


def test_match_pairs_marks_as_many_truths_as_shown() -> None:
    truth = np.array([[0.0, 0.0], [1.0, 0.0], [9.0, 9.0]])
    shown = np.array([[0.6, 0.0], [-0.7, 0.0], [5.0, 5.0]])
    found, hit = match_pairs(truth, shown, 0.8)
    assert found.tolist() == [True, True, False] and hit.tolist() == [True, True, False]
    found, hit = match_pairs(truth, np.zeros((0, 2)), 0.8)
    assert found.tolist() == [False, False, False] and hit.tolist() == []


def test_people_in_view_are_confirmed_tracks_at_or_above_the_output_threshold() -> None:
    tracks = [
        _track(1, 5, 0, 0.9),
        _track(2, 6, 0, 0.5),
        _track(3, 7, 0, 0.95, TrackState.CANDIDATE),
        _track(4, 8, 0, 0.99, TrackState.LOST),
    ]
    assert [t.id for t in shown_people(tracks)] == [1, 2]
    assert [t.id for t in shown_people(tracks, 0.8)] == [1]
    assert [t.id for t in shown_people(tracks, 0.5)] == [1, 2]


def test_tally_rates_and_count_tolerance() -> None:
    tally = PeopleTally()
    assert tally.precision is None and tally.recall is None and tally.within_fraction() is None
    tally.add(FrameCount(0, labelled=2, shown=1, matched=1))
    tally.add(FrameCount(1, labelled=1, shown=4, matched=1, ignored=1))  # 5 on screen against 1: off by 4
    tally.add(FrameCount(2, labelled=0, shown=0, matched=0))
    assert tally.precision == pytest.approx(2 / 5)
    assert tally.recall == pytest.approx(2 / 3)
    assert tally.within_fraction(2) == pytest.approx(2 / 3)
    assert tally.mean_abs_count_error() == pytest.approx((1 + 4 + 0) / 3)
    tally.add(FrameCount(1, labelled=1, shown=1, matched=1))  # a frame scored again replaces its count
    assert len(tally.frames) == 3 and tally.within_fraction(2) == 1.0
    assert tally.as_dict()["matched"] == 2


def test_kitti_scoring_counts_only_the_camera_field_of_view(tmp_path: Path) -> None:
    seq = _sequence(
        tmp_path,
        [
            _label_row(0, 1, "Pedestrian", 10.0, 1.0),
            _label_row(0, 2, "Cyclist", 15.0, -3.0),
            _label_row(0, 3, "Car", 20.0, 5.0),  # not a person: a track on it is a false positive
            _label_row(1, 1, "Pedestrian", 10.5, 1.0),
        ],
    )
    truth = _truth(seq)
    assert truth.frame_numbers == (0, 1, 2)
    assert sorted(truth.people) == [0, 1] and len(truth.people[0]) == 2
    np.testing.assert_allclose(truth.people[0][0, :3], [10.0, 1.0, 0.0], atol=1e-6)
    # Both people found, one track behind the car and one far to the side (outside the image), one on the car.
    boxes = [_box(10.2, 1.1), _box(15.0, -3.3), _box(-8.0, 0.0), _box(2.0, 30.0), _box(20.0, 5.0)]
    assert truth.in_view(boxes).tolist() == [True, True, False, False, True]
    c = truth.score(0, boxes)
    assert (c.labelled, c.shown, c.matched, c.ignored) == (2, 3, 2, 0)
    c = truth.score(1, [_box(13.0, 1.0)])  # 2.5 m off: a false positive and a miss
    assert (c.labelled, c.shown, c.matched) == (1, 1, 0)
    c = truth.score(2, [])
    assert (c.labelled, c.shown, c.matched) == (0, 0, 0)


def test_kitti_recall_by_kind_on_a_hand_made_label_file(tmp_path: Path) -> None:
    # Pedestrians (Pedestrian, Person, Person_sitting) and cyclists, every one inside the camera's view.
    seq = _sequence(
        tmp_path,
        [
            _label_row(0, 1, "Pedestrian", 10.0, 1.0),
            _label_row(0, 2, "Person_sitting", 12.0, -2.0),
            _label_row(0, 3, "Cyclist", 15.0, -3.0),
            _label_row(0, 4, "Car", 20.0, 5.0),
            _label_row(1, 5, "Person", 8.0, 0.0),
            _label_row(1, 3, "Cyclist", 15.5, -3.0),
            _label_row(2, 3, "Cyclist", 20.0, 2.0),
        ],
    )
    truth = _truth(seq)
    assert truth.kinds == {0: ("pedestrian", "pedestrian", "cyclist"), 1: ("pedestrian", "cyclist"), 2: ("cyclist",)}
    shown = {
        0: [_box(10.2, 1.1), _box(15.0, -3.3), _box(25.0, 0.0)],  # the Pedestrian and the cyclist, one false
        1: [_box(8.1, 0.0)],  # the Person; the cyclist missed
        2: [_box(23.0, 2.0)],  # 3 m off the cyclist: a false positive and a miss
    }
    c = truth.score(0, shown[0])
    assert (c.labelled, c.shown, c.matched) == (3, 3, 2)
    assert c.labelled_by_kind == {"pedestrian": 2, "cyclist": 1}
    assert c.matched_by_kind == {"pedestrian": 1, "cyclist": 1}
    frames = [
        TrackFrame(site="kitti", stamp_ns=k, tracks=[_track(i, b[0], b[1]) for i, b in enumerate(boxes, start=1)])
        for k, boxes in shown.items()
    ]
    tally = score_frames(truth, frames, 0.8, lambda tf: tf.stamp_ns)
    assert (tally.labelled, tally.matched, tally.shown) == (6, 3, 5)
    assert tally.kinds == ("pedestrian", "cyclist")
    assert (tally.labelled_of("pedestrian"), tally.matched_of("pedestrian")) == (3, 2)
    assert (tally.labelled_of("cyclist"), tally.matched_of("cyclist")) == (3, 1)
    assert tally.recall == pytest.approx(3 / 6) and tally.precision == pytest.approx(3 / 5)
    assert tally.recall_of("pedestrian") == pytest.approx(2 / 3)
    assert tally.recall_of("cyclist") == pytest.approx(1 / 3)
    doc = tally.as_dict()["recall_by_kind"]
    assert doc["pedestrian"] == {"labelled": 3, "matched": 2, "missed": 1, "recall": pytest.approx(2 / 3)}
    assert doc["cyclist"] == {"labelled": 3, "matched": 1, "missed": 2, "recall": pytest.approx(1 / 3)}
    assert set(doc) == {"pedestrian", "cyclist"}  # precision has no split: a false positive has no kind
    text = summary_text(tally, "KITTI labels", 0.8, 1.0)
    assert "precision 0.60  recall 0.50" in text
    assert "recall by kind: pedestrian 0.67 (2 of 3), cyclist 0.33 (1 of 3)" in text
    assert "precision is not split by kind" in text


def test_recall_of_a_kind_nobody_labelled_is_none_and_scenes_have_no_kinds() -> None:
    tally = PeopleTally()
    tally.add(
        FrameCount(
            0,
            1,
            1,
            1,
            labelled_by_kind={"pedestrian": 0, "cyclist": 1},
            matched_by_kind={"pedestrian": 0, "cyclist": 1},
        )
    )
    assert tally.recall_of("pedestrian") is None and tally.recall_of("cyclist") == 1.0
    scene = PeopleTally()
    scene.add(SceneTruth(_scene()).score(0, [_box(1.1, 0.0)]))
    assert scene.kinds == () and "recall_by_kind" not in scene.as_dict()
    assert "by kind" not in summary_text(scene, "scene", 0.0, 0.5)


@pytest.mark.parametrize(
    ("labelled", "shown", "matched", "labelled_by_kind", "matched_by_kind"),
    [
        (1, 1, 2, {}, {}),  # more matches than labelled
        (2, 1, 2, {}, {}),  # more matches than shown
        (1, -1, 0, {}, {}),
        (2, 2, 1, {"pedestrian": 1, "cyclist": 0}, {"pedestrian": 1, "cyclist": 0}),  # kinds miss a labelled person
        (2, 2, 1, {"pedestrian": 1, "cyclist": 1}, {"pedestrian": 0, "cyclist": 0}),  # kinds miss the match
        (2, 2, 2, {"pedestrian": 0, "cyclist": 2}, {"pedestrian": 1, "cyclist": 1}),  # a match of nobody labelled
        (1, 1, 1, {"cyclist": 1}, {"pedestrian": 0, "cyclist": 1}),
    ],
)
def test_frame_counts_that_do_not_add_up_are_refused(
    labelled: int, shown: int, matched: int, labelled_by_kind: dict[str, int], matched_by_kind: dict[str, int]
) -> None:
    with pytest.raises(ValueError, match="frame 3"):
        FrameCount(3, labelled, shown, matched, 0, labelled_by_kind, matched_by_kind)


def test_kitti_dontcare_regions_are_not_false_positives(tmp_path: Path) -> None:
    # A DontCare region around the image centre: a track at 20 m straight ahead projects to (621, 187).
    seq = _sequence(
        tmp_path,
        [
            _label_row(0, 1, "Pedestrian", 10.0, 3.0),
            "0 -1 DontCare -1 -1 -10 580 150 660 230 -1 -1 -1 -1000 -1000 -1000 -10\n",
        ],
    )
    truth = _truth(seq)
    c = truth.score(0, [_box(10.0, 3.0), _box(20.0, 0.0), _box(20.0, -6.0)])
    assert (c.labelled, c.shown, c.matched, c.ignored) == (1, 2, 1, 1)
    assert c.in_view == 3


def test_label_files_in_both_layouts_and_bad_files(tmp_path: Path) -> None:
    kit = _sequence(tmp_path, [_label_row(0, 1, "Pedestrian", 10.0, 0.0)])
    assert find_kitti_labels(kit) == find_kitti_labels(kit / "velodyne")
    training = tmp_path / "training"
    (training / "velodyne" / "0007").mkdir(parents=True)
    (training / "label_02").mkdir()
    (training / "calib").mkdir()
    assert find_kitti_labels(training / "velodyne" / "0007") is None
    (training / "label_02" / "0007.txt").write_text(_label_row(0, 1, "Pedestrian", 10.0, 0.0))
    (training / "calib" / "0007.txt").write_text(CALIB)
    files = find_kitti_labels(training / "velodyne" / "0007")
    assert files is not None and files.labels.name == "0007.txt"
    assert find_kitti_labels(tmp_path / "nowhere") is None
    (kit / "label_0000.txt").write_text("0 1 Pedestrian 0 0\n")
    with pytest.raises(LabelError, match=r"label_0000\.txt:1"):
        _truth(kit)


def _scene() -> GroundTruth:
    frames = []
    for k in range(3):
        frames.append(
            GroundTruthFrame(
                frame=k,
                stamp_ns=1_000_000_000 + k * 100_000_000,
                ids=np.array([1, 2], np.int64),
                boxes=np.array([_box(1.0 + 0.1 * k, 0.0), _box(4.0, 2.0)]),
                zones=[[], []],
                hits={"s1": np.array([50, 2], np.int64)},  # person 2 is hidden (2 returns)
                standing=np.zeros(2, bool),
                occupancy={},
            )
        )
    return GroundTruth(meta={"period_ns": 100_000_000}, frames=frames, crossings=[], people=[])


def test_scene_scoring_ignores_tracks_on_people_nobody_could_see() -> None:
    truth = SceneTruth(_scene())
    c = truth.score(0, [_box(1.1, 0.0), _box(4.1, 2.0), _box(8.0, 8.0)])
    assert (c.labelled, c.shown, c.matched, c.ignored) == (1, 2, 1, 1)
    assert truth.frame_at(1_000_000_000 + 100_000_000 + 20_000_000) == 1
    assert truth.frame_at(5_000_000_000) is None


def test_live_score_scores_each_frame_once_and_skips_unknown_frames() -> None:
    truth = SceneTruth(_scene())
    frames = [
        TrackFrame(site="s", stamp_ns=1_000_000_000 + k * 100_000_000, tracks=[_track(1, 1.0 + 0.1 * k, 0.0)])
        for k in range(3)
    ]
    frames.append(TrackFrame(site="s", stamp_ns=9_000_000_000, tracks=[_track(1, 1.0, 0.0)]))  # after the scene
    live = LiveScore(truth, 0.0, lambda tf: truth.frame_at(tf.stamp_ns))
    live.update(frames[:2])
    assert sorted(live.tally.frames) == [0, 1] and live.latest is not None and live.latest.frame == 1
    live.update(frames)
    assert sorted(live.tally.frames) == [0, 1, 2]
    assert live.tally.precision == 1.0 and live.tally.recall == 1.0
    low = LiveScore(
        truth, 0.95, lambda tf: truth.frame_at(tf.stamp_ns)
    )  # every track below the output threshold: nobody shown
    low.update(frames)
    assert low.tally.shown == 0 and low.tally.recall == 0.0


@pytest.mark.skipif(not (KIT_SEQ / "label_0000.txt").is_file(), reason="the kit's KITTI sequence 0000 is not here")
def test_demo_on_labelled_kitti_frames_prints_precision_and_recall(tmp_path: Path) -> None:
    # The first 20 frames (Pedestrian 2 and the cyclist are labelled there), the kit's label and calibration files.
    seq = tmp_path / "kitti"
    (seq / "velodyne").mkdir(parents=True)
    for k in range(20):
        shutil.copy(KIT_SEQ / "velodyne" / f"{k:06d}.bin", seq / "velodyne")
    shutil.copy(KIT_SEQ / "label_0000.txt", seq)
    shutil.copy(KIT_SEQ / "calib_0000.txt", seq)
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), SPBTRACK_CACHE_DIR=str(tmp_path / "cache"))
    argv = [sys.executable, "-m", "services", "demo", "--no-dashboard", "--kitti-dir", str(seq)]
    # A run folder relative to the working directory (the services run inside it: their config paths must hold).
    argv += ["--run-dir", "run", "--json", str(tmp_path / "run.json")]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    console = proc.stdout + proc.stderr
    assert proc.returncode == 0, console[-3000:]
    assert "people in view against the labels (KITTI labels, camera field of view" in proc.stdout, console[-3000:]
    assert "labelled: " in proc.stdout  # the live line
    doc = json.loads((tmp_path / "run.json").read_text())["people_in_view"]
    assert doc["min_score"] == 0.8
    assert 0 < doc["frames"] <= 20
    assert doc["frames"] <= doc["labelled"] <= 2 * doc["frames"]  # the cyclist in every frame, Pedestrian 2 early
    by_kind = doc["recall_by_kind"]
    assert by_kind["cyclist"]["labelled"] == doc["frames"]  # one cyclist box in each of the first 20 frames
    assert by_kind["pedestrian"]["labelled"] <= 6  # Pedestrian 2's boxes among them
    assert sum(k["labelled"] for k in by_kind.values()) == doc["labelled"]
    assert sum(k["matched"] for k in by_kind.values()) == doc["matched"]
    assert "recall by kind: pedestrian " in proc.stdout, console[-3000:]
    track_cfg = (tmp_path / "run" / "config" / "track.yaml").read_text()
    assert "tracker_preset: core" in track_cfg
