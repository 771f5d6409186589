"""Association affinities between predicted track boxes and detections (higher is more similar).

All functions work element-wise on (K, 7) pairs of boxes, so the tracker evaluates only gated pairs.

* ``giou``: 3D GIoU, in [-1, 1].
* ``mciou_printed``: the paper's MCIoU as printed:
  ``v = (4 / pi) (arctan(h_s / A_s) - arctan(h_t / A_t))``, ``alpha = v (v / (1 - GIoU) + 1)``,
  ``MCIoU = GIoU + alpha`` (v unsquared and added, so dissimilar shapes can gain affinity).
* ``mciou_ciou``: the CIoU-consistent reading: ``v' = (4 / pi^2) (arctan(h_s / A_s) - arctan(h_t / A_t))^2``,
  ``alpha' = v' / ((1 - GIoU) + v')``, ``MCIoU' = GIoU - alpha' v'`` (a shape penalty, never a bonus).
* ``iou``: plain 3D IoU.
* ``centre_distance``: ``1 - d / 2 m`` from the BEV centre distance (a non-overlap baseline).

``A`` is the footprint area ``l * w`` and ``h`` the height. Feature similarity is ``FS = exp(cos(f_s, f_t))``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from shared.boxes import giou3d, iou3d
from shared.registry import Registry

FloatArray = npt.NDArray[np.float64]


def _shape_angle(b: FloatArray) -> FloatArray:
    return np.arctan(b[:, 5] / np.maximum(b[:, 3] * b[:, 4], 1e-6))


def giou_affinity(a: FloatArray, b: FloatArray) -> FloatArray:
    """3D GIoU of element-wise pairs."""
    return giou3d(a, b)


def iou_affinity(a: FloatArray, b: FloatArray) -> FloatArray:
    """3D IoU of element-wise pairs."""
    return iou3d(a, b)


def mciou_printed(a: FloatArray, b: FloatArray) -> FloatArray:
    """MCIoU exactly as printed in the paper (GIoU plus an unsquared shape term)."""
    g = giou3d(a, b)
    v = (4.0 / np.pi) * (_shape_angle(a) - _shape_angle(b))
    alpha = v * (v / np.maximum(1.0 - g, 1e-6) + 1.0)
    return g + alpha


def mciou_ciou(a: FloatArray, b: FloatArray) -> FloatArray:
    """MCIoU in the CIoU-consistent form (GIoU minus a squared height-to-footprint penalty)."""
    g = giou3d(a, b)
    v = (4.0 / np.pi**2) * (_shape_angle(a) - _shape_angle(b)) ** 2
    alpha = v / np.maximum((1.0 - g) + v, 1e-9)
    return g - alpha * v


def centre_distance_affinity(a: FloatArray, b: FloatArray) -> FloatArray:
    """``1 - d / 2 m`` with d the BEV centre distance: 1 at the same place, 0 at 2 m (a baseline)."""
    return 1.0 - np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]) / 2.0


#: Track-detection affinities by name (``AssociationConfig.metric``); register a new one here.
AFFINITIES: Registry[Callable[[FloatArray, FloatArray], FloatArray]] = Registry("affinity")
for _name, _fn in (
    ("giou", giou_affinity),
    ("iou", iou_affinity),
    ("mciou_printed", mciou_printed),
    ("mciou_ciou", mciou_ciou),
    ("centre_distance", centre_distance_affinity),
):
    AFFINITIES.register(_name, _fn)


def get_affinity(name: str) -> Callable[[FloatArray, FloatArray], FloatArray]:
    """The affinity function named ``name``; raises ``ValueError`` listing the valid names."""
    return AFFINITIES.get(name)


def feature_similarity(fa: FloatArray, fb: FloatArray) -> FloatArray:
    """``exp(cos)`` of element-wise feature pairs (K, D), (K, D) -> (K,) in [1/e, e]."""
    na = np.linalg.norm(fa, axis=1)
    nb = np.linalg.norm(fb, axis=1)
    cos = np.einsum("kd,kd->k", fa, fb) / np.maximum(na * nb, 1e-12)
    return np.exp(np.clip(cos, -1.0, 1.0))
