"""KITTI tracking files: calibration, detections, labels and results, and the box conversions.

Camera boxes follow KITTI: ``(h, w, l, x, y, z, ry)`` with ``(x, y, z)`` the **bottom centre** in the rectified
camera-0 frame (x right, y down, z forward) and ``ry`` the yaw about the camera y axis. Our boxes are
``(x, y, z, l, w, h, yaw)`` (centre, z up) in the LiDAR frame (x forward, y left, z up), which is the site frame of
a KITTI sequence; the conversion uses the sequence calibration (``R0_rect`` and ``Tr_velo_to_cam``).

PointRCNN's raw confidences (about -0.85 .. 8.5, logits) are mapped to probabilities in exactly one place:
:func:`pointrcnn_score_to_probability` (a logistic sigmoid).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def pointrcnn_score_to_probability(raw: npt.ArrayLike) -> FloatArray:
    """Map raw PointRCNN confidences (logits) to probabilities in (0, 1) with the logistic sigmoid."""
    r = np.asarray(raw, dtype=np.float64)
    return 1.0 / (1.0 + np.exp(-np.clip(r, -50.0, 50.0)))


@dataclass(frozen=True)
class Calibration:
    """Projection and LiDAR-to-camera transforms of one sequence."""

    p2: FloatArray  # (3, 4) rectified camera-0 -> image_02 pixels
    r0_rect: FloatArray  # (3, 3)
    tr_velo_to_cam: FloatArray  # (3, 4)

    @property
    def velo_to_rect(self) -> FloatArray:
        """(4, 4) transform from LiDAR to rectified camera-0 coordinates."""
        t = np.eye(4)
        t[:3, :4] = self.tr_velo_to_cam
        r = np.eye(4)
        r[:3, :3] = self.r0_rect
        return r @ t

    @property
    def rect_to_velo(self) -> FloatArray:
        """(4, 4) inverse of :attr:`velo_to_rect`."""
        return np.asarray(np.linalg.inv(self.velo_to_rect), dtype=np.float64)

    def lidar_to_rect(self, xyz: npt.ArrayLike) -> FloatArray:
        """``(N, 3)`` LiDAR points to the rectified camera-0 frame."""
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        m = self.velo_to_rect
        return np.asarray(p @ m[:3, :3].T + m[:3, 3], dtype=np.float64)

    def project_rect(self, xyz_rect: npt.ArrayLike) -> FloatArray:
        """``(N, 3)`` rectified camera points to ``(N, 2)`` image_02 pixels (undefined behind the camera)."""
        p = np.asarray(xyz_rect, dtype=np.float64).reshape(-1, 3)
        uvw = p @ self.p2[:, :3].T + self.p2[:, 3]
        return np.asarray(uvw[:, :2] / np.where(np.abs(uvw[:, 2:3]) < 1e-9, 1e-9, uvw[:, 2:3]), dtype=np.float64)


def read_calibration(path: Path) -> Calibration:
    """Read a KITTI calibration file (``P2``, ``R0_rect`` / ``R_rect``, ``Tr_velo_to_cam`` / ``Tr_velo_cam``)."""
    values: dict[str, FloatArray] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            parts = line.split()
            if not parts:
                continue
            key, rest = parts[0], parts[1:]
        else:
            key, _, tail = line.partition(":")
            rest = tail.split()
        try:
            values[key.strip()] = np.array([float(v) for v in rest], dtype=np.float64)
        except ValueError:
            continue
    try:
        p2 = values["P2"].reshape(3, 4)
        r0 = values.get("R0_rect", values.get("R_rect"))
        tr = values.get("Tr_velo_to_cam", values.get("Tr_velo_cam"))
        if r0 is None or tr is None:
            raise KeyError("R0_rect / Tr_velo_to_cam")
        return Calibration(p2=p2, r0_rect=r0.reshape(3, 3), tr_velo_to_cam=tr.reshape(3, 4))
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: malformed calibration ({exc})") from exc


def camera_to_boxes(cam: FloatArray, calib: Calibration) -> FloatArray:
    """(N, 7) camera boxes ``(h, w, l, x, y, z, ry)`` -> (N, 7) LiDAR boxes ``(x, y, z, l, w, h, yaw)``."""
    cam = np.asarray(cam, dtype=np.float64).reshape(-1, 7)
    h, w, ln = cam[:, 0], cam[:, 1], cam[:, 2]
    centre = cam[:, 3:6].copy()
    centre[:, 1] -= 0.5 * h  # bottom centre -> box centre (camera y points down)
    ry = cam[:, 6]
    head = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=1)  # length axis in camera coords
    t = calib.rect_to_velo
    c_v = centre @ t[:3, :3].T + t[:3, 3]
    d_v = head @ t[:3, :3].T
    yaw = np.arctan2(d_v[:, 1], d_v[:, 0])
    return np.stack([c_v[:, 0], c_v[:, 1], c_v[:, 2], ln, w, h, yaw], axis=1)


def boxes_to_camera(boxes: FloatArray, calib: Calibration) -> FloatArray:
    """Inverse of :func:`camera_to_boxes`: LiDAR boxes -> camera boxes ``(h, w, l, x, y, z, ry)``."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    t = calib.velo_to_rect
    c = b[:, :3] @ t[:3, :3].T + t[:3, 3]
    d = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(b.shape[0])], axis=1) @ t[:3, :3].T
    ry = np.arctan2(-d[:, 2], d[:, 0])
    h = b[:, 5]
    c[:, 1] += 0.5 * h
    return np.stack([h, b[:, 4], b[:, 3], c[:, 0], c[:, 1], c[:, 2], ry], axis=1)


