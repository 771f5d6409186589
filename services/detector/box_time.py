"""When each detected box was seen: per-box time offsets from the points' time offsets (pure numpy).

A spinning LiDAR sees a person at the moment its beams sweep past: up to one rotation period (100 ms at 10 Hz,
200 ms at 5 Hz) after the frame's ``stamp_ns``. Two sensors facing each other therefore pose one walker at
different times, and a tracker that puts every box at the frame stamp sees them disagree by ``speed x delay``
(about 0.25 m at 5 Hz). The time of a box is the mean time of the points at its azimuth: the points of the frame are
binned by azimuth around the sensor, each bin holds the mean time offset of its points, and a box takes the bin of its
centre (seen from the sensor). This works for any detector backend, since it needs only the box centres.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from shared.geometry import Pose

#: Azimuth bins per rotation (0.5 degree each).
N_AZIMUTH_BINS = 720


def box_time_offsets_ns(
    points_xyz: npt.ArrayLike,
    time_offset_ns: npt.ArrayLike,
    boxes_site: npt.ArrayLike,
    pose: Pose,
    n_bins: int = N_AZIMUTH_BINS,
) -> npt.NDArray[np.uint32]:
    """Time offset (after the frame stamp) at which each box was seen, ns.

    Args:
        points_xyz: (N, >=2) points in the sensor frame (x forward, y left), metres.
        time_offset_ns: (N,) point time minus the frame stamp, ns.
        boxes_site: (M, >=3) boxes, centre (x, y, z) first, in the site frame.
        pose: the sensor's pose in the site frame (sensor -> site).
        n_bins: azimuth bins per rotation.

    Returns:
        (M,) uint32 offsets; all zeros when the frame has no points.

    Raises:
        ValueError: for arrays of the wrong shape (points and times of different lengths) or ``n_bins`` < 1.
    """
    pts = np.asarray(points_xyz, dtype=np.float64)
    t = np.asarray(time_offset_ns, dtype=np.float64).reshape(-1)
    boxes = np.asarray(boxes_site, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 3:
        raise ValueError(f"boxes must be (M, >=3), got {boxes.shape}")
    if pts.ndim != 2 or pts.shape[1] < 2 or pts.shape[0] != t.shape[0]:
        raise ValueError(f"points ({pts.shape}) and time offsets ({t.shape}) disagree")
    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    m = boxes.shape[0]
    if m == 0 or pts.shape[0] == 0:
        return np.zeros(m, dtype=np.uint32)
    width = 2.0 * np.pi / n_bins
    az = np.arctan2(pts[:, 1], pts[:, 0])
    bins = np.minimum(((az + np.pi) / width).astype(np.int64), n_bins - 1)
    count = np.bincount(bins, minlength=n_bins).astype(np.float64)
    total = np.bincount(bins, weights=t, minlength=n_bins)
    filled = np.flatnonzero(count > 0)
    # Box centres into the sensor frame (site = R @ sensor + t  =>  sensor = R^T (site - t)).
    local = (boxes[:, :3] - pose.translation_m) @ pose.rotation
    baz = np.arctan2(local[:, 1], local[:, 0])
    bb = np.minimum(((baz + np.pi) / width).astype(np.int64), n_bins - 1)
    # A box in an empty bin takes the nearest filled bin around the circle.
    empty = count[bb] == 0
    if empty.any():
        gap = np.abs(bb[empty, None] - filled[None, :])
        bb[empty] = filled[np.argmin(np.minimum(gap, n_bins - gap), axis=1)]
    mean = total[bb] / count[bb]
    return np.clip(np.rint(mean), 0, np.iinfo(np.uint32).max).astype(np.uint32)
