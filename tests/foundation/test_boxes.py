"""Box geometry against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.boxes import (
    bev_corners,
    bev_hull_area,
    bev_intersection_area,
    bev_iou_matrix,
    corners_3d,
    giou3d_matrix,
    iou3d_matrix,
    nms_bev,
)


def box(x: float, y: float, z: float, ln: float, w: float, h: float, yaw: float) -> np.ndarray:
    return np.array([[x, y, z, ln, w, h, yaw]], dtype=np.float64)


def test_corners_axis_aligned() -> None:
    c = bev_corners(box(1, 2, 0, 4, 2, 1, 0))[0]
    assert {tuple(p) for p in np.round(c, 9)} == {(3, 1), (3, 3), (-1, 3), (-1, 1)}
    c3 = corners_3d(box(0, 0, 1, 2, 2, 2, 0))[0]
    assert np.allclose(c3[:4, 2], 0.0) and np.allclose(c3[4:, 2], 2.0)


def test_corners_rotated_90() -> None:
    c = bev_corners(box(0, 0, 0, 4, 2, 1, math.pi / 2))[0]
    # Length now along y.
    assert np.isclose(c[:, 1].max(), 2) and np.isclose(c[:, 0].max(), 1)


def test_identical_boxes() -> None:
    a = box(1, 1, 1, 2, 1, 1.5, 0.3)
    assert np.isclose(iou3d_matrix(a, a)[0, 0], 1.0)
    assert np.isclose(giou3d_matrix(a, a)[0, 0], 1.0)
    assert np.isclose(bev_iou_matrix(a, a)[0, 0], 1.0)


def test_shifted_axis_aligned() -> None:
    a = box(0, 0, 0, 2, 2, 2, 0)
    b = box(1, 0, 0, 2, 2, 2, 0)
    # Overlap 1 x 2 x 2 = 4, union 8 + 8 - 4 = 12, hull 3 x 2 x 2 = 12.
    assert np.isclose(iou3d_matrix(a, b)[0, 0], 4 / 12)
    assert np.isclose(giou3d_matrix(a, b)[0, 0], 4 / 12)
    # Half height offset: overlap 1 x 2 x 1 = 2, union 14, enclosing 3 x 2 x 3 = 18.
    c = box(1, 0, 1, 2, 2, 2, 0)
    assert np.isclose(iou3d_matrix(a, c)[0, 0], 2 / 14)
    assert np.isclose(giou3d_matrix(a, c)[0, 0], 2 / 14 - (18 - 14) / 18)


def test_rotated_45_square_on_square() -> None:
    # Unit-diagonal rotated square inside a 2x2 square: intersection is an octagon.
    a = box(0, 0, 0, 2, 2, 1, 0)
    b = box(0, 0, 0, 2, 2, 1, math.pi / 4)
    # Two 2x2 squares, one at 45 deg: intersection is a regular octagon with area 8 (sqrt 2 - 1).
    inter = bev_intersection_area(bev_corners(a), bev_corners(b))[0]
    assert np.isclose(inter, 8 * (math.sqrt(2) - 1))
    iou = iou3d_matrix(a, b)[0, 0]
    assert np.isclose(iou, inter / (8 - inter))
    # Hull: octagon with vertices at the 8 corners: area = 2 * sqrt(2) * 2 ... computed by hand below.
    hull = bev_hull_area(bev_corners(a), bev_corners(b))[0]
    r = math.sqrt(2)  # circumradius of both squares
    assert np.isclose(hull, 0.5 * 8 * r * r * math.sin(math.pi / 4))


def test_non_overlapping() -> None:
    a = box(0, 0, 0, 1, 1, 1, 0.2)
    b = box(5, 0, 0, 1, 1, 1, -0.7)
    assert iou3d_matrix(a, b)[0, 0] == 0.0
    g = giou3d_matrix(a, b)[0, 0]
    assert -1.0 < g < 0.0
    # Axis aligned, 1 m gap: hull 3 x 1 x 1 = 3, union 2 -> GIoU = -(3 - 2) / 3.
    c = box(2, 0, 0, 1, 1, 1, 0)
    assert np.isclose(giou3d_matrix(box(0, 0, 0, 1, 1, 1, 0), c)[0, 0], -1 / 3)
    # Overlapping in BEV but not in height.
    d = box(0, 0, 3, 1, 1, 1, 0.2)
    assert iou3d_matrix(a, d)[0, 0] == 0.0
    assert bev_iou_matrix(a, d)[0, 0] == pytest.approx(1.0)


def test_contained() -> None:
    a = box(0, 0, 0, 4, 4, 4, 0.0)
    b = box(0.5, 0.3, 0.2, 1, 1, 1, 0.9)
    assert np.isclose(iou3d_matrix(a, b)[0, 0], 1 / 64)
    assert np.isclose(giou3d_matrix(a, b)[0, 0], 1 / 64)
    assert np.isclose(bev_iou_matrix(b, a)[0, 0], 1 / 16)


def test_yaw_pi_symmetry_and_matrix_shapes() -> None:
    a = np.array([[0, 0, 0, 2, 1, 1, 0.3], [3, 3, 0, 1, 1, 1, 0.0]])
    b = a.copy()
    b[:, 6] += math.pi
    m = iou3d_matrix(a, b)
    assert m.shape == (2, 2)
    assert np.allclose(np.diag(m), 1.0)
    assert iou3d_matrix(np.zeros((0, 7)), a).shape == (0, 2)


def test_nms_bev() -> None:
    boxes = np.array([[0, 0, 0, 1, 1, 1, 0], [0.1, 0, 0, 1, 1, 1, 0], [5, 5, 0, 1, 1, 1, 0], [0.6, 0, 0, 1, 1, 1, 0]])
    scores = np.array([0.5, 0.9, 0.4, 0.3])
    kept = nms_bev(boxes, scores, 0.5)
    # Box 1 wins over box 0 (IoU 0.82); box 3 has IoU 0.5/1.5 with box 1: kept; box 2 far away.
    assert kept.tolist() == [1, 2, 3]
    assert nms_bev(np.zeros((0, 7)), np.zeros(0), 0.5).size == 0


finite = st.floats(-3, 3, allow_nan=False)
size = st.floats(0.2, 3, allow_nan=False)
ang = st.floats(-math.pi, math.pi, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(finite, finite, size, size, ang, finite, finite, size, size, ang)
def test_bev_properties(x1, y1, l1, w1, t1, x2, y2, l2, w2, t2) -> None:  # type: ignore[no-untyped-def]
    a = box(x1, y1, 0, l1, w1, 1, t1)
    b = box(x2, y2, 0, l2, w2, 1, t2)
    ca, cb = bev_corners(a), bev_corners(b)
    inter = bev_intersection_area(ca, cb)[0]
    assert np.isclose(inter, bev_intersection_area(cb, ca)[0], atol=1e-7)
    assert -1e-9 <= inter <= min(l1 * w1, l2 * w2) + 1e-7
    hull = bev_hull_area(ca, cb)[0]
    assert hull + 1e-7 >= max(l1 * w1, l2 * w2)
    assert hull + 1e-7 >= l1 * w1 + l2 * w2 - inter
    # Monte-Carlo check of the intersection area.
    rng = np.random.default_rng(0)
    lo = np.minimum(ca[0].min(0), cb[0].min(0))
    hi = np.maximum(ca[0].max(0), cb[0].max(0))
    pts = rng.uniform(lo, hi, size=(20000, 2))

    def inside(p: np.ndarray, c: np.ndarray) -> np.ndarray:
        e = np.roll(c, -1, 0) - c
        r = p[:, None, :] - c[None]
        return np.all(e[None, :, 0] * r[..., 1] - e[None, :, 1] * r[..., 0] >= 0, axis=1)

    frac = np.mean(inside(pts, ca[0]) & inside(pts, cb[0]))
    box_area = float(np.prod(hi - lo))
    assert abs(frac * box_area - inter) < 0.05 * box_area + 1e-6
    g = giou3d_matrix(a, b)[0, 0]
    assert -1 - 1e-9 <= g <= iou3d_matrix(a, b)[0, 0] + 1e-9
