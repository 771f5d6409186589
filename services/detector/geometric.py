"""The geometric person detector: floor, background, clusters, person boxes, scores and re-ID descriptors.

No learned weights. Per frame: points to the site frame with the sensor pose; drop points in exclusion polygons and
beyond ``max_range_m``; estimate the floor; for a static sensor, drop background voxels; cluster the rest in BEV
(splitting groups of people and people beside walls); fit a person box and score every cluster; compute a
descriptor per box; BEV NMS. Every box is returned with its score (no score cut).

The organised path (:mod:`services.detector.range_image`): for a static sensor whose frames carry the channel of
each point (``ring``), a background range per (channel, azimuth bin) is learned once with the floor; afterwards the
returns at or beyond their cell's background are dropped first, so the site transform, the voxel background and
the clustering see only the few returns nearer than the static scene, and the floor is the learned one. Frames
without channels, moving sensors and the learning period take the unorganised path above.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from services.detector.background import BackgroundConfig, BackgroundModel
from services.detector.base import Detections, backend_config, validate_points
from services.detector.clusters import ClusterConfig, cluster_points
from services.detector.features import FeatureConfig, describe
from services.detector.ground import GroundConfig, GroundModel, estimate_ground
from services.detector.range_image import RangeImageBackground, RangeImageConfig, range2_m2, state_path_for
from services.detector.shape import BoxConfig, ScoreConfig, cluster_shapes, person_score
from shared.boxes import nms_bev
from shared.geometry import Pose, points_in_polygon

F32 = npt.NDArray[np.float32]

LOG = logging.getLogger(__name__)

DETECTOR_NAME = "geometric"
DETECTOR_VERSION = "1.0.0"


class GeometricConfig(BaseModel):
    """Options of the geometric detector (composed of the options of each stage)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    static_sensor: bool = Field(
        False, description="The sensor does not move (building sensors): enables the background model."
    )
    max_range_m: float = Field(60.0, gt=0.5, le=500.0, description="Points further from the sensor are ignored, m.")
    exclusion_polygons: tuple[tuple[tuple[float, float], ...], ...] = Field(
        (), description="Site-frame polygons (x, y vertices, metres) whose points are ignored (doors, mirrors)."
    )
    nms_iou: float = Field(0.3, ge=0.0, le=1.0, description="BEV IoU above which the lower-scored box is dropped.")
    max_boxes: int = Field(256, ge=1, le=10000, description="Most boxes per frame (highest scores kept).")
    ground: GroundConfig = Field(default_factory=GroundConfig, description="Floor estimation.")
    background: BackgroundConfig = Field(default_factory=BackgroundConfig, description="Static background model.")
    range_image: RangeImageConfig = Field(
        default_factory=RangeImageConfig,
        description="Range-image background of a static sensor (frames with a channel per point).",
    )
    cluster: ClusterConfig = Field(default_factory=ClusterConfig, description="BEV clustering.")
    box: BoxConfig = Field(default_factory=BoxConfig, description="Person box fit.")
    score: ScoreConfig = Field(default_factory=ScoreConfig, description="Person score.")
    features: FeatureConfig = Field(default_factory=FeatureConfig, description="Re-ID descriptor.")


def _to_site(points: F32, pose: Pose) -> F32:
    """``(N, 3)`` site coordinates of ``(N, 4+)`` sensor points (column-wise: several times faster than a
    matrix product with a 3-wide inner dimension)."""
    if pose.is_identity:
        return np.ascontiguousarray(points[:, :3])
    r = pose.rotation.astype(np.float32)
    t = pose.translation_m.astype(np.float32)
    # Contiguous copies of the strided input columns first: the arithmetic on them is about twice as fast.
    x, y, z = (np.ascontiguousarray(points[:, i]) for i in range(3))
    n = len(points)
    out = np.empty((n, 3), dtype=np.float32)
    col = np.empty(n, dtype=np.float32)
    tmp = np.empty(n, dtype=np.float32)
    for i in range(3):
        # x * r0 + y * r1 + z * r2 + t, in this order (the same float32 roundings), without temporaries.
        np.multiply(x, r[i, 0], out=col)
        np.multiply(y, r[i, 1], out=tmp)
        col += tmp
        np.multiply(z, r[i, 2], out=tmp)
        col += tmp
        col += t[i]
        out[:, i] = col
    return out


