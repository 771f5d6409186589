"""Person detections as one structure of arrays: what a detector emits, what fusion merges, what the tracker takes.

One row per detection. The arrays and their dtypes:

========== =============================== ==========================================================================
field      shape, dtype                    meaning
========== =============================== ==========================================================================
boxes      (M, 7) float32 or float64       ``(x, y, z, l, w, h, yaw)`` in the site frame, gravity-aligned, z = box
                                           centre, metres and radians. float32 as a detector emits them (the wire
                                           format of ``DetectionFrame``); float64 after fusion and in the tracker.
scores     (M,) same float dtype as boxes  probability in [0, 1] that the box holds a person.
features   (M, D) float or None            L2-normalised appearance descriptors (None: the backend has none).
offsets_ns (M,) integer or None            time each box was seen minus the frame stamp, ns (a spinning sensor sees
                                           a person when its sweep passes); None: all at the frame stamp.
times_ns   (M,) int64 or None              absolute time each detection was seen, ns (after fusion: a merged
                                           detection's score-weighted time); None: all at the step's stamp.
sensors    M tuples of str, or None        per detection, the sensors that saw it (after fusion).
extras     mapping str -> float            backend diagnostics (counts, timings); never needed by consumers.
========== =============================== ==========================================================================

Shapes are checked when a :class:`Detections` is built; the values (finite, probabilities, sizes) by
:meth:`Detections.check_values`, which the tracker and the message contract call. Rows are selected with
``dets[index]`` (a slice, an index array or a boolean mask) and joined with :meth:`Detections.concat`; a new
per-detection field is added here once and carried by both.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import KW_ONLY, dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

#: The per-detection array fields, in order (``sensors`` is a tuple of tuples, the rest numpy arrays).
ROW_FIELDS = ("boxes", "scores", "features", "offsets_ns", "times_ns", "sensors")


@dataclass(frozen=True)
class Detections:
    """The detections of one frame or one fused step (see the module docstring for the fields)."""

    boxes: npt.NDArray[np.floating[Any]]
    scores: npt.NDArray[np.floating[Any]]
    features: npt.NDArray[np.floating[Any]] | None = None
    extras: Mapping[str, float] = field(default_factory=dict)
    _: KW_ONLY
    offsets_ns: npt.NDArray[np.integer[Any]] | None = None
    times_ns: npt.NDArray[np.int64] | None = None
    sensors: tuple[tuple[str, ...], ...] | None = None

    def __post_init__(self) -> None:
        boxes = self.boxes
        if not isinstance(boxes, np.ndarray) or boxes.dtype.kind != "f":
            raise ValueError(f"boxes must be a float array, got {type(boxes).__name__} {getattr(boxes, 'dtype', '')}")
        if boxes.ndim != 2 or boxes.shape[1] != 7:
            raise ValueError(f"boxes must have shape (M, 7), got {boxes.shape}")
        m = boxes.shape[0]
        scores = self.scores
        if not isinstance(scores, np.ndarray) or scores.shape != (m,):
            raise ValueError(f"scores must have shape ({m},), got {getattr(scores, 'shape', type(scores).__name__)}")
        f = self.features
        if f is not None and (not isinstance(f, np.ndarray) or f.ndim != 2 or f.shape[0] != m):
            raise ValueError(f"features must have shape ({m}, D), got {getattr(f, 'shape', type(f).__name__)}")
        for name in ("offsets_ns", "times_ns"):
            a = getattr(self, name)
            if a is not None and (not isinstance(a, np.ndarray) or a.shape != (m,) or a.dtype.kind not in "iu"):
                raise ValueError(f"{name} must be an integer array of shape ({m},), got {getattr(a, 'shape', a)}")
        if self.sensors is not None and len(self.sensors) != m:
            raise ValueError(f"sensors must have {m} entries, got {len(self.sensors)}")

    # ------------------------------------------------------------------------------------------------ building
    @staticmethod
    def empty(feature_dim: int | None = None, dtype: npt.DTypeLike = np.float32) -> Detections:
        """No detections (with an empty ``(0, feature_dim)`` feature array when ``feature_dim`` is given)."""
        features = None if feature_dim is None else np.zeros((0, feature_dim), dtype=dtype)
        return Detections(np.zeros((0, 7), dtype), np.zeros(0, dtype), features)

    @staticmethod
    def of(
        boxes: npt.ArrayLike,
        scores: npt.ArrayLike,
        features: npt.ArrayLike | None = None,
        *,
        times_ns: npt.ArrayLike | None = None,
        dtype: npt.DTypeLike = np.float64,
    ) -> Detections:
        """Detections from array-likes, converted to ``dtype`` (an empty box list may be given as ``[]``)."""
        b = np.asarray(boxes, dtype=dtype)
        if b.size == 0:
            b = b.reshape(0, 7)
        s = np.asarray(scores, dtype=dtype).reshape(-1)
        f = None if features is None else np.asarray(features, dtype=dtype)
        t = None if times_ns is None else np.asarray(times_ns, dtype=np.int64).reshape(-1)
        return Detections(b, s, f, times_ns=t)

    @staticmethod
    def concat(parts: Sequence[Detections]) -> Detections:
        """The rows of ``parts`` in order. An optional field is kept only when every part has it."""
        if not parts:
            return Detections.empty()
        out: dict[str, Any] = {}
        for name in ROW_FIELDS:
            values = [getattr(p, name) for p in parts]
            if any(v is None for v in values):
                out[name] = None
            elif name == "sensors":
                out[name] = tuple(s for v in values for s in v)
            else:
                out[name] = np.concatenate(values)
        return Detections(**out)

    def __getitem__(self, index: slice | npt.NDArray[np.integer[Any]] | npt.NDArray[np.bool_]) -> Detections:
        """The selected rows (a slice, an index array or a boolean mask); extras are not carried."""
        if isinstance(index, slice):
            rows: Any = index
            picked = range(len(self))[index]
        else:
            idx = np.asarray(index)
            rows = np.flatnonzero(idx) if idx.dtype == bool else idx.astype(np.int64).reshape(-1)
            picked = rows.tolist()
        sensors = None if self.sensors is None else tuple(self.sensors[i] for i in picked)
        return Detections(
            self.boxes[rows],
            self.scores[rows],
            None if self.features is None else self.features[rows],
            offsets_ns=None if self.offsets_ns is None else self.offsets_ns[rows],
            times_ns=None if self.times_ns is None else self.times_ns[rows],
            sensors=sensors,
        )

    def with_(self, **changes: Any) -> Detections:
        """A copy with some fields replaced (shapes checked again)."""
        return replace(self, **changes)

    # ------------------------------------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def feature_dim(self) -> int | None:
        """D, or None without features."""
        return None if self.features is None else int(self.features.shape[1])

    def check_values(self, *, positive_sizes: bool = False) -> None:
        """Raise ``ValueError`` unless boxes, scores and features are finite, scores lie in [0, 1] and the box
        sizes are non-negative (strictly positive with ``positive_sizes``)."""
        if not (np.all(np.isfinite(self.boxes)) and np.all(np.isfinite(self.scores))):
            raise ValueError("boxes and scores must be finite")
        if np.any((self.scores < 0) | (self.scores > 1)):
            raise ValueError("scores must be probabilities in [0, 1]")
        sizes = self.boxes[:, 3:6]
        if np.any(sizes <= 0) if positive_sizes else np.any(sizes < 0):
            raise ValueError(f"box sizes l, w, h must be {'positive' if positive_sizes else 'non-negative'}")
        if self.features is not None and not np.all(np.isfinite(self.features)):
            raise ValueError("features must be finite")
