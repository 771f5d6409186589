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

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class KittiCalib:
    """Calibration of one sequence.

    Attributes:
        p2: ``(3, 4)`` projection of the rectified left colour camera (image_02).
        r0_rect: ``(3, 3)`` rectifying rotation.
        tr_velo_to_cam: ``(3, 4)`` LiDAR to camera-0 transform.
    """

    p2: F64
    r0_rect: F64
    tr_velo_to_cam: F64

    @property
    def velo_to_rect(self) -> F64:
        """``(4, 4)`` LiDAR to rectified camera."""
        r0 = np.eye(4)
        r0[:3, :3] = self.r0_rect
        tr = np.eye(4)
        tr[:3, :] = self.tr_velo_to_cam
        out: F64 = r0 @ tr
        return out

    def lidar_to_rect(self, xyz: npt.ArrayLike) -> F64:
        """``(N, 3)`` LiDAR points to the rectified camera frame."""
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        m = self.velo_to_rect
        out: F64 = p @ m[:3, :3].T + m[:3, 3]
        return out

    def rect_to_lidar(self, xyz: npt.ArrayLike) -> F64:
        """``(N, 3)`` rectified camera points to the LiDAR frame."""
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        inv = np.linalg.inv(self.velo_to_rect)
        out: F64 = p @ inv[:3, :3].T + inv[:3, 3]
        return out

    def project_rect(self, xyz_rect: npt.ArrayLike) -> F64:
        """``(N, 3)`` rectified camera points to ``(N, 2)`` image_02 pixels (undefined behind the camera)."""
        p = np.asarray(xyz_rect, dtype=np.float64).reshape(-1, 3)
        uvw = p @ self.p2[:, :3].T + self.p2[:, 3]
        out: F64 = uvw[:, :2] / np.where(np.abs(uvw[:, 2:3]) < 1e-9, 1e-9, uvw[:, 2:3])
        return out


def read_calib(path: Path) -> KittiCalib:
    """Parse a KITTI calibration file (``P2:``, ``R0_rect:`` or ``R_rect``, ``Tr_velo_to_cam:`` or ``Tr_velo_cam``)."""
    values: dict[str, F64] = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, _, rest = line.partition(":")
        else:
            key, _, rest = line.partition(" ")
        nums = rest.split()
        if nums:
            values[key.strip()] = np.array([float(v) for v in nums], dtype=np.float64)
    try:
        p2 = values["P2"].reshape(3, 4)
        r0 = values.get("R0_rect", values.get("R_rect"))
        tr = values.get("Tr_velo_to_cam", values.get("Tr_velo_cam"))
        if r0 is None or tr is None:
            raise KeyError("R0_rect / Tr_velo_to_cam")
        return KittiCalib(p2=p2, r0_rect=r0.reshape(3, 3), tr_velo_to_cam=tr.reshape(3, 4))
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: incomplete KITTI calibration ({exc})") from None


@dataclass(frozen=True)
class KittiObject:
    """One labelled object in one frame (LiDAR-frame box)."""

    frame: int
    track_id: int
    kind: str
    truncated: float
    occluded: int
    box: tuple[float, float, float, float, float, float, float]


def camera_box_to_lidar(hwl_xyz_ry: npt.ArrayLike, calib: KittiCalib) -> F64:
    """``(N, 7)`` KITTI camera boxes ``h, w, l, x, y, z, rot_y`` (bottom centre) to LiDAR boxes ``(N, 7)``."""
    a = np.asarray(hwl_xyz_ry, dtype=np.float64).reshape(-1, 7)
    h, w, length = a[:, 0], a[:, 1], a[:, 2]
    centre_rect = a[:, 3:6].copy()
    centre_rect[:, 1] -= 0.5 * h  # camera y points down: the centre is half a height above the bottom
    centre = calib.rect_to_lidar(centre_rect)
    yaw = -a[:, 6] - 0.5 * np.pi
    yaw = np.mod(yaw + np.pi, 2.0 * np.pi) - np.pi
    yaw = np.where(yaw <= -np.pi, yaw + 2.0 * np.pi, yaw)
    return np.stack([centre[:, 0], centre[:, 1], centre[:, 2], length, w, h, yaw], axis=1)


def read_labels(path: Path, calib: KittiCalib) -> list[KittiObject]:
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
    calib: KittiCalib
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
        calib = read_calib(calibs[0])
        seq = labels[0].stem.split("_", 1)[1]
        return KittiSequence(root, seq, calib, read_labels(labels[0], calib), frames)

    def frame_index(self, path: Path) -> int:
        """The frame number of a ``.bin`` path."""
        return int(path.stem)

    def boxes(self, frame: int, kinds: tuple[str, ...]) -> F64:
        """``(M, 7)`` LiDAR boxes of the objects of the given kinds in one frame."""
        rows = [o.box for o in self.objects if o.frame == frame and o.kind in kinds]
        return np.asarray(rows, dtype=np.float64).reshape(-1, 7)


def read_kitti_detections(path: Path, calib: KittiCalib) -> dict[int, tuple[F64, F64]]:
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
