"""Multi-sensor alignment core: perturbed poses of simulated sites come back to 0.5 deg and 5 cm; failures are clear.

The sites are the simulator's office (two sensors facing each other) and lobby (three sensors) rendered through the
QT128 beam geometry with range noise and dropouts; each non-reference sensor starts from its true pose perturbed by up
to 10 deg and 1 m (and height, roll, pitch errors).
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.align_accuracy import PERTURBATIONS, Perturbation, perturbed, render_static_frames
from shared.calibration.align import (
    AlignmentError,
    AlignOptions,
    Plan,
    align_site,
    icp_2d,
    pose_errors,
    static_background,
)
from shared.geometry import Pose

FloatArray = np.ndarray


@pytest.fixture(scope="module")
def office() -> tuple[dict[str, list[FloatArray]], dict[str, Pose]]:
    return render_static_frames("office", n_frames=2)


@pytest.fixture(scope="module")
def lobby() -> tuple[dict[str, list[FloatArray]], dict[str, Pose]]:
    return render_static_frames("lobby", n_frames=2)


def _check(results: list, truth: dict[str, Pose]) -> None:
    for r in results:
        assert r.ok, r.message
        err = pose_errors(r.pose, truth[r.sensor])
        assert err["yaw_deg"] <= 0.5, (r.sensor, err)
        assert err["xy_m"] <= 0.05, (r.sensor, err)
        assert err["height_m"] <= 0.03, (r.sensor, err)
        assert err["roll_deg"] <= 0.3 and err["pitch_deg"] <= 0.3, (r.sensor, err)
        if not r.reference:
            assert r.icp is not None and r.icp.rms_m < 0.05 and r.icp.inlier_fraction > 0.3


@pytest.mark.parametrize("pert", PERTURBATIONS[:4], ids=lambda p: p.label())
def test_office_perturbed_poses_are_recovered(
    office: tuple[dict[str, list[FloatArray]], dict[str, Pose]], pert: Perturbation
) -> None:
    frames, truth = office
    rough = perturbed(truth, "qt_west", pert)
    # The rough pose really is off by what the perturbation says (so the test starts from up to 10 deg, 1 m).
    err0 = pose_errors(rough["qt_east"], truth["qt_east"])
    assert err0["yaw_deg"] == pytest.approx(abs(pert.yaw_deg))
    assert err0["xy_m"] == pytest.approx(np.hypot(pert.dx_m, pert.dy_m))
    _check(align_site(frames, rough, "qt_west"), truth)


@pytest.mark.parametrize("pert", PERTURBATIONS[:2], ids=lambda p: p.label())
def test_lobby_three_sensors_are_recovered(
    lobby: tuple[dict[str, list[FloatArray]], dict[str, Pose]], pert: Perturbation
) -> None:
    frames, truth = lobby
    rough = perturbed(truth, "qt_sw", pert)
    results = align_site(frames, rough, "qt_sw")
    assert [r.sensor for r in results] == ["qt_sw", "qt_ne", "qt_n"]
    _check(results, truth)


def test_another_reference_defines_the_frame(office: tuple[dict[str, list[FloatArray]], dict[str, Pose]]) -> None:
    """With the east sensor as reference, its configured yaw and x, y are kept and the west one is placed."""
    frames, truth = office
    rough = perturbed(truth, "qt_east", Perturbation(-8.0, 0.5, -0.7))
    results = align_site(frames, rough, "qt_east")
    assert results[0].sensor == "qt_east" and results[0].reference
    _check(results, truth)


def test_too_little_overlap_fails_with_a_message(
    office: tuple[dict[str, list[FloatArray]], dict[str, Pose]],
    lobby: tuple[dict[str, list[FloatArray]], dict[str, Pose]],
) -> None:
    """A lobby sensor placed in the office shares no walls with the office's reference: it is not aligned."""
    o_frames, o_truth = office
    l_frames, l_truth = lobby
    frames = {"qt_west": o_frames["qt_west"], "qt_n": l_frames["qt_n"]}
    rough = {"qt_west": o_truth["qt_west"], "qt_n": Pose((15.0, 8.0, 3.6), l_truth["qt_n"].rotation_deg)}
    results = align_site(frames, rough, "qt_west")
    assert results[0].ok
    bad = results[1]
    assert not bad.ok
    assert "overlap too small" in bad.message and "mutual inliers" in bad.message


