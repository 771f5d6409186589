"""The SpbTrack tracker: predict -> associate (two stages) -> update -> life cycle, over all tracks at once."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from services.tracker.core.affinity import feature_similarity, get_affinity
from services.tracker.core.association import assign, gated_pairs
from services.tracker.core.config import TrackerConfig
from services.tracker.core.filters import (
    IAX,
    IAY,
    ITH,
    IVX,
    IVY,
    MEAS_DIM,
    STATE_DIM,
    FilterState,
    boxes_to_measurements,
    correct_yaw,
    make_filter,
    states_to_boxes,
    wrap_pi,
)
from shared.boxes import bev_iou, nms_bev
from shared.detections import Detections

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

TrackStateName = Literal["candidate", "active", "lost"]
STATE_DICT_VERSION = 1
_REFERENCE_DT_S = 0.1  # the paper's per-frame constants are per 0.1 s (10 Hz)
_MAX_DET_DT_S = 2.0  # a detection's own time may differ from the frame stamp by at most this much


class StaleFrameError(ValueError):
    """A frame older than the tracker's current time (the caller should drop and count it)."""


@dataclass(frozen=True)
class TrackOutput:
    """One track after a step (site frame, SI units)."""

    id: int
    state: TrackStateName
    box: tuple[float, float, float, float, float, float, float]
    velocity_mps: tuple[float, float]
    acceleration_mps2: tuple[float, float]
    score: float
    age_s: float
    hits: int
    since_update_s: float
    detection_index: int | None = None  # index of the input detection that updated it in this step


def _column(dtype: type, *row_shape: int, saved: bool = True) -> dict[str, Any]:
    """The metadata of a per-track array field of :class:`_Pool`: dtype, shape of one row, kept in checkpoints."""
    return {"dtype": dtype, "row_shape": row_shape, "saved": saved}


@dataclass
class _Pool:
    """Struct-of-arrays of all tracks (live and memory); every field is one row per track.

    The fields are declared once, here: building, selecting, joining and checkpointing go through
    :data:`_COLUMNS` (``feature`` is the one optional column, absent until a detection brought features).
    """

    ids: IntArray = field(metadata=_column(np.int64))
    x: FloatArray = field(metadata=_column(np.float64, STATE_DIM))  # filter state
    p: FloatArray = field(metadata=_column(np.float64, STATE_DIM, STATE_DIM))  # state covariance
    r: FloatArray = field(metadata=_column(np.float64, MEAS_DIM, MEAS_DIM))  # measurement noise of the last update
    score: FloatArray = field(metadata=_column(np.float64))
    score_at_update: FloatArray = field(metadata=_column(np.float64))
    hits: IntArray = field(metadata=_column(np.int64))
    born_ns: IntArray = field(metadata=_column(np.int64))
    updated_ns: IntArray = field(metadata=_column(np.int64))
    ever_active: BoolArray = field(metadata=_column(np.bool_))
    in_memory: BoolArray = field(metadata=_column(np.bool_))
    # the input detection that updated the track in this step, else -1 (not checkpointed)
    det: IntArray = field(metadata=_column(np.int64, saved=False))
    feature: FloatArray | None = None  # (N, D) unit appearance embeddings, or None

    @property
    def fs(self) -> FilterState:
        """The filter state of every track (views of ``x``, ``p``, ``r``: in-place writes reach the pool)."""
        return FilterState(self.x, self.p, self.r)

    @fs.setter
    def fs(self, value: FilterState) -> None:
        self.x, self.p, self.r = value.x, value.p, value.r

    @staticmethod
    def empty() -> _Pool:
        return _Pool(**{name: np.zeros((0, *shape), dtype) for name, (dtype, shape, _) in _COLUMNS.items()})

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def select(self, keep: BoolArray | IntArray) -> _Pool:
        idx = np.nonzero(keep)[0] if keep.dtype == bool else keep
        cols = {name: getattr(self, name)[idx] for name in _COLUMNS}
        return _Pool(**cols, feature=None if self.feature is None else self.feature[idx])

    def extend(self, other: _Pool) -> _Pool:
        feat: FloatArray | None = None
        if self.feature is not None or other.feature is not None:
            dim = (self.feature if self.feature is not None else other.feature).shape[1]  # type: ignore[union-attr]
            mine = self.feature if self.feature is not None else np.zeros((len(self), dim))
            theirs = other.feature if other.feature is not None else np.zeros((len(other), dim))
            feat = np.concatenate([mine, theirs])
        cols = {name: np.concatenate([getattr(self, name), getattr(other, name)]) for name in _COLUMNS}
        return _Pool(**cols, feature=feat)

    def state(self) -> dict[str, Any]:
        """Copies of the checkpointed columns (and ``feature``), by name."""
        out: dict[str, Any] = {name: getattr(self, name).copy() for name, (_, _, saved) in _COLUMNS.items() if saved}
        out["feature"] = None if self.feature is None else self.feature.copy()
        return out

    @staticmethod
    def from_state(state: dict[str, Any]) -> _Pool:
        """The pool of :meth:`state` output (the unsaved columns reset); raises on missing keys or bad shapes."""
        n = len(state["ids"])
        cols: dict[str, Any] = {
            name: np.asarray(state[name], dtype=dtype).reshape(n, *shape)
            if saved
            else np.full((n, *shape), -1, dtype=dtype)
            for name, (dtype, shape, saved) in _COLUMNS.items()
        }
        feat = state["feature"]
        return _Pool(**cols, feature=None if feat is None else np.asarray(feat, dtype=np.float64).reshape(n, -1))


