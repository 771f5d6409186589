"""The organised (range-image) path of the geometric detector on a ray-cast QT128 office, and its fall-backs."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from services.detector.geometric import GeometricConfig, GeometricDetector
from services.detector.presets import with_preset
from services.detector.range_image import (
    RangeImageBackground,
    RangeImageConfig,
    higher_quantile,
    range2_m2,
    state_path_for,
)
from shared.geometry import Pose
from shared.sim.beams import Qt128Calibration, RotationSchedule, rotation_schedule
from shared.sim.people import BodyParams, body_primitives
from shared.sim.render import NoiseOptions, PersonPose, SensorRenderer
from shared.sim.scenes import Scene, build_scene

PERIOD_NS = 100_000_000
LEARN_S = 1.0
# Floor positions in the office seen from its first sensor, spread over near, mid and far range.
PEOPLE_XY = ((8.0, 7.5), (10.5, 5.0), (4.0, 5.5), (13.0, 8.0))

Frame = tuple[npt.NDArray[np.float32], npt.NDArray[np.uint16]]


@lru_cache(maxsize=1)
def _office() -> tuple[Scene, RotationSchedule, SensorRenderer, Pose]:
    scene = build_scene("office")
    schedule = rotation_schedule(Qt128Calibration.load(), 10, True)
    spec = scene.sensors[0]
    renderer = SensorRenderer(scene, spec, schedule, True, NoiseOptions())
    return scene, schedule, renderer, Pose(spec.position_m, spec.rotation_deg)


def _people(xy: tuple[tuple[float, float], ...]) -> list[PersonPose]:
    out = []
    for i, (x, y) in enumerate(xy):
        posed = body_primitives(BodyParams(1.75, 1.0, 40, 20, 1.2), x, y, 0.3 * i, 1.0, 1.0)
        out.append(PersonPose(i, np.array([x, y]), 1.75, posed.centres[0], posed.scale_rot[0], posed.reflectivity[0]))
    return out


def _frame(people: list[PersonPose], seed: int) -> Frame:
    """Both returns of one rotation, as the ingestor gives them: points (N, 4) and the channel of each."""
    _, schedule, renderer, _ = _office()
    out = renderer.render(people, np.random.default_rng(seed))
    pts, rings = [], []
    for k in range(out.range_m.shape[0]):
        ok = out.range_m[k] > 0
        if k == 1:  # the strongest return, where it is not the last one
            ok &= out.range_m[1] != out.range_m[0]
        xyz = schedule.directions[ok] * out.range_m[k][ok, None]
        pts.append(np.concatenate([xyz, out.intensity[k][ok, None]], axis=1))
        rings.append(schedule.ray_channel[ok])
    return np.concatenate(pts).astype(np.float32), np.concatenate(rings).astype(np.uint16)


@lru_cache(maxsize=1)
def _frames() -> tuple[list[Frame], list[Frame]]:
    """The learning frames (empty office) and frames with the people."""
    learn = [_frame([], s) for s in range(int(LEARN_S * 10) + 2)]
    busy = [_frame(_people(PEOPLE_XY), 100 + s) for s in range(3)]
    return learn, busy


def _detector(tmp_path: Path | None = None, **over: object) -> GeometricDetector:
    opts: dict[str, object] = {"static_sensor": True, "background": {"learning_s": LEARN_S}}
    if tmp_path is not None:
        opts["background"] = {"learning_s": LEARN_S, "path": str(tmp_path / "bg.npz")}
    opts.update(over)
    return GeometricDetector(GeometricConfig.model_validate(with_preset("qt128", opts)))


def _learned(det: GeometricDetector, rings: bool = True) -> int:
    learn, _ = _frames()
    pose = _office()[3]
    for k, (pts, ring) in enumerate(learn):
        det.detect(pts, pose, k * PERIOD_NS, ring=ring if rings else None)
    return len(learn)


def _found(boxes: npt.NDArray[np.float32], scores: npt.NDArray[np.float32]) -> int:
    """How many of the placed people a box scored >= 0.5 lies within 0.5 m of (BEV centre)."""
    good = boxes[scores >= 0.5]
    return sum(bool(len(good)) and float(np.min(np.hypot(good[:, 0] - x, good[:, 1] - y))) <= 0.5 for x, y in PEOPLE_XY)


def test_organised_path_finds_the_people_from_a_few_points() -> None:
    pose = _office()[3]
    organised, plain = _detector(), _detector(range_image={"enabled": False})
    k0 = _learned(organised)
    _learned(plain)
    assert organised.range_image is not None and organised.range_image.learned
    for k, (pts, ring) in enumerate(_frames()[1]):
        d = organised.detect(pts, pose, (k0 + k) * PERIOD_NS, ring=ring)
        ref = plain.detect(pts, pose, (k0 + k) * PERIOD_NS, ring=ring)
        assert d.extras["organised"] == 1.0 and ref.extras["organised"] == 0.0
        # The static office is dropped at the range image: a small share of the points goes on.
        assert d.extras["points_range_foreground"] < 0.1 * len(pts)
        assert _found(d.boxes, d.scores) >= _found(ref.boxes, ref.scores)
        assert _found(d.boxes, d.scores) >= 3
        # No box scored >= 0.5 away from the people (the empty office gives none).
        good = d.boxes[d.scores >= 0.5]
        near = [min(np.hypot(b[0] - x, b[1] - y) for x, y in PEOPLE_XY) for b in good]
        assert all(n <= 0.5 for n in near)


def test_frames_without_rings_take_the_unorganised_path_unchanged() -> None:
    pose = _office()[3]
    default, off = _detector(), _detector(range_image={"enabled": False})
    k0 = _learned(default, rings=False)
    _learned(off, rings=False)
    assert default.range_image is None  # never created without channels
    for k, (pts, _ring) in enumerate(_frames()[1]):
        a = default.detect(pts, pose, (k0 + k) * PERIOD_NS)
        b = off.detect(pts, pose, (k0 + k) * PERIOD_NS)
        assert a.extras["organised"] == 0.0
        np.testing.assert_array_equal(a.boxes, b.boxes)
        np.testing.assert_array_equal(a.scores, b.scores)


def test_missing_or_mismatched_rings_of_one_frame_fall_back() -> None:
    pose = _office()[3]
    det = _detector()
    k0 = _learned(det)
    pts, ring = _frames()[1][0]
    without = det.detect(pts, pose, k0 * PERIOD_NS)
    short = det.detect(pts, pose, (k0 + 1) * PERIOD_NS, ring=ring[:-5])
    floats = det.detect(pts, pose, (k0 + 2) * PERIOD_NS, ring=ring.astype(np.float32))
    for d in (without, short, floats):
        assert d.extras["organised"] == 0.0
        assert _found(d.boxes, d.scores) >= 3
    assert det.range_image is not None and det.range_image.learned  # the model is kept for the next frame


def test_a_frame_of_another_size_with_nans_and_unknown_channels() -> None:
    pose = _office()[3]
    det = _detector()
    k0 = _learned(det)
    pts, ring = _frames()[1][1]
    rng = np.random.default_rng(3)
    keep = np.sort(rng.choice(len(pts), size=len(pts) * 2 // 3, replace=False))  # a third of the returns lost
    sub, sub_ring = pts[keep].copy(), ring[keep].copy()
    sub[::97, 0] = np.nan  # non-finite rows are dropped and counted, their channels with them
    sub[::89, 3] = np.inf
    sub_ring[::50] = 300  # channels beyond the model's are never dropped
    d = det.detect(sub, pose, k0 * PERIOD_NS, ring=sub_ring)
    assert d.extras["organised"] == 1.0
    n_bad = int((~np.isfinite(sub[:, :4]).all(axis=1)).sum())
    assert d.extras["points_dropped_nonfinite"] == n_bad > 0
    assert d.extras["points_range_foreground"] >= int((sub_ring == 300).sum()) - n_bad
    assert _found(d.boxes, d.scores) >= 3
    empty = det.detect(np.zeros((0, 4), np.float32), pose, (k0 + 1) * PERIOD_NS, ring=np.zeros(0, np.uint16))
    assert len(empty.boxes) == 0


def test_a_sensor_that_moves_relearns_and_a_moving_sensor_never_uses_it() -> None:
    _, _, _, pose = _office()
    det = _detector()
    k0 = _learned(det)
    pts, ring = _frames()[1][0]
    moved = Pose(pose.position_m + np.array([0.0, 0.0, 0.3]), pose.rotation_deg)
    d = det.detect(pts, moved, k0 * PERIOD_NS, ring=ring)
    assert d.extras["organised"] == 0.0
    assert det.range_image is not None and not det.range_image.learned
    mobile = GeometricDetector(GeometricConfig.model_validate(with_preset("qt128", {"static_sensor": False})))
    for k, (p, r) in enumerate(_frames()[0][:3]):
        assert mobile.detect(p, pose, k * PERIOD_NS, ring=r).extras["organised"] == 0.0
    assert mobile.range_image is None


def test_state_persists_and_a_restart_starts_organised(tmp_path: Path) -> None:
    pose = _office()[3]
    det = _detector(tmp_path)
    k0 = _learned(det)
    assert det.range_image is not None
    learned_bg = det.range_image.background_m.copy()
    det.close()
    state = tmp_path / "bg.range.npz"
    assert state.is_file() and state_path_for(str(tmp_path / "bg.npz")) == str(state)
    again = _detector(tmp_path)
    pts, ring = _frames()[1][0]
    d = again.detect(pts, pose, (k0 + 50) * PERIOD_NS, ring=ring)
    assert d.extras["organised"] == 1.0  # no relearning
    assert again.range_image is not None
    np.testing.assert_array_equal(again.range_image.background_m, learned_bg)
    assert _found(d.boxes, d.scores) >= 3
    # A corrupt file is a logged relearn, not a crash.
    again.close()
    state.write_bytes(b"not a state file")
    third = _detector(tmp_path)
    d = third.detect(pts, pose, (k0 + 60) * PERIOD_NS, ring=ring)
    assert d.extras["organised"] == 0.0
    assert third.range_image is not None and not third.range_image.learned


def _cell_frame(range_m: float, n: int = 8) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """``n`` returns straight ahead on channel 0 at ``range_m``: squared ranges and cells."""
    model = RangeImageBackground(RangeImageConfig(channels=1), (0.0,))
    pts = np.tile(np.array([[range_m, 0.0, 0.0, 10.0]], np.float32), (n, 1))
    return range2_m2(pts), model.cells(pts, np.zeros(n, np.uint16))


def test_learning_quantile_margin_and_removed_objects() -> None:
    cfg = RangeImageConfig(channels=1, learning_s=2.0, learn_samples=10, update_interval_s=1.0, update_tau_s=2.0)
    model = RangeImageBackground(cfg, (0.0,), learning_s=99.0)
    assert model.learning_s == 2.0 and model.learn_fraction == 0.65
    wall, person = _cell_frame(5.0), _cell_frame(2.0)
    t = 0
    for k in range(21):  # a person in front of the wall in 2 of 10 sampled frames is not learned
        r2, cell = person if k < 4 else wall
        model.observe(r2, cell, t, None)
        t += PERIOD_NS
    assert model.learned
    assert model.background_m[wall[1][0]] == pytest.approx(5.0)
    assert len(model.foreground(*person)) == 8
    assert len(model.foreground(*wall)) == 0
    assert len(model.foreground(*_cell_frame(4.8))) == 0  # within the margin (0.25 m)
    assert len(model.foreground(*_cell_frame(4.6))) == 8
    # The wall's object is taken away: returns beyond it for longer than the time constant stop the dropping.
    far = _cell_frame(9.0)
    for _ in range(40):
        t += 1_000_000_000
        model.observe(*far, t, None)
    assert not np.isfinite(model.background_m[wall[1][0]])
    assert len(model.foreground(*wall)) == 8


def test_channels_beyond_the_model_are_kept() -> None:
    model = RangeImageBackground(RangeImageConfig(channels=4), (0.0,))
    pts = np.array([[1.0, 0.0, 0.0, 1.0], [0.0, -1.0, 0.0, 1.0], [np.nan, 0.0, 0.0, 1.0]], np.float32)
    cell = model.cells(pts, np.array([0, 9, 3], np.uint16))
    assert cell[1] == model.n_cells
    assert 0 <= cell[0] < model.n_cells and 0 <= cell[2] < model.n_cells


def test_sensor_detector_passes_the_frames_rings_and_keeps_state_beside_the_background(tmp_path: Path) -> None:
    from services.detector.sensor import SensorDetector
    from shared.config import PcapSource, PoseConfig, SensorConfig
    from shared.messages import PointFrame

    scene, _, _, _ = _office()
    spec = scene.sensors[0]
    sensor = SensorConfig(
        id="qt_a",
        model="qt128",
        source=PcapSource(path=tmp_path / "unused.pcap"),
        pose=PoseConfig(position_m=tuple(spec.position_m), rotation_deg=tuple(spec.rotation_deg)),
    )
    sd = SensorDetector(sensor, "geometric", {"background": {"learning_s": LEARN_S}}, tmp_path / "bg-qt_a.npz")
    learn, busy = _frames()
    frames = [*learn, *busy]
    for k, (pts, ring) in enumerate(frames):
        n = len(pts)
        frame = PointFrame(
            site="s",
            sensor="qt_a",
            seq=k,
            stamp_ns=1_000_000_000 + k * PERIOD_NS,
            received_ns=0,
            model="qt128",
            points=pts,
            time_offset_ns=np.zeros(n, np.uint32),
            ring=ring,
        )
        out = sd.detect_frame(frame, 0)
        assert out.time_offset_ns is not None and len(out.time_offset_ns) == len(out.boxes)
    detector = sd.detector
    assert isinstance(detector, GeometricDetector) and detector.range_image is not None
    assert detector.range_image.learned
    assert _found(out.boxes, out.scores) >= 3
    sd.close()
    assert (tmp_path / "bg-qt_a.range.npz").is_file() and (tmp_path / "bg-qt_a.npz").is_file()


def test_higher_quantile_equals_numpys_for_every_sample_count() -> None:
    """The learned background's selection is numpy's ``higher`` quantile, value for value, with empty cells (inf)."""
    rng = np.random.default_rng(3)
    for n in range(1, 49):
        samples = [np.where(rng.random(500) < 0.2, np.inf, rng.random(500) * 30).astype(np.float16) for _ in range(n)]
        for q in (0.0, 0.1, 0.5, 0.65, 0.9, 1.0):
            want = np.quantile(np.stack(samples).astype(np.float32), q, axis=0, method="higher")
            got = higher_quantile(samples, q)
            assert got.dtype == np.float32
            np.testing.assert_array_equal(got, want)