class GeometricDetector:
    """Geometric person detector for one sensor (the background model is per sensor).

    Args:
        config: detector options; a ``dict`` is validated into :class:`GeometricConfig`.
    """

    name = DETECTOR_NAME
    version = DETECTOR_VERSION
    #: ``detect`` takes the channel of each point (``ring=``); see :class:`services.detector.sensor.SensorDetector`.
    accepts_ring = True
    #: ``last_kept_index`` tells which points the last frame's boxes can be made of (for the box times).
    reports_kept_points = True

    def __init__(self, config: GeometricConfig | dict[str, Any] | None = None) -> None:
        self.config = config = backend_config(GeometricConfig, config)
        self._background: BackgroundModel | None = None
        self._background_xy: tuple[float, float] | None = None
        self._range: RangeImageBackground | None = None
        self._kept: npt.NDArray[np.int64] | None = None
        self._closed = False

    @property
    def background(self) -> BackgroundModel | None:
        """The background model (created at the first frame of a static sensor), or None."""
        return self._background

    @property
    def range_image(self) -> RangeImageBackground | None:
        """The range-image background (created at the first frame with channels of a static sensor), or None."""
        return self._range

    @property
    def last_kept_index(self) -> npt.NDArray[np.int64] | None:
        """Ascending indices into the last frame's ``points`` of every point its boxes can be made of (the range
        foreground of the organised path), or None when that is all of them (the unorganised path, a refused frame).
        """
        return self._kept

    def relearn_background(self) -> None:
        """Start a new background learning period (no-op without a background model)."""
        if self._background is not None:
            self._background.relearn()
        if self._range is not None:
            self._range.relearn()

    def _background_for(self, pose: Pose) -> BackgroundModel | None:
        cfg = self.config
        if not (cfg.static_sensor and cfg.background.enabled):
            return None
        xy = (float(pose.position_m[0]), float(pose.position_m[1]))
        if self._background is None or self._background_xy != xy:
            if self._background is not None:
                self._background.close()
            self._background = BackgroundModel(cfg.background, xy)
            self._background_xy = xy
        return self._background

    def _range_for(self, pose: Pose) -> RangeImageBackground | None:
        cfg = self.config
        if not (cfg.static_sensor and cfg.background.enabled and cfg.range_image.enabled):
            return None
        key = (*(float(v) for v in pose.translation_m), *(float(v) for v in np.asarray(pose.rotation).reshape(-1)))
        rim = self._range
        if rim is None or rim.pose_key != tuple(round(v, 6) for v in key):  # the sensor moved: start over
            if rim is not None:
                LOG.info("sensor pose changed: the range-image background relearns")
                rim.close()
            ri = cfg.range_image
            if ri.path is None and cfg.background.path is not None:
                ri = ri.model_copy(update={"path": state_path_for(cfg.background.path)})
            rim = RangeImageBackground(ri, key, cfg.background.learning_s, cfg.background.learn_min_fraction)
            self._range = rim
        return rim

    def detect(self, points: F32, pose: Pose, stamp_ns: int, ring: npt.NDArray[np.integer] | None = None) -> Detections:
        """Detect people in one frame (see the module notes).

        ``ring`` (N,) is the channel of each point when the frame has one: it enables the organised path of a
        static sensor. A ``ring`` of another length than ``points`` is ignored (the unorganised path).
        """
        t0 = time.perf_counter()
        cfg = self.config
        self._kept = None
        arr = np.asarray(points)
        pts, n_bad = validate_points(arr)
        rim: RangeImageBackground | None = None
        finite_rows: npt.NDArray[np.int64] | None = None
        if ring is not None:
            ring_arr = np.asarray(ring).reshape(-1)
            if len(ring_arr) == len(arr) and np.issubdtype(ring_arr.dtype, np.integer):
                rim = self._range_for(pose)
            if rim is not None and n_bad:
                finite_rows = np.flatnonzero(np.isfinite(arr[:, :4]).all(axis=1))
                ring_arr = ring_arr[finite_rows]
        # The organised path's squared ranges column-wise (cheaper; the unorganised path keeps its einsum).
        rng2 = range2_m2(pts) if rim is not None else np.einsum("ij,ij->i", pts[:, :3], pts[:, :3])
        background = self._background_for(pose)
        cell: npt.NDArray[np.int64] | None = None
        known_ground: GroundModel | None = None
        n_range_fg = len(pts)
        if rim is not None:
            cell = rim.cells(pts, ring_arr)
            if rim.learned and rim.ground is not None and background is not None and background.learned:
                rim.observe(rng2, cell, stamp_ns, None)
                fg = rim.foreground(rng2, cell)
                pts, rng2, known_ground = pts[fg], rng2[fg], rim.ground
                n_range_fg = len(fg)
                self._kept = fg if finite_rows is None else finite_rows[fg]
        in_range = rng2 <= cfg.max_range_m * cfg.max_range_m
        if not in_range.all():  # no copy of the cloud when every point is in range
            pts = pts[in_range]
        xyz = _to_site(pts, pose)
        intensity = pts[:, 3]
        if cfg.exclusion_polygons and len(xyz):
            keep = np.ones(len(xyz), dtype=bool)
            for poly in cfg.exclusion_polygons:
                keep &= ~points_in_polygon(xyz[:, :2], np.asarray(poly, dtype=np.float64))
            xyz, intensity = xyz[keep], intensity[keep]
        sensor_xy = (float(pose.position_m[0]), float(pose.position_m[1]))
        feature_dim = cfg.features.dim if cfg.features.enabled else None
        ground = known_ground if known_ground is not None else estimate_ground(xyz, cfg.ground)
        if rim is not None and known_ground is None and cell is not None:  # learning (or the voxel model is)
            rim.observe(rng2, cell, stamp_ns, ground)
        floor = ground.height_at(xyz[:, :2])
        height = xyz[:, 2] - floor
        # Up to tall_check_m: the clustering uses the points above the person band to find tall structure.
        top_m = max(cfg.cluster.max_height_m, cfg.cluster.tall_check_m)
        band = (height >= cfg.cluster.min_height_m) & (height <= top_m)
        band_idx = np.flatnonzero(band)  # one pass over the mask for the three gathers
        bxyz, bh, bint = xyz[band_idx], height[band_idx], intensity[band_idx]
        # The voxel of each band point: for the foreground test and for the background's counts (once a frame).
        vox = background.voxel_index(bxyz) if background is not None else None
        if background is not None:
            fg = np.flatnonzero(background.foreground_mask(bxyz, vox))
            fxyz, fh, fint = bxyz[fg], bh[fg], bint[fg]
        else:
            fxyz, fh, fint = bxyz, bh, bint
        extras: dict[str, float] = {
            "points_in": float(len(points)),
            "points_dropped_nonfinite": float(n_bad),
            "points_band": float(len(bxyz)),
            "points_foreground": float(len(fxyz)),
            "organised": float(known_ground is not None),
            "points_range_foreground": float(n_range_fg),
        }
        clusters = cluster_points(fxyz[:, :2], fh, cfg.cluster)
        extras["clusters"] = float(clusters.count)
        if clusters.count == 0:
            self._finish_background(background, bxyz, np.zeros((0, 7), np.float32), stamp_ns, vox)
            extras["inference_ms"] = (time.perf_counter() - t0) * 1e3
            empty = Detections.empty(feature_dim)
            return Detections(empty.boxes, empty.scores, empty.features, extras)
        k = clusters.count
        cxy = fxyz[clusters.point_index, :2]
        ch = fh[clusters.point_index]
        lab = clusters.labels
        counts = np.maximum(np.bincount(lab, minlength=k), 1)
        centroid = np.stack([np.bincount(lab, cxy[:, 0], k) / counts, np.bincount(lab, cxy[:, 1], k) / counts], axis=1)
        floor_z = ground.height_at(centroid)
        shapes = cluster_shapes(
            cxy,
            ch,
            lab,
            k,
            floor_z,
            sensor_xy,
            cfg.box,
            clusters.near_tall,
            clusters.split_residual,
            float(pose.position_m[2]),
        )
        scores = person_score(shapes, cfg.score)
        features: F32 | None = None
        if cfg.features.enabled:
            dims = np.stack([shapes.top_m, shapes.major_m, shapes.minor_m], axis=1)
            features = describe(cxy, ch, fint[clusters.point_index], lab, k, dims, cfg.features)
        cand = np.flatnonzero(shapes.candidate)
        boxes, scores = shapes.boxes[cand], scores[cand]
        if features is not None:
            features = features[cand]
        keep = nms_bev(boxes, scores, cfg.nms_iou)[: cfg.max_boxes]
        boxes, scores = boxes[keep].astype(np.float32), scores[keep].astype(np.float32)
        if features is not None:
            features = features[keep].astype(np.float32)
        self._finish_background(background, bxyz, boxes[scores >= cfg.background.protect_score], stamp_ns, vox)
        extras["candidates"] = float(len(cand))
        extras["inference_ms"] = (time.perf_counter() - t0) * 1e3
        return Detections(boxes, scores, features, extras)

    @staticmethod
    def _finish_background(
        background: BackgroundModel | None,
        xyz: F32,
        confirmed: F32,
        stamp_ns: int,
        index: tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]] | None,
    ) -> None:
        if background is None:
            return
        background.freeze_boxes(confirmed)
        background.observe(xyz, stamp_ns, index)

    def close(self) -> None:
        """Persist the background (if any); idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._background is not None:
            self._background.close()
        if self._range is not None:
            self._range.close()


def create(**options: Any) -> GeometricDetector:
    """Registry factory: ``create(config=GeometricConfig | dict)`` or the config fields as keywords."""
    if "config" in options:
        if len(options) > 1:
            raise ValueError("pass either config=... or the config fields, not both")
        return GeometricDetector(options["config"])
    return GeometricDetector(GeometricConfig.model_validate(options) if options else None)
