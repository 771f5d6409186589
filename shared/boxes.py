"""Vectorised geometry of gravity-aligned 3D boxes.

Box convention (the Contracts): ``(x, y, z, l, w, h, yaw)`` in metres and radians, ``z`` is the box
centre, ``l`` runs along the heading, ``yaw`` is about +z counter-clockwise from +x. Arrays of boxes have
shape (N, 7).

Everything here is numpy only and vectorised over boxes and box pairs:

* :func:`bev_corners` / :func:`corners_3d`: corner coordinates.
* :func:`bev_intersection_area`: the area of the intersection of two rotated rectangles, element-wise
  over pairs, by collecting the candidate vertices of the convex intersection polygon (corners of one box
  inside the other and edge-edge crossings), ordering them by angle about their mean and applying the
  shoelace formula.
* :func:`bev_hull_area`: the area of the convex hull of two rectangles (angular order, reflex vertices dropped).
* :func:`iou3d`, :func:`giou3d`, :func:`bev_iou` and their pairwise ``*_matrix`` forms.
* :func:`nms_bev`: greedy non-maximum suppression on BEV IoU.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_EPS = 1e-9

# Unit rectangle corners in counter-clockwise order (length along local x, width along local y).
_UNIT_CORNERS = np.array([[0.5, -0.5], [0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5]], dtype=np.float64)


# Circular neighbour slots of 8 hull candidates: for slot i, the other slots in forward / backward order.
_NEXT8 = (np.arange(8)[:, None] + np.arange(1, 8)[None, :]) % 8
_PREV8 = (np.arange(8)[:, None] - np.arange(1, 8)[None, :]) % 8
_SLOT8 = np.arange(8)[None, :]
_SLOT16 = np.arange(16)[None, :]
# Corner i's successor along the quadrilateral (``np.roll(corners, -1, axis=1)`` as an index).
_NEXT4 = np.array([1, 2, 3, 0])
_NEXT24 = np.roll(np.arange(24), -1)
# Pairs (i, j) with j < i among 8 hull candidates.
_LOWER8 = np.tril(np.ones((8, 8), dtype=bool), -1)[None]


def _as_boxes(boxes: npt.ArrayLike, name: str = "boxes") -> FloatArray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 7:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"{name} must have shape (N, 7), got {arr.shape}")
    return arr


def bev_corners(boxes: npt.ArrayLike) -> FloatArray:
    """Bird's-eye-view corners of boxes, counter-clockwise.

    Args:
        boxes: (N, 7) boxes ``(x, y, z, l, w, h, yaw)``.

    Returns:
        (N, 4, 2) corner coordinates ``(x, y)`` in metres.
    """
    b = _as_boxes(boxes)
    local = _UNIT_CORNERS[None, :, :] * np.stack([b[:, 3], b[:, 4]], axis=1)[:, None, :]
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    x = c * local[:, :, 0] - s * local[:, :, 1] + b[:, 0:1]
    y = s * local[:, :, 0] + c * local[:, :, 1] + b[:, 1:2]
    return np.stack([x, y], axis=2)


def corners_3d(boxes: npt.ArrayLike) -> FloatArray:
    """All eight corners of boxes.

    Args:
        boxes: (N, 7) boxes ``(x, y, z, l, w, h, yaw)``.

    Returns:
        (N, 8, 3) corners: indices 0-3 the bottom face (counter-clockwise seen from above), 4-7 the top face
        in the same order.
    """
    b = _as_boxes(boxes)
    bev = bev_corners(b)
    z_bottom = (b[:, 2] - 0.5 * b[:, 5])[:, None, None] * np.ones((1, 4, 1))
    z_top = (b[:, 2] + 0.5 * b[:, 5])[:, None, None] * np.ones((1, 4, 1))
    bottom = np.concatenate([bev, z_bottom], axis=2)
    top = np.concatenate([bev, z_top], axis=2)
    return np.concatenate([bottom, top], axis=1)


def _cross2(a: FloatArray, b: FloatArray) -> FloatArray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _points_in_convex(points: FloatArray, poly: FloatArray) -> npt.NDArray[np.bool_]:
    """(K, P, 2) points inside (or on) the (K, 4, 2) counter-clockwise convex quads: (K, P) booleans."""
    edges = poly[:, _NEXT4] - poly  # (K, 4, 2)
    rel = points[:, :, None, :] - poly[:, None, :, :]  # (K, P, 4, 2)
    cr = _cross2(edges[:, None, :, :], rel)  # (K, P, 4)
    scale = np.maximum(np.abs(edges).max(axis=(1, 2)), 1.0)[:, None, None]
    return np.all(cr >= -1e-9 * scale * scale, axis=2)


def bev_intersection_area(corners_a: npt.ArrayLike, corners_b: npt.ArrayLike) -> FloatArray:
    """Intersection area of pairs of convex quadrilaterals, element-wise.

    Args:
        corners_a: (K, 4, 2) counter-clockwise corners (e.g. from :func:`bev_corners`).
        corners_b: (K, 4, 2) counter-clockwise corners.

    Returns:
        (K,) intersection areas in square metres.
    """
    pa = np.asarray(corners_a, dtype=np.float64)
    pb = np.asarray(corners_b, dtype=np.float64)
    if pa.shape != pb.shape or pa.ndim != 3 or pa.shape[1:] != (4, 2):
        raise ValueError(f"corner arrays must both have shape (K, 4, 2), got {pa.shape} and {pb.shape}")
    k = pa.shape[0]
    if k == 0:
        return np.zeros(0, dtype=np.float64)
    # Corners of a in b and of b in a in one call (each row is tested on its own, as in two calls).
    inside = _points_in_convex(np.concatenate([pa, pb]), np.concatenate([pb, pa]))  # (2K, 4)
    a_in_b, b_in_a = inside[:k], inside[k:]

    # Edge-edge crossings: edge i of a against edge j of b.
    a0 = pa[:, :, None, :]
    a1 = pa[:, _NEXT4, None, :]
    b0 = pb[:, None, :, :]
    b1 = pb[:, None, _NEXT4, :]
    da = a1 - a0  # (K, 4, 1, 2)
    db = b1 - b0  # (K, 1, 4, 2)
    denom = _cross2(da, db)  # (K, 4, 4)
    diff = b0 - a0  # (K, 4, 4, 2)
    ok_denom = np.abs(denom) > _EPS
    safe = np.where(ok_denom, denom, 1.0)
    t = _cross2(diff, db) / safe
    u = _cross2(diff, da) / safe
    tol = 1e-9
    crossing = ok_denom & (t >= -tol) & (t <= 1 + tol) & (u >= -tol) & (u <= 1 + tol)
    pts_x = a0 + t[..., None] * da  # (K, 4, 4, 2)

    cand = np.concatenate([pa, pb, pts_x.reshape(k, 16, 2)], axis=1)  # (K, 24, 2)
    mask = np.concatenate([a_in_b, b_in_a, crossing.reshape(k, 16)], axis=1)  # (K, 24)
    count = mask.sum(axis=1)
    w = mask.astype(np.float64)
    centre = (cand * w[:, :, None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = cand - centre[:, None, :]
    ang = np.arctan2(rel[:, :, 1], rel[:, :, 0])
    ang = np.where(mask, ang, np.inf)
    order = np.argsort(ang, axis=1)
    rows = np.arange(k)[:, None]
    srt = rel[rows, order]
    smask = mask[rows, order]
    # Invalid slots (sorted last) repeat the first valid vertex, so they add zero-area edges.
    srt = np.where(smask[:, :, None], srt, srt[:, :1, :])
    area = 0.5 * _cross2(srt, srt[:, _NEXT24]).sum(axis=1)
    return np.where(count >= 3, np.abs(area), 0.0)


def bev_hull_area(corners_a: npt.ArrayLike, corners_b: npt.ArrayLike) -> FloatArray:
    """Area of the convex hull of each pair of quadrilaterals (the GIoU enclosing area), element-wise.

    Args:
        corners_a: (K, 4, 2) corners.
        corners_b: (K, 4, 2) corners.

    Returns:
        (K,) hull areas in square metres.
    """
    pa = np.asarray(corners_a, dtype=np.float64)
    pb = np.asarray(corners_b, dtype=np.float64)
    if pa.shape != pb.shape or pa.ndim != 3 or pa.shape[1:] != (4, 2):
        raise ValueError(f"corner arrays must both have shape (K, 4, 2), got {pa.shape} and {pb.shape}")
    k = pa.shape[0]
    if k == 0:
        return np.zeros(0, dtype=np.float64)
    pts = np.concatenate([pa, pb], axis=1)  # (K, 8, 2)
    pts = pts - pts.mean(axis=1, keepdims=True)  # the mean lies inside the hull
    rows = np.arange(k)[:, None]
    scale2 = np.maximum((pts * pts).sum(axis=2).max(axis=1), 1e-12)[:, None]
    # Repeated positions (identical boxes) keep only their first index.
    d2 = ((pts[:, :, None, :] - pts[:, None, :, :]) ** 2).sum(axis=3)
    dup = np.any((d2 <= 1e-18 * scale2[:, :, None]) & _LOWER8, axis=2)
    # Order by angle about the mean: a star-shaped polygon. A vertex that does not turn left between its live
    # neighbours lies in the triangle (mean, prev, next), so it is not on the hull: drop all such vertices at
    # once and repeat until none is left (at most 8 passes); what remains is the hull in order.
    order = np.argsort(np.arctan2(pts[:, :, 1], pts[:, :, 0]), axis=1)
    p = np.take_along_axis(pts, order[:, :, None], axis=1)
    alive = ~np.take_along_axis(dup, order, axis=1)
    tol = 1e-12 * scale2
    # Successor and predecessor slots of every slot in one gather: the first live slot forward, then backward.
    around = np.concatenate([_NEXT8, _PREV8])  # (16, 7)
    changed = True
    for _ in range(8):
        near = around[_SLOT16, np.argmax(alive[:, around], axis=2)]  # (K, 16)
        nxt = near[:, :8]
        both = p[rows, near]
        pn, pp = both[:, :8], both[:, 8:]
        turn = (p[..., 0] - pp[..., 0]) * (pn[..., 1] - p[..., 1]) - (p[..., 1] - pp[..., 1]) * (pn[..., 0] - p[..., 0])
        reflex = alive & (turn <= tol) & (alive.sum(axis=1, keepdims=True) > 3)
        if not reflex.any():
            changed = False  # the successors just found are those of the hull
            break
        alive &= ~reflex
    if changed:
        nxt = _NEXT8[_SLOT8, np.argmax(alive[:, _NEXT8], axis=2)]
        pn = p[rows, nxt]
    cr = p[..., 0] * pn[..., 1] - p[..., 1] * pn[..., 0]
    return 0.5 * np.abs(np.where(alive, cr, 0.0).sum(axis=1))


def _z_overlap(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Height overlap and enclosing height of element-wise box pairs."""
    a_lo, a_hi = a[:, 2] - 0.5 * a[:, 5], a[:, 2] + 0.5 * a[:, 5]
    b_lo, b_hi = b[:, 2] - 0.5 * b[:, 5], b[:, 2] + 0.5 * b[:, 5]
    overlap = np.maximum(0.0, np.minimum(a_hi, b_hi) - np.maximum(a_lo, b_lo))
    enclosing = np.maximum(a_hi, b_hi) - np.minimum(a_lo, b_lo)
    return overlap, enclosing