def test_rough_pose_too_far_off_fails(office: tuple[dict[str, list[FloatArray]], dict[str, Pose]]) -> None:
    """A rough pose far outside the search (60 deg, 7 m) is reported as failed, not returned as if it were good."""
    frames, truth = office
    rough = perturbed(truth, "qt_west", Perturbation(60.0, 6.0, 4.0))
    bad = align_site(frames, rough, "qt_west", AlignOptions(yaw_search_deg=8.0))[1]
    assert not bad.ok and "overlap too small" in bad.message
    assert bad.icp is not None and bad.icp.inlier_fraction < 0.15


def test_static_background_ignores_walkers() -> None:
    """A person walking across the frames leaves no points in the background; a static wall keeps all of its."""
    rng = np.random.default_rng(0)
    wall = np.column_stack([np.full(2000, 5.0), rng.uniform(-3, 3, 2000), rng.uniform(-2, 1, 2000)])
    frames = []
    for k in range(10):
        person = np.column_stack(
            [rng.normal(2.0, 0.1, 300), rng.normal(-2.5 + 0.5 * k, 0.1, 300), rng.uniform(-2.5, -0.8, 300)]
        )
        frames.append(np.concatenate([wall + rng.normal(0, 0.005, wall.shape), person]))
    bg = static_background(frames, voxel_m=0.1, static_fraction=0.6)
    assert len(bg) > 500
    assert np.all(np.abs(bg[:, 0] - 5.0) < 0.1)  # every background point is on the wall
    # Without the occupancy filter (one frame), the person would be there.
    one = static_background(frames[:1], voxel_m=0.1)
    assert np.any(np.abs(one[:, 0] - 2.0) < 0.3)


def test_parallel_walls_only_report_a_weak_direction() -> None:
    """Two long parallel walls fix y and yaw but not x: the result says so."""
    x = np.linspace(0, 30, 1200)
    xy = np.concatenate([np.column_stack([x, np.zeros_like(x)]), np.column_stack([x, np.full_like(x, 3.0)])])
    normals = np.tile([0.0, 1.0], (len(xy), 1))
    target = Plan(xy, normals)
    source = Plan(xy[(xy[:, 0] > 5) & (xy[:, 0] < 25)], normals[(xy[:, 0] > 5) & (xy[:, 0] < 25)])
    res = icp_2d(source, target, 0.02, [0.3, 0.2], AlignOptions())
    assert abs(res.yaw_rad) < 1e-3 and abs(res.t_m[1]) < 0.01
    assert res.weak_direction is not None and abs(res.weak_direction[0]) > 0.99


def test_bad_inputs_are_clear_errors(office: tuple[dict[str, list[FloatArray]], dict[str, Pose]]) -> None:
    frames, truth = office
    with pytest.raises(ValueError, match="two or more"):
        align_site({"qt_west": frames["qt_west"]}, truth)
    with pytest.raises(ValueError, match="no rough pose"):
        align_site(frames, {"qt_west": truth["qt_west"]})
    with pytest.raises(ValueError, match="reference"):
        align_site(frames, truth, "nope")
    wall_only = {"qt_west": [np.column_stack([np.full(500, 3.0), np.linspace(-2, 2, 500), np.zeros(500)])]}
    with pytest.raises(AlignmentError, match="reference qt_west: floor"):
        align_site({**wall_only, "qt_east": frames["qt_east"]}, truth, "qt_west")
    with pytest.raises(ValueError, match="shape"):
        static_background([np.zeros((5, 2))])