#: The per-track columns of :class:`_Pool`: name -> (dtype, row shape, kept in checkpoints).
_COLUMNS: dict[str, tuple[type, tuple[int, ...], bool]] = {
    f.name: (f.metadata["dtype"], f.metadata["row_shape"], f.metadata["saved"])
    for f in fields(_Pool)
    if "dtype" in f.metadata
}


class Tracker:
    """Multi-object tracker over 3D boxes (one instance per site; state bounded; IDs never reused).

    Per step: optional NMS of the detections; prediction of every track to the frame's timestamp; stage 1
    (geometric + appearance affinity of live tracks against all detections, gated Hungarian); stage 2 (unmatched
    detections against tracks in memory, by feature similarity or, without features, by a gated distance);
    filter update and LPF score smoothing of the matched tracks; CDD score decay, retirement to memory and deletion
    of the unmatched ones; births from the remaining detections.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self._filter = make_filter(self.config.filter)
        self._affinity = get_affinity(self.config.association.metric)
        self._pool = _Pool.empty()
        self._next_id = 1
        self._stamp_ns: int | None = None
        self._input_boxes: FloatArray = np.zeros((0, 7))
        self._input_shift: FloatArray = np.zeros((0, 2))

    # ------------------------------------------------------------------ public API
    @property
    def stamp_ns(self) -> int | None:
        """Timestamp of the last processed frame (None before the first)."""
        return self._stamp_ns

    @property
    def num_live(self) -> int:
        """Tracks in the live pool."""
        return int(np.count_nonzero(~self._pool.in_memory))

    @property
    def num_memory(self) -> int:
        """Tracks parked in memory."""
        return int(np.count_nonzero(self._pool.in_memory))

    def velocity_near(self, xy_m: npt.ArrayLike, max_distance_m: float = 1.0, min_hits: int = 2) -> FloatArray:
        """Velocity (m/s) of the nearest live track with at least ``min_hits`` hits within ``max_distance_m`` of
        each point (its last estimated position), zero where there is none: a motion estimate for boxes that are
        not associated yet (the fusion uses it to bring two sensors' boxes of one walker to a common time)."""
        q = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        out = np.zeros((q.shape[0], 2))
        pool = self._pool
        ok = np.nonzero(~pool.in_memory & (pool.hits >= min_hits))[0]
        if q.shape[0] == 0 or ok.size == 0:
            return out
        d = np.hypot(q[:, None, 0] - pool.fs.x[ok, 0][None, :], q[:, None, 1] - pool.fs.x[ok, 1][None, :])
        j = np.argmin(d, axis=1)
        near = d[np.arange(q.shape[0]), j] <= max_distance_m
        out[near] = pool.fs.x[ok[j[near]]][:, [IVX, IVY]]
        return out

    def step(
        self, stamp_ns: int, detections: Detections | None = None, ego_xy_m: npt.ArrayLike | None = None
    ) -> list[TrackOutput]:
        """Process one frame of detections.

        Args:
            stamp_ns: frame time, integer nanoseconds; must not go back in time.
            detections: the frame's detections (None: an empty step). Used: ``boxes`` (M, 7) ``(x, y, z, l, w,
                h, yaw)`` in the site frame, ``scores`` (M,) probabilities in [0, 1], optional ``features`` (M, D)
                appearance embeddings (D fixed per tracker instance) and optional ``times_ns`` (M,), the time each
                detection was seen (a spinning sensor sees a person when its sweep passes, up to a rotation after
                the frame stamp). A track is compared with a detection at the detection's time (moved by its
                velocity) and updated with the detection moved back to ``stamp_ns``, so boxes of one walker seen
                at different moments agree. Without ``times_ns`` all are at ``stamp_ns``.
            ego_xy_m: optional (2,) ego / sensor position for the distance decay (else the configured default).

        Returns:
            The live tracks (candidate, active and lost), in ID order.

        Raises:
            StaleFrameError: ``stamp_ns`` is older than the previous frame.
            ValueError: malformed inputs.
        """
        b, s, f, ego = self._validate(detections, ego_xy_m)
        stamp_ns = int(stamp_ns)
        det_dt: FloatArray = np.zeros(b.shape[0])
        if detections is not None and detections.times_ns is not None:
            ds = detections.times_ns.astype(np.int64, copy=False)
            det_dt = np.asarray((ds - stamp_ns) * 1e-9, dtype=np.float64)
            if np.any(np.abs(det_dt) > _MAX_DET_DT_S):
                raise ValueError(f"detection times must lie within {_MAX_DET_DT_S} s of stamp_ns")
        if self._stamp_ns is not None and stamp_ns < self._stamp_ns:
            raise StaleFrameError(f"frame at {stamp_ns} ns is older than the tracker time {self._stamp_ns} ns")
        dt_s = 0.0 if self._stamp_ns is None else (stamp_ns - self._stamp_ns) * 1e-9
        self._stamp_ns = stamp_ns

        det_index = np.arange(b.shape[0])
        self._input_boxes = b
        self._input_shift = np.zeros((b.shape[0], 2))
        nms_thr = self.config.nms_iou_threshold
        if nms_thr is not None and b.shape[0] > 1:
            keep = np.sort(nms_bev(b, s, nms_thr))
            b, s, det_index, det_dt = b[keep], s[keep], det_index[keep], det_dt[keep]
            f = None if f is None else f[keep]

        self._predict(dt_s, stamp_ns)
        track_det = np.full(len(self._pool), -1, dtype=np.int64)
        det_used = np.zeros(b.shape[0], dtype=bool)
        self._stage1(b, f, stamp_ns, track_det, det_used, det_dt)
        if self.config.association.stage2_enabled:
            self._stage2(b, f, stamp_ns, track_det, det_used)
        self._update_matched(b, s, f, stamp_ns, track_det, det_index, det_dt)
        self._age_unmatched(dt_s, stamp_ns, ego)
        self._birth(b, s, f, stamp_ns, det_used, det_index)
        self._enforce_caps()
        return self._outputs(stamp_ns)

    # ------------------------------------------------------------------ steps
    def _validate(
        self, detections: Detections | None, ego_xy_m: npt.ArrayLike | None
    ) -> tuple[FloatArray, FloatArray, FloatArray | None, FloatArray]:
        if detections is None:
            b, s, f = np.zeros((0, 7)), np.zeros(0), None
        else:
            detections.check_values(positive_sizes=True)
            b = detections.boxes.astype(np.float64, copy=False)
            s = detections.scores.astype(np.float64, copy=False)
            f = None if detections.features is None else detections.features.astype(np.float64, copy=False)
        if f is not None and self._pool.feature is not None and f.shape[1] != self._pool.feature.shape[1]:
            raise ValueError(f"feature dimension {f.shape[1]} != {self._pool.feature.shape[1]} seen before")
        ego = np.asarray(self.config.ego_xy_m if ego_xy_m is None else ego_xy_m, dtype=np.float64).reshape(-1)
        if ego.shape != (2,):
            raise ValueError(f"ego_xy_m must have shape (2,), got {ego.shape}")
        return b, s, f, ego

    def _since_update_s(self, stamp_ns: int) -> FloatArray:
        return np.asarray((stamp_ns - self._pool.updated_ns) * 1e-9, dtype=np.float64)

    def _predict(self, dt_s: float, stamp_ns: int) -> None:
        pool = self._pool
        if len(pool) == 0 or dt_s <= 0:
            return
        pool.fs = self._filter.predict(pool.fs, dt_s)
        # Tracks unseen for long stop moving: extrapolating a stale velocity only spreads them out.
        stale = self._since_update_s(stamp_ns) > self.config.association.memory_predict_max_s
        if np.any(stale):
            motion = np.array([IVX, IVY, IAX, IAY], dtype=np.int64)
            pool.fs.x[np.ix_(np.nonzero(stale)[0], motion)] = 0.0

    def _stage1(
        self,
        b: FloatArray,
        f: FloatArray | None,
        stamp_ns: int,
        track_det: IntArray,
        det_used: BoolArray,
        det_dt: FloatArray,
    ) -> None:
        ac = self.config.association
        pool = self._pool
        live = np.nonzero(~pool.in_memory)[0]
        if live.size == 0 or b.shape[0] == 0:
            return
        pred = states_to_boxes(pool.fs.x[live])
        gate = np.full(live.size, ac.gate_m)
        if ac.gate_sigma > 0:
            pxy = pool.fs.p[live][:, :2, :2] + pool.fs.r[live][:, :2, :2]
            tr = pxy[:, 0, 0] + pxy[:, 1, 1]
            det = pxy[:, 0, 0] * pxy[:, 1, 1] - pxy[:, 0, 1] ** 2
            lam_max = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
            gate = np.maximum(gate, ac.gate_sigma * np.sqrt(lam_max))
        gate = gate + ac.gate_growth_mps * self._since_update_s(stamp_ns)[live]
        vel = pool.fs.x[live][:, [IVX, IVY]]
        reach = np.hypot(vel[:, 0], vel[:, 1]) * float(np.max(np.abs(det_dt), initial=0.0))
        ti, di, _ = gated_pairs(pred[:, :2], b[:, :2], gate + reach)
        if ti.size == 0:
            return
        pred_at = pred[ti]
        if np.any(det_dt != 0.0):
            # Each prediction moved to the time its detection was seen, then gated again at the true gate.
            pred_at[:, :2] += vel[ti] * det_dt[di, None]
            near = np.hypot(*(pred_at[:, :2] - b[di, :2]).T) <= gate[ti]
            ti, di, pred_at = ti[near], di[near], pred_at[near]
            if ti.size == 0:
                return
        aff = self._affinity(pred_at, b[di])
        if f is not None and pool.feature is not None:
            fs = feature_similarity(pool.feature[live[ti]], f[di])
            aff = ac.omega_affinity * aff + (1 - ac.omega_affinity) * fs
        card = ac.assignment == "max_cardinality"
        thr: float | FloatArray = ac.stage1_min_affinity
        if ac.stage1_min_affinity_relax_per_s > 0:
            late_s = np.maximum(self._since_update_s(stamp_ns)[live][ti] - _REFERENCE_DT_S, 0.0)
            thr = ac.stage1_min_affinity - ac.stage1_min_affinity_relax_per_s * late_s
        thr_pair = np.broadcast_to(np.asarray(thr, dtype=np.float64), aff.shape)
        if ac.priority_min_hits > 1:
            # Established tracks choose first; younger tracks (often duplicates) take what is left.
            senior = pool.hits[live] >= ac.priority_min_hits
            first = senior[ti]
            rows, cols = assign(live.size, b.shape[0], ti[first], di[first], aff[first], thr_pair[first], card)
            taken_r = np.zeros(live.size, dtype=bool)
            taken_c = np.zeros(b.shape[0], dtype=bool)
            taken_r[rows] = True
            taken_c[cols] = True
            rest = ~first & ~taken_r[ti] & ~taken_c[di]
            r2, c2 = assign(live.size, b.shape[0], ti[rest], di[rest], aff[rest], thr_pair[rest], card)
            rows, cols = np.concatenate([rows, r2]), np.concatenate([cols, c2])
        else:
            rows, cols = assign(live.size, b.shape[0], ti, di, aff, thr_pair, card)
        track_det[live[rows]] = cols
        det_used[cols] = True

    def _stage2(
        self, b: FloatArray, f: FloatArray | None, stamp_ns: int, track_det: IntArray, det_used: BoolArray
    ) -> None:
        ac = self.config.association
        pool = self._pool
        mem = np.nonzero(pool.in_memory)[0]
        free = np.nonzero(~det_used)[0]
        if mem.size == 0 or free.size == 0:
            return
        pred_xy = pool.fs.x[mem][:, :2]
        gate = ac.memory_gate_m + ac.memory_gate_growth_mps * self._since_update_s(stamp_ns)[mem]
        ti, di, dist = gated_pairs(pred_xy, b[free, :2], gate)
        if ti.size == 0:
            return
        if f is not None and pool.feature is not None:
            aff = feature_similarity(pool.feature[mem[ti]], f[free[di]])
            min_aff = ac.stage2_min_similarity
        elif ac.stage2_geometric_fallback:
            # Geometric fallback without appearance: nearest in the (time-growing) gate wins.
            aff = 1.0 - dist / gate[ti]
            min_aff = 0.0
        else:
            return
        rows, cols = assign(mem.size, free.size, ti, di, aff, min_aff, ac.assignment == "max_cardinality")
        track_det[mem[rows]] = free[cols]
        det_used[free[cols]] = True

    def _update_matched(
        self,
        b: FloatArray,
        s: FloatArray,
        f: FloatArray | None,
        stamp_ns: int,
        track_det: IntArray,
        det_index: IntArray,
        det_dt: FloatArray,
    ) -> None:
        pool = self._pool
        pool.det[:] = -1
        ti = np.nonzero(track_det >= 0)[0]
        if ti.size == 0:
            return
        di = track_det[ti]
        z = boxes_to_measurements(b[di])
        # A detection seen dt after the frame stamp is moved back by the track's velocity.
        shift = -pool.fs.x[ti][:, [IVX, IVY]] * det_dt[di, None]
        z[:, :2] += shift
        self._input_shift[det_index[di]] = shift
        z[:, 3] = correct_yaw(z[:, 3], pool.fs.x[ti, ITH])
        sub = FilterState(pool.fs.x[ti], pool.fs.p[ti], pool.fs.r[ti])
        upd = self._filter.update(sub, z, s[di])
        pool.fs.x[ti], pool.fs.p[ti], pool.fs.r[ti] = upd.x, upd.p, upd.r
        w = self.config.life.omega_lpf
        prior = np.where(pool.in_memory[ti], pool.score_at_update[ti], pool.score[ti])
        new_score = w * prior + (1 - w) * s[di]
        pool.score[ti] = new_score
        pool.score_at_update[ti] = new_score
        pool.hits[ti] += 1
        pool.det[ti] = det_index[di]
        pool.updated_ns[ti] = stamp_ns
        pool.in_memory[ti] = False
        if f is not None:
            if pool.feature is None:
                pool.feature = np.zeros((len(pool), f.shape[1]))
            mom = self.config.association.feature_momentum
            fn = f[di] / np.maximum(np.linalg.norm(f[di], axis=1, keepdims=True), 1e-12)
            old = pool.feature[ti]
            fresh = np.linalg.norm(old, axis=1) < 1e-12
            mixed = np.where(fresh[:, None], fn, mom * old + (1 - mom) * fn)
            pool.feature[ti] = mixed / np.maximum(np.linalg.norm(mixed, axis=1, keepdims=True), 1e-12)
        life = self.config.life
        pool.ever_active[ti] |= (new_score >= life.f1_threshold) & (pool.hits[ti] >= life.min_hits_active)

    def _age_unmatched(self, dt_s: float, stamp_ns: int, ego: FloatArray) -> None:
        life = self.config.life
        pool = self._pool
        unmatched = (pool.det < 0) & ~pool.in_memory
        if dt_s > 0 and np.any(unmatched):
            xy = pool.fs.x[unmatched, :2]
            cdd = np.hypot(xy[:, 0] - ego[0], xy[:, 1] - ego[1]) / life.max_range_m
            pool.score[unmatched] -= (life.decay_per_frame + life.cdd_weight * cdd) * (dt_s / _REFERENCE_DT_S)
        since = self._since_update_s(stamp_ns)
        leaving = unmatched & ((pool.score < life.death_threshold) | (since > life.max_coast_s))
        if life.death_on_match != "off":
            weak = (pool.det >= 0) & ~pool.in_memory & (pool.score < life.death_threshold)
            leaving |= weak & (~pool.ever_active if life.death_on_match == "candidates" else True)
        memorise = leaving & life.memory_enabled & (pool.hits >= life.memory_min_hits) & pool.ever_active
        pool.in_memory |= memorise
        expired = pool.in_memory & (since > life.memory_max_s)
        drop = (leaving & ~memorise) | expired
        if np.any(drop):
            self._pool = pool.select(~drop)

    def _birth(
        self,
        b: FloatArray,
        s: FloatArray,
        f: FloatArray | None,
        stamp_ns: int,
        det_used: BoolArray,
        det_index: IntArray,
    ) -> None:
        life = self.config.life
        free_idx = np.nonzero(~det_used & (s >= life.birth_min_score))[0]
        if free_idx.size == 0:
            return
        b, s = b[free_idx], s[free_idx]
        k = b.shape[0]
        fs = self._filter.initiate(boxes_to_measurements(b))
        fc = self.config.filter
        if fc.init_velocity == "scene_median" and len(self._pool):
            est = ~self._pool.in_memory & (self._pool.hits >= fc.init_velocity_min_hits)
            if np.any(est):
                fs.x[:, [IVX, IVY]] = np.median(self._pool.fs.x[est][:, [IVX, IVY]], axis=0)
        ids = np.arange(self._next_id, self._next_id + k, dtype=np.int64)
        self._next_id += k
        feat: FloatArray | None = None
        if f is not None:
            fo = f[free_idx]
            feat = fo / np.maximum(np.linalg.norm(fo, axis=1, keepdims=True), 1e-12)
        elif self._pool.feature is not None:
            feat = np.zeros((k, self._pool.feature.shape[1]))
        new = _Pool(
            ids=ids,
            x=fs.x,
            p=fs.p,
            r=fs.r,
            score=s.copy(),
            score_at_update=s.copy(),
            hits=np.ones(k, dtype=np.int64),
            born_ns=np.full(k, stamp_ns, dtype=np.int64),
            updated_ns=np.full(k, stamp_ns, dtype=np.int64),
            ever_active=(s >= life.f1_threshold) & (life.min_hits_active <= 1),
            in_memory=np.zeros(k, dtype=bool),
            feature=feat,
            det=det_index[free_idx].astype(np.int64),
        )
        if self._pool.feature is None and feat is not None and len(self._pool):
            self._pool.feature = np.zeros((len(self._pool), feat.shape[1]))
        self._pool = self._pool.extend(new)

    def _enforce_caps(self) -> None:
        life = self.config.life
        pool = self._pool
        drop = np.zeros(len(pool), dtype=bool)
        mem = np.nonzero(pool.in_memory)[0]
        if mem.size > life.memory_max_tracks:
            oldest = mem[np.argsort(pool.updated_ns[mem], kind="stable")]
            drop[oldest[: mem.size - life.memory_max_tracks]] = True
        live = np.nonzero(~pool.in_memory)[0]
        if live.size > life.max_live_tracks:
            weakest = live[np.argsort(pool.score[live], kind="stable")]
            drop[weakest[: live.size - life.max_live_tracks]] = True
        if np.any(drop):
            self._pool = pool.select(~drop)

    def _states(self, stamp_ns: int) -> list[TrackStateName]:
        life = self.config.life
        pool = self._pool
        since = self._since_update_s(stamp_ns)
        active = (
            ~pool.in_memory
            & (pool.score >= life.f1_threshold)
            & (pool.hits >= life.min_hits_active)
            & (since <= life.active_coast_s + 1e-9)
        )
        coasting = active & (since > 1e-9)
        thr = life.coast_overlap_iou
        if thr < 1.0 and np.any(coasting):
            updated = ~pool.in_memory & (since <= 1e-9)
            ci, ui = np.nonzero(coasting)[0], np.nonzero(updated)[0]
            if ui.size:
                boxes = states_to_boxes(pool.fs.x)
                ti, di, _ = gated_pairs(boxes[ci, :2], boxes[ui, :2], np.full(ci.size, 2.0))
                if ti.size:
                    ov = bev_iou(boxes[ci[ti]], boxes[ui[di]])
                    hidden = np.unique(ci[ti[ov > thr]])
                    active[hidden] = False
        lost = pool.in_memory | (~active & pool.ever_active & (since > 1e-9))
        out: list[TrackStateName] = []
        for a, lo in zip(active.tolist(), lost.tolist(), strict=True):
            out.append("active" if a else ("lost" if lo else "candidate"))
        return out

    def _outputs(self, stamp_ns: int) -> list[TrackOutput]:
        pool = self._pool
        states = self._states(stamp_ns)
        boxes = states_to_boxes(pool.fs.x)
        upd = pool.det >= 0
        if self.config.publish_box == "detection":
            boxes[upd] = self._input_boxes[pool.det[upd]]
            boxes[upd, :2] += self._input_shift[pool.det[upd]]
            boxes[upd, 6] = wrap_pi(boxes[upd, 6])
        elif self.config.publish_box == "detection_position":
            boxes[upd, :2] = self._input_boxes[pool.det[upd], :2] + self._input_shift[pool.det[upd]]
        since = self._since_update_s(stamp_ns)
        age = (stamp_ns - pool.born_ns) * 1e-9
        life = self.config.life
        k = life.score_hits_scale
        hit_factor = 1.0 - np.exp(-pool.hits / k) if k > 0 else np.ones(len(pool))
        if life.coast_score == "last_update":
            base = pool.score_at_update
        elif life.coast_score == "blend":
            base = life.coast_score_blend * pool.score_at_update + (1.0 - life.coast_score_blend) * pool.score
        else:
            base = pool.score
        score = np.clip(base * hit_factor, 0.0, 1.0)
        live = np.nonzero(~pool.in_memory)[0]
        # Convert once to python values (per-element numpy scalars are slow in a crowd).
        ids_l, det_l, hits_l = pool.ids[live].tolist(), pool.det[live].tolist(), pool.hits[live].tolist()
        box_l = boxes[live].tolist()
        vel_l = pool.fs.x[live][:, [IVX, IVY]].tolist()
        acc_l = pool.fs.x[live][:, [IAX, IAY]].tolist()
        score_l, age_l, since_l = score[live].tolist(), age[live].tolist(), since[live].tolist()
        outs: list[TrackOutput] = []
        for j, i in enumerate(live.tolist()):
            d = det_l[j]
            outs.append(
                TrackOutput(
                    id=ids_l[j],
                    state=states[i],
                    box=tuple(box_l[j]),
                    velocity_mps=(vel_l[j][0], vel_l[j][1]),
                    acceleration_mps2=(acc_l[j][0], acc_l[j][1]),
                    score=score_l[j],
                    age_s=age_l[j],
                    hits=hits_l[j],
                    since_update_s=since_l[j],
                    detection_index=None if d < 0 else d,
                )
            )
        return outs

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The full tracker state as plain python / numpy values (versioned)."""
        return {
            "version": STATE_DICT_VERSION,
            "config": self.config.model_dump(mode="json"),
            "next_id": self._next_id,
            "stamp_ns": self._stamp_ns,
            **self._pool.state(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Tracker:
        """Rebuild a tracker from :meth:`state_dict` output; raises ``ValueError`` on a bad or newer version."""
        version = state.get("version")
        if version != STATE_DICT_VERSION:
            raise ValueError(f"unsupported tracker state version {version!r} (expected {STATE_DICT_VERSION})")
        try:
            tr = cls(TrackerConfig.model_validate(state["config"]))
            pool = _Pool.from_state(state)
            next_id = int(state["next_id"])
            if len(pool) and next_id <= int(pool.ids.max()):
                raise ValueError("next_id must exceed every track id")
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed tracker state: {exc}") from exc
        tr._pool = pool
        tr._next_id = next_id
        tr._stamp_ns = None if state["stamp_ns"] is None else int(state["stamp_ns"])
        return tr