def bev_iou(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """BEV IoU of element-wise box pairs: (K, 7) and (K, 7) -> (K,)."""
    ba, bb = _as_boxes(a, "a"), _as_boxes(b, "b")
    if ba.shape != bb.shape:
        raise ValueError(f"a and b must have the same shape, got {ba.shape} and {bb.shape}")
    inter = bev_intersection_area(bev_corners(ba), bev_corners(bb))
    union = ba[:, 3] * ba[:, 4] + bb[:, 3] * bb[:, 4] - inter
    return np.where(union > _EPS, inter / np.maximum(union, _EPS), 0.0)


def iou3d(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """3D IoU of element-wise box pairs: (K, 7) and (K, 7) -> (K,) in [0, 1]."""
    ba, bb = _as_boxes(a, "a"), _as_boxes(b, "b")
    if ba.shape != bb.shape:
        raise ValueError(f"a and b must have the same shape, got {ba.shape} and {bb.shape}")
    inter_bev = bev_intersection_area(bev_corners(ba), bev_corners(bb))
    overlap_h, _ = _z_overlap(ba, bb)
    inter = inter_bev * overlap_h
    union = ba[:, 3] * ba[:, 4] * ba[:, 5] + bb[:, 3] * bb[:, 4] * bb[:, 5] - inter
    return np.where(union > _EPS, inter / np.maximum(union, _EPS), 0.0)


def giou3d(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """3D generalised IoU of element-wise box pairs: (K, 7) and (K, 7) -> (K,) in [-1, 1].

    ``GIoU = IoU - (C - U) / C`` with ``U`` the union volume and ``C`` the enclosing volume: the BEV
    convex hull area of both boxes times the enclosing height.
    """
    ba, bb = _as_boxes(a, "a"), _as_boxes(b, "b")
    if ba.shape != bb.shape:
        raise ValueError(f"a and b must have the same shape, got {ba.shape} and {bb.shape}")
    ca, cb = bev_corners(ba), bev_corners(bb)
    inter_bev = bev_intersection_area(ca, cb)
    overlap_h, enclosing_h = _z_overlap(ba, bb)
    inter = inter_bev * overlap_h
    union = ba[:, 3] * ba[:, 4] * ba[:, 5] + bb[:, 3] * bb[:, 4] * bb[:, 5] - inter
    hull = bev_hull_area(ca, cb) * enclosing_h
    iou = np.where(union > _EPS, inter / np.maximum(union, _EPS), 0.0)
    return np.where(hull > _EPS, iou - (hull - union) / np.maximum(hull, _EPS), iou)


def _pairs(a: npt.ArrayLike, b: npt.ArrayLike) -> tuple[FloatArray, FloatArray, int, int]:
    ba, bb = _as_boxes(a, "a"), _as_boxes(b, "b")
    n, m = ba.shape[0], bb.shape[0]
    ia = np.repeat(np.arange(n), m)
    ib = np.tile(np.arange(m), n)
    return ba[ia], bb[ib], n, m


def iou3d_matrix(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Pairwise 3D IoU: (N, 7) and (M, 7) -> (N, M)."""
    pa, pb, n, m = _pairs(a, b)
    return iou3d(pa, pb).reshape(n, m)


def giou3d_matrix(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Pairwise 3D GIoU: (N, 7) and (M, 7) -> (N, M)."""
    pa, pb, n, m = _pairs(a, b)
    return giou3d(pa, pb).reshape(n, m)


def bev_iou_matrix(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Pairwise BEV IoU: (N, 7) and (M, 7) -> (N, M)."""
    pa, pb, n, m = _pairs(a, b)
    return bev_iou(pa, pb).reshape(n, m)


def nms_bev(boxes: npt.ArrayLike, scores: npt.ArrayLike, iou_threshold: float) -> IntArray:
    """Greedy non-maximum suppression on BEV IoU.

    Args:
        boxes: (N, 7) boxes.
        scores: (N,) scores; higher wins.
        iou_threshold: a box is suppressed when its BEV IoU with a kept, higher-scoring box exceeds this
            (0..1).

    Returns:
        Indices of the kept boxes, by descending score.
    """
    b = _as_boxes(boxes)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if s.shape[0] != b.shape[0]:
        raise ValueError(f"scores must have shape ({b.shape[0]},), got {s.shape}")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must be in [0, 1], got {iou_threshold}")
    n = b.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-s, kind="stable")
    # Only pairs whose bounding circles touch can overlap: the BEV IoU is computed for those pairs only.
    radius = 0.5 * np.hypot(b[:, 3], b[:, 4])
    ii, jj = _near_pairs(b, radius)
    if ii.size == 0:
        return order
    # bev_iou(b[ii], b[jj]) with the corners made once per box (the same values: corners are per box).
    corners = bev_corners(b)
    inter = bev_intersection_area(corners[ii], corners[jj])
    union = b[ii, 3] * b[ii, 4] + b[jj, 3] * b[jj, 4] - inter
    vals = np.where(union > _EPS, inter / np.maximum(union, _EPS), 0.0)
    over = vals > iou_threshold
    if not over.any():
        return order
    # Greedy suppression over the few boxes with an overlapping neighbour; the rest are all kept. A kept box is
    # never the neighbour of another kept box (it would have been suppressed), so the final mask is the greedy one.
    src = np.concatenate([ii[over], jj[over]])
    dst = np.concatenate([jj[over], ii[over]])
    by_src = np.argsort(src, kind="stable")
    src, dst = src[by_src], dst[by_src]
    start = np.searchsorted(src, np.arange(n + 1))
    involved = start[1:] > start[:-1]
    suppressed = np.zeros(n, dtype=bool)
    for idx in order[involved[order]].tolist():
        if not suppressed[idx]:
            suppressed[dst[start[idx] : start[idx + 1]]] = True
    return order[~suppressed[order]]


def _near_pairs(b: FloatArray, radius: FloatArray) -> tuple[IntArray, IntArray]:
    """Index pairs ``i < j`` of boxes whose centres lie within the sum of their radii (``hypot(dx, dy) <= r_i + r_j``
    evaluated as written, for every pair): a sweep along x finds the candidates, the exact test decides."""
    n = b.shape[0]
    cols = np.stack([b[:, 0], b[:, 1], radius], axis=1)
    if not np.isfinite(cols).all():  # non-finite centres or sizes: the plain all-pairs test
        dxy = b[:, None, :2] - b[None, :, :2]
        near = np.hypot(dxy[..., 0], dxy[..., 1]) <= radius[:, None] + radius[None, :]
        ii, jj = np.nonzero(np.triu(near, 1))
        return ii.astype(np.int64), jj.astype(np.int64)
    by_x = np.argsort(b[:, 0], kind="stable")
    xs = b[by_x, 0]
    # |dx| <= hypot(dx, dy), so a pair with x gap beyond r_i + r_max (a margin over its rounding) is not near.
    reach = (radius[by_x] + radius.max()) * (1.0 + 1e-9) + 1e-9
    stop = np.searchsorted(xs, xs + reach, side="right")
    first = np.arange(1, n + 1)
    cnt = np.maximum(stop - first, 0)
    total = int(cnt.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    a = np.repeat(np.arange(n), cnt)
    offset = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    pa, pb = by_x[a], by_x[a + 1 + offset]
    ii, jj = np.minimum(pa, pb), np.maximum(pa, pb)
    dx = b[ii, 0] - b[jj, 0]
    dy = b[ii, 1] - b[jj, 1]
    near = np.hypot(dx, dy) <= radius[ii] + radius[jj]
    ii, jj = ii[near], jj[near]
    # The row-major order of the all-pairs test (the order of the pairs changes no result; kept for clarity).
    rm = np.lexsort((jj, ii))
    return ii[rm].astype(np.int64), jj[rm].astype(np.int64)
