"""The static background model: learning, not absorbing a person who stands still, persistence, relearn."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from detector_scene import Person, Room

from services.detector.geometric import GeometricConfig, GeometricDetector
from services.detector.presets import with_preset
from shared.geometry import Pose

DT_NS = 500_000_000  # 2 Hz keeps the simulated minutes quick; the model's clocks are all in seconds
STAND = (2.0, 1.0)


def _detector(protect_score: float = 0.3, path: str | None = None) -> GeometricDetector:
    opts = with_preset(
        "qt128",
        {
            "static_sensor": True,
            "score": {"horizontal_resolution_deg": 0.8, "vertical_resolution_deg": 1.6},
            "background": {
                "learning_s": 20.0,
                "update_interval_s": 1.0,
                # A short time constant: an unprotected person would be absorbed within about 100 s.
                "update_tau_s": 60.0,
                "protect_score": protect_score,
                "range_m": 8.0,
                "path": path,
            },
        },
    )
    return GeometricDetector(GeometricConfig.model_validate(opts))


def _script() -> list[tuple[str, list[Person]]]:
    """(phase, people) per frame: empty learning, walk in, stand 5 minutes, walk out, empty."""
    frames: list[tuple[str, list[Person]]] = [("learn", [])] * 40
    start, stop = np.array([4.2, -3.2]), np.array(STAND)
    for k in range(20):
        p = start + (stop - start) * (k + 1) / 20
        frames.append(("walk_in", [Person(float(p[0]), float(p[1]))]))
    frames += [("stand", [Person(*STAND)])] * 600
    out = np.array([4.2, 3.2])
    for k in range(20):
        p = stop + (out - stop) * (k + 1) / 20
        frames.append(("walk_out", [Person(float(p[0]), float(p[1]))]))
    frames += [("empty", [])] * 20
    return frames


def _run(det: GeometricDetector, stop_when_lost: bool = False) -> dict[str, list[bool]]:
    room = Room()
    pose = Pose(position_m=room.sensor_m)
    found: dict[str, list[bool]] = {}
    for i, (phase, people) in enumerate(_script()):
        out = det.detect(room.scan(people), pose, i * DT_NS)
        if not people:
            near_stand = np.hypot(out.boxes[:, 0] - STAND[0], out.boxes[:, 1] - STAND[1]) < 0.5
            found.setdefault(phase + "_ghost", []).append(bool((out.scores[near_stand] >= 0.3).any()))
            continue
        p = people[0]
        near = np.hypot(out.boxes[:, 0] - p.x_m, out.boxes[:, 1] - p.y_m) < 0.35
        hit = bool((out.scores[near] >= 0.5).any())
        found.setdefault(phase, []).append(hit)
        if stop_when_lost and phase == "stand" and not hit:
            break
    return found


def test_person_standing_for_minutes_is_detected_throughout_and_not_absorbed() -> None:
    det = _detector()
    found = _run(det)
    bg = det.background
    assert bg is not None and bg.learned
    # Detected in every frame while present, including 300 s of standing still.
    for phase in ("walk_in", "stand", "walk_out"):
        assert all(found[phase]), f"missed in {found[phase].count(False)} frames while {phase}"
    assert len(found["stand"]) == 600
    # The voxels where the person stood never became background ...
    flat, inside = bg.voxel_index(np.array([[STAND[0], STAND[1], z] for z in np.arange(0.3, 1.6, 0.1)], np.float32))
    assert inside.all() and not bg.background.reshape(-1)[flat].any()
    # ... the room did (walls, cabinet), and nothing person-like is left where they stood once they left.
    assert bg.background_voxels > 1000
    assert not any(found["empty_ghost"])
    assert not any(found["learn_ghost"][-5:])


def test_without_protection_the_same_person_is_absorbed() -> None:
    """The control: with confirmed-foreground protection off, the standing person fades into the background."""
    found = _run(_detector(protect_score=1.0), stop_when_lost=True)
    assert not all(found["stand"]), "an unprotected standing person should be absorbed within 5 minutes"


def test_background_persists_across_restarts_and_relearns(tmp_path: Path) -> None:
    path = tmp_path / "bg" / "sensor-a.npz"
    room = Room()
    pose = Pose(position_m=room.sensor_m)
    det = _detector(path=str(path))
    for i in range(42):
        det.detect(room.scan([]), pose, i * DT_NS)
    assert det.background is not None and det.background.learned
    learned = det.background.background.copy()
    det.close()
    assert path.exists()
    again = _detector(path=str(path))
    again.detect(room.scan([Person(*STAND)]), pose, 0)
    assert again.background is not None and again.background.learned  # no new learning period
    np.testing.assert_array_equal(again.background.background, learned)
    again.relearn_background()
    assert not again.background.learned and again.background.background_voxels == 0
    # A state file for another geometry is not used.
    other = GeometricDetector(
        GeometricConfig.model_validate(
            with_preset("qt128", {"static_sensor": True, "background": {"range_m": 9.0, "path": str(path)}})
        )
    )
    other.detect(room.scan([]), pose, 0)
    assert other.background is not None and not other.background.learned


def test_a_gap_in_time_is_no_evidence_and_the_clock_may_go_back() -> None:
    room = Room()
    pose = Pose(position_m=room.sensor_m)
    det = _detector(protect_score=1.0)  # no protection: only the long-term average guards the person
    for i in range(42):
        det.detect(room.scan([]), pose, i * DT_NS)
    bg = det.background
    assert bg is not None and bg.learned
    # An hour without frames, then a few frames with a person: the person must not be absorbed at once.
    t = 42 * DT_NS + 3600 * 10**9
    for i in range(6):
        out = det.detect(room.scan([Person(*STAND)]), pose, t + i * DT_NS)
    assert (out.scores[np.hypot(out.boxes[:, 0] - STAND[0], out.boxes[:, 1] - STAND[1]) < 0.35] >= 0.5).any()
    flat, _ = bg.voxel_index(np.array([[STAND[0], STAND[1], 1.0]], np.float32))
    assert bg.ema.reshape(-1)[flat[0]] < 0.1
    # The clock jumps back a day: the model keeps working.
    for i in range(4):
        det.detect(room.scan([]), pose, i * DT_NS)
    assert bg.learned


def test_periodic_saves_of_different_states_are_staggered() -> None:
    from services.detector.background import SaveSchedule

    s_ns = 1_000_000_000

    def saves(key: str, forced_at_s: float | None = None) -> list[float]:
        sched, out = SaveSchedule(60.0, key), []
        for k in range(0, 2000):  # 200 s of frames at 10 Hz
            t = k * s_ns // 10
            force = forced_at_s is not None and k == int(forced_at_s * 10)
            if sched.due(t, force):
                sched.saved(t, forced=force)
                out.append(t / s_ns)
        return out

    a, b = saves("bg/site-s00.npz"), saves("bg/site-s01.npz")
    assert a == saves("bg/site-s00.npz")  # the same state saves at the same moments
    assert a[0] != b[0] and 0 < a[0] <= 60 and 0 < b[0] <= 60
    assert all(abs(y - x - 60) < 0.2 for x, y in itertools.pairwise(a))  # every interval after the first
    # a forced save (the end of learning) re-anchors the stagger
    f = saves("bg/site-s00.npz", forced_at_s=30.0)
    assert f[0] == 30.0 and abs(f[1] - (30.0 + 60 * (1 - SaveSchedule(60.0, "bg/site-s00.npz").stagger))) < 0.2
    assert SaveSchedule(60.0).stagger == 0.0 and 0.0 <= SaveSchedule(60.0, "x").stagger < 1.0
