"""One sensor's detection, pure: a PointFrame in, a DetectionFrame out, with the backend's state (its background).

:class:`SensorDetector` is what the live detector worker (:mod:`services.detector.service`, one per owned sensor)
and the offline runs (``spbtrack eval scene --offline``, ``spbtrack validate``) execute: the backend built from the
registry with the options the backend derives for the sensor's model (:func:`~services.detector.presets.
backend_options`), the sensor's site pose, and the time each box was seen (:mod:`services.detector.box_time`;
over the points the backend kept for its boxes when it reports them). It imports no transport, codec or metrics
library.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.detector.base import Detector, Relearnable
from services.detector.box_time import box_time_offsets_ns, subset_box_time_offsets_ns
from services.detector.presets import backend_options
from services.detector.registry import create_detector
from shared.config import SensorConfig
from shared.detections import Detections
from shared.messages import DetectionFrame, PointFrame


class SensorDetector:
    """The detector of one sensor of a site.

    Args:
        sensor: the sensor's config (id, model, pose).
        backend: detector backend name (see :mod:`services.detector.registry`).
        options: backend options, merged over what the backend derives for the sensor's model.
        state_path: where the backend keeps its per-sensor state (the geometric backend's background file);
            None keeps it in memory.

    Raises:
        ValueError: an unknown backend (the valid names listed) or bad options.
    """

    def __init__(
        self,
        sensor: SensorConfig,
        backend: str = "geometric",
        options: dict[str, Any] | None = None,
        state_path: Path | None = None,
    ) -> None:
        self.sensor = sensor
        self.backend = backend
        self.options = backend_options(backend, sensor.model, dict(options or {}), state_path)
        self.pose = sensor.pose.to_pose()
        self.detector: Detector = create_detector(backend, **self.options)
        # A backend that uses the channel of each point (the geometric one's organised path) says so with
        # ``accepts_ring = True`` and takes it as ``detect(..., ring=...)``; the Detector protocol is unchanged.
        self._accepts_ring = getattr(self.detector, "accepts_ring", False) is True
        # A backend that knows which points its boxes can be made of says so with ``reports_kept_points = True``
        # and gives their indices as ``last_kept_index`` (None: all of them); the box times then cost only those.
        self._reports_kept = getattr(self.detector, "reports_kept_points", False) is True

    @property
    def name(self) -> str:
        """The backend's name."""
        return self.detector.name

    @property
    def version(self) -> str:
        """The backend's version or weights id."""
        return self.detector.version

    def detect(
        self,
        points: npt.NDArray[np.float32],
        stamp_ns: int,
        time_offset_ns: npt.ArrayLike | None = None,
        ring: npt.NDArray[np.integer] | None = None,
    ) -> Detections:
        """The boxes of one frame (site frame), with ``offsets_ns`` (when each box was seen) when the points'
        time offsets are given. ``ring`` (the channel of each point) goes to a backend that uses it.

        Raises:
            ValueError: bad points (the backend refused them).
        """
        if ring is not None and self._accepts_ring:
            det = self.detector.detect(points, self.pose, stamp_ns, ring=ring)  # type: ignore[call-arg]
        else:
            det = self.detector.detect(points, self.pose, stamp_ns)
        if time_offset_ns is None:
            return det
        return det.with_(offsets_ns=self.box_times(points, time_offset_ns, det.boxes))

    def box_times(
        self, points: npt.NDArray[np.float32], time_offset_ns: npt.ArrayLike, boxes: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.uint32]:
        """When each box was seen (:mod:`services.detector.box_time`), for the boxes the backend just found in
        ``points``: over the points it kept for them when it reports those (``last_kept_index``) and every box's
        centre bin holds some of them, otherwise over every point of the frame.

        Raises:
            ValueError: points and time offsets of different lengths, or kept indices outside the points.
        """
        kept = getattr(self.detector, "last_kept_index", None) if self._reports_kept else None
        if kept is not None:
            offsets = subset_box_time_offsets_ns(points, time_offset_ns, kept, boxes, self.pose)
            if offsets is not None:
                return offsets
        return box_time_offsets_ns(points, time_offset_ns, boxes, self.pose)

    def detect_frame(self, frame: PointFrame, received_ns: int) -> DetectionFrame:
        """The DetectionFrame of one PointFrame of this sensor (``inference_ms`` = the detection's run time).

        Raises:
            ValueError: bad points (the backend refused them).
        """
        t0 = time.perf_counter()
        det = self.detect(frame.points, frame.stamp_ns, frame.time_offset_ns, frame.ring)
        ms = (time.perf_counter() - t0) * 1e3
        return DetectionFrame(
            site=frame.site,
            sensor=self.sensor.id,
            seq=frame.seq,
            stamp_ns=frame.stamp_ns,
            detector=self.name,
            detector_version=self.version,
            boxes=np.asarray(det.boxes, np.float32),
            scores=np.asarray(det.scores, np.float32),
            features=None if det.features is None else np.asarray(det.features, np.float32),
            time_offset_ns=det.offsets_ns,
            received_ns=received_ns,
            inference_ms=ms,
        )

    def relearn(self) -> bool:
        """Start a new learning period of the backend's state (a background); False when it keeps none."""
        if isinstance(self.detector, Relearnable):
            self.detector.relearn_background()
            return True
        return False

    def close(self) -> None:
        """Release the backend and persist its state; idempotent."""
        self.detector.close()