def camera_boxes_to_zup(cam: FloatArray) -> FloatArray:
    """Camera boxes -> our box convention in an axis-permuted camera frame (x = z_c, y = -x_c, z = -y_c).

    Exact (no calibration needed); used to compute 3D IoU between camera-frame boxes.
    """
    cam = np.asarray(cam, dtype=np.float64).reshape(-1, 7)
    h = cam[:, 0]
    return np.stack(
        [cam[:, 5], -cam[:, 3], -(cam[:, 4] - 0.5 * h), cam[:, 2], cam[:, 1], h, -cam[:, 6] - 0.5 * np.pi], axis=1
    )


def project_boxes_2d(
    cam: FloatArray, calib: Calibration, image_wh: tuple[int, int]
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Project camera boxes with P2: min/max of the 8 projected corners, clipped to the image.

    Returns:
        ``(boxes_2d (N, 4) x1, y1, x2, y2, valid (N,))``; a box is invalid when any corner is behind the camera
        (z <= 0.1 m) or the clipped box is empty (outside the field of view).
    """
    cam = np.asarray(cam, dtype=np.float64).reshape(-1, 7)
    n = cam.shape[0]
    if n == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=bool)
    h, w, ln, ry = cam[:, 0], cam[:, 1], cam[:, 2], cam[:, 6]
    xs = np.array([0.5, 0.5, -0.5, -0.5, 0.5, 0.5, -0.5, -0.5])
    ys = np.array([0.0, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0, -1.0])
    zs = np.array([0.5, -0.5, -0.5, 0.5, 0.5, -0.5, -0.5, 0.5])
    lx = ln[:, None] * xs[None]
    ly = h[:, None] * ys[None]
    lz = w[:, None] * zs[None]
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    x = c * lx + s * lz + cam[:, 3:4]
    y = ly + cam[:, 4:5]
    z = -s * lx + c * lz + cam[:, 5:6]
    pts = np.stack([x, y, z, np.ones_like(x)], axis=2)  # (N, 8, 4)
    uvw = pts @ calib.p2.T
    front = np.all(uvw[:, :, 2] > 0.1, axis=1)
    wz = np.where(uvw[:, :, 2] > 1e-6, uvw[:, :, 2], 1e-6)
    u, v = uvw[:, :, 0] / wz, uvw[:, :, 1] / wz
    width, height = image_wh
    x1 = np.clip(u.min(axis=1), 0, width - 1)
    x2 = np.clip(u.max(axis=1), 0, width - 1)
    y1 = np.clip(v.min(axis=1), 0, height - 1)
    y2 = np.clip(v.max(axis=1), 0, height - 1)
    valid = front & (x2 > x1) & (y2 > y1)
    return np.stack([x1, y1, x2, y2], axis=1), valid


@dataclass
class Detections:
    """PointRCNN detections of one sequence (camera frame, raw scores)."""

    frame: IntArray  # (N,)
    cam: FloatArray  # (N, 7) h, w, l, x, y, z, ry
    raw_score: FloatArray  # (N,)


def read_detections(path: Path) -> Detections:
    """Read a comma-separated detection file (frame, type, x1, y1, x2, y2, score, h, w, l, x, y, z, rot_y, alpha)."""
    rows: list[list[float]] = []
    for i, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) < 14:
            raise ValueError(f"{path}:{i + 1}: expected 15 comma-separated columns, got {len(parts)}")
        try:
            rows.append([float(p) for p in parts[:15]] if len(parts) >= 15 else [float(p) for p in parts] + [0.0])
        except ValueError as exc:
            raise ValueError(f"{path}:{i + 1}: {exc}") from exc
    a = np.array(rows, dtype=np.float64).reshape(-1, 15)
    return Detections(frame=a[:, 0].astype(np.int64), cam=a[:, 7:14].copy(), raw_score=a[:, 6].copy())


@dataclass
class Labels:
    """KITTI tracking labels of one sequence."""

    frame: IntArray
    track_id: IntArray
    obj_type: list[str]
    truncated: FloatArray
    occluded: IntArray
    box2d: FloatArray  # (N, 4)
    cam: FloatArray  # (N, 7) h, w, l, x, y, z, ry
    score: FloatArray  # (N,) results files carry an 18th column; labels get 0


def read_labels(path: Path) -> Labels:
    """Read a space-separated KITTI tracking label (or result) file."""
    return parse_label_lines(path.read_text().splitlines(), str(path))


def parse_label_lines(lines: list[str], where: str) -> Labels:
    """Parse KITTI tracking label (or result) lines; ``where`` names the source in error messages."""
    frame, tid, typ, trunc, occ, b2, cam, score = [], [], [], [], [], [], [], []
    for i, line in enumerate(lines):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 17:
            raise ValueError(f"{where}:{i + 1}: expected 17 or 18 columns, got {len(parts)}")
        try:
            frame.append(int(float(parts[0])))
            tid.append(int(float(parts[1])))
            typ.append(parts[2])
            trunc.append(float(parts[3]))
            occ.append(int(float(parts[4])))
            b2.append([float(v) for v in parts[6:10]])
            cam.append([float(v) for v in parts[10:17]])
            score.append(float(parts[17]) if len(parts) > 17 else 0.0)
        except ValueError as exc:
            raise ValueError(f"{where}:{i + 1}: {exc}") from exc
    return Labels(
        frame=np.array(frame, dtype=np.int64),
        track_id=np.array(tid, dtype=np.int64),
        obj_type=typ,
        truncated=np.array(trunc, dtype=np.float64),
        occluded=np.array(occ, dtype=np.int64),
        box2d=np.array(b2, dtype=np.float64).reshape(-1, 4),
        cam=np.array(cam, dtype=np.float64).reshape(-1, 7),
        score=np.array(score, dtype=np.float64),
    )


def halve_rate(frame: IntArray) -> tuple[npt.NDArray[np.bool_], IntArray]:
    """The 5 Hz protocol: keep even frames and renumber f -> f // 2. Returns ``(keep mask, new frame numbers)``."""
    keep = frame % 2 == 0
    return keep, frame // 2


def read_sequence_lengths(path: Path) -> dict[str, int]:
    """``sequences.tsv`` (columns ``seq``, ``n_frames``, ...) -> frame count per sequence."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    header = lines[0].split("\t")
    try:
        i_seq, i_n = header.index("seq"), header.index("n_frames")
    except ValueError as exc:
        raise ValueError(f"{path}: needs 'seq' and 'n_frames' columns") from exc
    out: dict[str, int] = {}
    for ln in lines[1:]:
        cols = ln.split("\t")
        out[cols[i_seq]] = int(cols[i_n])
    return out


def format_result_line(
    frame: int, track_id: int, box2d: FloatArray, cam: FloatArray, score: float, obj_type: str = "Pedestrian"
) -> str:
    """One KITTI result line: the 17 label columns plus the score (alpha written as -10)."""
    x1, y1, x2, y2 = (float(v) for v in box2d)
    h, w, ln, x, y, z, ry = (float(v) for v in cam)
    return (
        f"{frame} {track_id} {obj_type} 0 0 -10 {x1:.4f} {y1:.4f} {x2:.4f} {y2:.4f} "
        f"{h:.4f} {w:.4f} {ln:.4f} {x:.4f} {y:.4f} {z:.4f} {ry:.4f} {score:.6f}"
    )
