"""How well the point descriptor separates people: cosine of same-person vs different-person pairs.

On the kit's KITTI sequence (``../shared/data/kitti_seq0000``): the detection nearest each labelled person (within
0.5 m) gives one descriptor per (track, frame); pairs of the same track vs pairs of different tracks. Prints the
mean cosines and the share of (same, different) pair combinations ranked correctly (an AUC).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from services.detector.geometric import GeometricConfig, GeometricDetector
from services.detector.presets import with_preset
from shared.geometry import Pose
from shared.kitti.sequence import KittiSequence, read_bin

REPO = Path(__file__).resolve().parents[1]


def auc(same: np.ndarray, diff: np.ndarray) -> float:
    """P(cos of a same pair > cos of a different pair), ties half."""
    s = np.sort(diff)
    lo = np.searchsorted(s, same, side="left")
    hi = np.searchsorted(s, same, side="right")
    return float(np.mean((lo + hi) / 2.0 / len(s)))


def main() -> int:
    """Print the figures."""
    root = Path(os.environ.get("SPBTRACK_KIT_DIR", REPO.parent / "shared")) / "data" / "kitti_seq0000"
    if not root.is_dir():
        print(f"kit not found at {root}")
        return 0
    seq = KittiSequence.open(root)
    det = GeometricDetector(GeometricConfig.model_validate(with_preset("kitti")))
    feats: list[tuple[int, np.ndarray]] = []
    for path in seq.frames:
        frame = seq.frame_index(path)
        people = [o for o in seq.objects if o.frame == frame and o.kind in ("Pedestrian", "Cyclist")]
        if not people:
            continue
        out = det.detect(read_bin(path), Pose(), frame * 100_000_000)
        if out.features is None or len(out) == 0:
            continue
        for o in people:
            d = np.hypot(out.boxes[:, 0] - o.box[0], out.boxes[:, 1] - o.box[1])
            i = int(np.argmin(d))
            if d[i] <= 0.5:
                feats.append((o.track_id, out.features[i]))
    ids = np.array([t for t, _ in feats])
    f = np.stack([v for _, v in feats])
    cos = f @ f.T
    iu = np.triu_indices(len(f), 1)
    same_mask = ids[iu[0]] == ids[iu[1]]
    same, diff = cos[iu][same_mask], cos[iu][~same_mask]
    print(
        f"KITTI seq 0000: {len(f)} descriptors of {len(set(ids.tolist()))} people (tracks {sorted(set(ids.tolist()))})"
    )
    print(f"  same person: mean cos {same.mean():.3f} ({len(same)} pairs)")
    print(f"  different people: mean cos {diff.mean():.3f} ({len(diff)} pairs)")
    print(f"  AUC (same ranked above different): {auc(same, diff):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
