"""Reading a KITTI tracking sequence with LiDAR frames.

Layout: ``velodyne/NNNNNN.bin``, ``label_SSSS.txt``, ``calib_SSSS.txt``.

Boxes are converted from the label's rectified camera frame (bottom centre, ``rot_y`` about camera y) to the LiDAR
frame of the project's box convention: ``(x, y, z, l, w, h, yaw)``, z the box centre, yaw about +z.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.geometry import wrap_angle_rad
from shared.kitti.io import Calibration, camera_to_boxes, read_calibration

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class KittiObject:
    """One labelled object in one frame (LiDAR-frame box)."""

    frame: int
    track_id: int
    kind: str
    truncated: float
    occluded: int
    box: tuple[float, float, float, float, float, float, float]


def camera_box_to_lidar(hwl_xyz_ry: npt.ArrayLike, calib: Calibration) -> F64:
    """``(N, 7)`` KITTI camera boxes ``h, w, l, x, y, z, rot_y`` (bottom centre) to LiDAR boxes ``(N, 7)``,
    yaw wrapped to (-pi, pi]."""
    boxes = camera_to_boxes(np.asarray(hwl_xyz_ry, dtype=np.float64).reshape(-1, 7), calib)
    boxes[:, 6] = wrap_angle_rad(boxes[:, 6])
    return boxes


def read_labels(path: Path, calib: Calibration) -> list[KittiObject]:
    """Parse a KITTI tracking label file (17 columns); DontCare rows are skipped."""
    out: list[KittiObject] = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        cols = line.split()
        if not cols:
            continue
        if len(cols) < 17:
            raise ValueError(f"{path}:{lineno}: expected 17 columns, got {len(cols)}")
        kind = cols[2]
        if kind == "DontCare":
            continue
        box = camera_box_to_lidar([float(v) for v in cols[10:17]], calib)[0]
        out.append(
            KittiObject(
                frame=int(cols[0]),
                track_id=int(cols[1]),
                kind=kind,
                truncated=float(cols[3]),
                occluded=int(cols[4]),
                box=(
                    float(box[0]),
                    float(box[1]),
                    float(box[2]),
                    float(box[3]),
                    float(box[4]),
                    float(box[5]),
                    float(box[6]),
                ),
            )
        )
    return out


def read_bin(path: Path) -> F32:
    """A KITTI ``.bin`` frame as ``(N, 4)`` float32 x, y, z, reflectance."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"{path}: size is not a multiple of 4 floats")
    return raw.reshape(-1, 4)


@dataclass(frozen=True)
class KittiSequence:
    """A KITTI sequence folder in the layout of the kit's ``kitti_seq0000``."""

    root: Path
    sequence: str
    calib: Calibration
    objects: list[KittiObject]
    frames: list[Path]

    @staticmethod
    def open(root: Path) -> KittiSequence:
        """Open ``root`` holding ``velodyne/*.bin``, one ``label_*.txt`` and one ``calib_*.txt``."""
        labels = sorted(root.glob("label_*.txt"))
        calibs = sorted(root.glob("calib_*.txt"))
        frames = sorted((root / "velodyne").glob("*.bin"))
        if not labels or not calibs or not frames:
            raise ValueError(f"{root}: expected velodyne/*.bin, label_*.txt and calib_*.txt")
        calib = read_calibration(calibs[0])
        seq = labels[0].stem.split("_", 1)[1]
        return KittiSequence(root, seq, calib, read_labels(labels[0], calib), frames)

    def frame_index(self, path: Path) -> int:
        """The frame number of a ``.bin`` path."""
        return int(path.stem)

    def boxes(self, frame: int, kinds: tuple[str, ...]) -> F64:
        """``(M, 7)`` LiDAR boxes of the objects of the given kinds in one frame."""
        rows = [o.box for o in self.objects if o.frame == frame and o.kind in kinds]
        return np.asarray(rows, dtype=np.float64).reshape(-1, 7)


def read_kitti_detections(path: Path, calib: Calibration) -> dict[int, tuple[F64, F64]]:
    """A KITTI detection file (15 comma-separated columns) as ``frame -> (boxes (M, 7) LiDAR, raw scores (M,))``."""
    per_frame: dict[int, tuple[list[list[float]], list[float]]] = {}
    for line in path.read_text().splitlines():
        cols = line.strip().split(",")
        if len(cols) < 15:
            continue
        frame = int(cols[0])
        bx, sc = per_frame.setdefault(frame, ([], []))
        bx.append([float(v) for v in cols[7:14]])
        sc.append(float(cols[6]))
    out: dict[int, tuple[F64, F64]] = {}
    for frame, (bx, sc) in per_frame.items():
        out[frame] = (camera_box_to_lidar(bx, calib), np.asarray(sc, dtype=np.float64))
    return out
