"""Background model for static sensors: learned voxel occupancy in the site frame.

Life cycle:

1. **Learning** (``learning_s`` of frames from the first frame): every voxel counts the frames in which it holds a
   point; at the end, voxels hit in at least ``learn_min_fraction`` of the frames are background. Keep the area clear
   of people who stand still during this period (or call :meth:`BackgroundModel.relearn` afterwards).
2. **Continuous update**: every ``update_interval_s`` each voxel's long-term occupancy (an exponential average with
   time constant ``update_tau_s``) moves towards its hit fraction over the interval. A voxel joins the background
   only when that average exceeds ``add_threshold`` (minutes of uninterrupted occupancy) and leaves it when the
   average falls below ``remove_threshold``. Voxels inside confirmed foreground clusters (a person, even one standing
   still for many minutes) and the voxels in their shadow (seen from the sensor) are frozen: they are not updated at
   all while the person is there, so a person is never absorbed and the wall behind them is never forgotten.
3. **Persistence**: the state is saved to an ``.npz`` file (atomically) at the end of learning and every
   ``save_interval_s`` by the process's state writer thread (:data:`shared.atomic.STATE_WRITER`; the frame loop does
   not wait for the compression and the disk), and on close (waiting for it), and loaded at start when its
   geometry matches, so a restart does not relearn.

The voxel grid is dense and bounded: a square of ``2 * range_m`` around the sensor, from ``z_min_m`` to ``z_max_m``.
"""

from __future__ import annotations

import json
import logging
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from shared.atomic import STATE_WRITER

F32 = npt.NDArray[np.float32]
BoolArray = npt.NDArray[np.bool_]

LOG = logging.getLogger(__name__)
_STATE_VERSION = 1
_EMA_FLOOR = 1e-3  # long-term occupancy below this is zero (keeps the update sparse)


class SaveSchedule:
    """When a learned state is written: at once when forced (the end of learning), otherwise every ``interval_s``
    of frame time.

    The periodic saves of one state are staggered by ``key`` (the state file's path): the first comes
    ``interval_s * (1 - u)`` after the first frame offered (which is not saved) or after a forced save, with ``u`` in
    [0, 1) from the key's CRC-32, and every ``interval_s`` after it. Sensors that start or end learning together
    (phase-locked sensors of one site do both at the same frame) then save at different moments instead of all in
    one frame period: a save costs each sensor a copy of its state and 21-29 ms of the writer's compression, sixteen
    of them (eight voxel and eight range-image states) in one period at K = 8 (docs/capacity.md).

    Args:
        interval_s: the saving period, seconds.
        key: what staggers the saves (same key, same moments); "" gives ``u`` = 0.
    """

    def __init__(self, interval_s: float, key: str = "") -> None:
        self.interval_s = interval_s
        self.stagger = (zlib.crc32(key.encode()) / 2**32) if key else 0.0
        """The fraction ``u`` of an interval by which this state's periodic saves come early, 0-1."""
        self._last_ns: int | None = None

    def _anchor(self, stamp_ns: int) -> None:
        self._last_ns = stamp_ns - int(self.stagger * self.interval_s * 1e9)

    def due(self, stamp_ns: int, force: bool = False) -> bool:
        """True when the state should be written now (then call :meth:`saved`)."""
        if force:
            return True
        if self._last_ns is None:
            self._anchor(stamp_ns)
            return False
        return (stamp_ns - self._last_ns) * 1e-9 >= self.interval_s

    def saved(self, stamp_ns: int, forced: bool = False) -> None:
        """The state was written at frame time ``stamp_ns`` (``forced``: out of the periodic rhythm)."""
        if forced:
            self._anchor(stamp_ns)
        else:
            self._last_ns = stamp_ns

    def offer(self, stamp_ns: int, submit: Callable[[], None], force: bool = False) -> None:
        """Call ``submit`` (which hands the state to :data:`~shared.atomic.STATE_WRITER`, so the frame loop does
        not wait for the disk) when a save is due at frame time ``stamp_ns``, and note it."""
        if self.due(stamp_ns, force):
            submit()
            self.saved(stamp_ns, forced=force)


def save_and_wait(submit: Callable[[], None]) -> None:
    """Hand a state to the state writer with ``submit`` and wait until it is on disk (a failed write is logged and
    counted, see :class:`~shared.atomic.StateWriter`)."""
    submit()
    STATE_WRITER.flush()


class BackgroundConfig(BaseModel):
    """Options of the static-sensor background model."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="Use the background model (only ever for a sensor that does not move).")
    voxel_m: float = Field(0.15, gt=0.02, le=1.0, description="Voxel edge length, metres.")
    range_m: float = Field(
        25.0, gt=1.0, le=200.0, description="Half side of the square modelled around the sensor, metres."
    )
    z_min_m: float = Field(-0.3, ge=-10.0, le=10.0, description="Lowest modelled site height, metres.")
    z_max_m: float = Field(3.0, ge=-10.0, le=20.0, description="Highest modelled site height, metres.")
    max_voxels: int = Field(
        20_000_000, ge=1000, description="Cap on the voxel count (memory bound); a larger grid is a config error."
    )
    learning_s: float = Field(30.0, gt=0.0, le=86400.0, description="Length of the learning period, seconds.")
    learn_min_fraction: float = Field(
        0.65,
        gt=0.0,
        le=1.0,
        description="Fraction of learning frames a voxel must be hit in to be background (high enough that a "
        "person standing for part of the learning period is not learned; see docs/scenes.md).",
    )
    update_interval_s: float = Field(1.0, gt=0.0, le=3600.0, description="Period of the continuous update, seconds.")
    update_tau_s: float = Field(
        600.0, gt=0.0, description="Time constant of the long-term occupancy average, seconds (minutes by design)."
    )
    add_threshold: float = Field(
        0.8, gt=0.0, le=1.0, description="Long-term occupancy above which a voxel joins the background (0..1)."
    )
    remove_threshold: float = Field(
        0.02, ge=0.0, lt=1.0, description="Long-term occupancy below which a voxel leaves the background (0..1)."
    )
    dilate_voxels: int = Field(
        1, ge=0, le=3, description="Background grown by this many voxels when testing points (sensor noise)."
    )
    protect_score: float = Field(
        0.3,
        ge=0.0,
        le=1.0,
        description="Clusters scored at least this are confirmed foreground: their voxels and shadow are frozen.",
    )
    protect_margin_m: float = Field(
        0.3, ge=0.0, le=2.0, description="Margin around a confirmed box whose voxels are frozen too, metres."
    )
    path: str | None = Field(
        None, description="File (.npz) the state is saved to and loaded from; None keeps it in memory only."
    )
    save_interval_s: float = Field(60.0, gt=0.0, description="Period of saving the state to `path`, seconds.")


def _dilate(mask: BoolArray, steps: int) -> BoolArray:
    """Box dilation by ``steps`` voxels along every axis (separable shifts; cheap on large grids)."""
    out = mask.copy()
    for _ in range(steps):
        for axis in range(out.ndim):
            grown = out.copy()
            lo = [slice(None)] * out.ndim
            hi = [slice(None)] * out.ndim
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
            out = grown
    return out


class BackgroundModel:
    """Voxel background of one static sensor (see the module notes for the life cycle).

    Args:
        config: the model options.
        sensor_xy_m: the sensor position in the site frame (the grid is centred on it), metres.
    """

    def __init__(self, config: BackgroundConfig, sensor_xy_m: tuple[float, float]) -> None:
        if config.z_max_m <= config.z_min_m:
            raise ValueError(f"z_max_m ({config.z_max_m}) must exceed z_min_m ({config.z_min_m})")
        if config.remove_threshold >= config.add_threshold:
            raise ValueError("remove_threshold must be below add_threshold")
        self.config = config
        v = config.voxel_m
        n_xy = int(np.ceil(2.0 * config.range_m / v))
        n_z = int(np.ceil((config.z_max_m - config.z_min_m) / v))
        if n_xy * n_xy * n_z > config.max_voxels:
            raise ValueError(
                f"background grid of {n_xy}x{n_xy}x{n_z} voxels exceeds max_voxels={config.max_voxels}; "
                "raise voxel_m or lower range_m"
            )
        self.shape = (n_xy, n_xy, n_z)
        self.origin_m = np.array(
            [sensor_xy_m[0] - config.range_m, sensor_xy_m[1] - config.range_m, config.z_min_m], dtype=np.float32
        )
        self.sensor_xy_m = np.array(sensor_xy_m, dtype=np.float64)
        cx = (np.arange(n_xy) + 0.5) * v + self.origin_m[0] - self.sensor_xy_m[0]
        cy = (np.arange(n_xy) + 0.5) * v + self.origin_m[1] - self.sensor_xy_m[1]
        self._col_range_m = np.hypot(cx[:, None], cy[None, :]).astype(np.float32)
        # Columns by azimuth bin (0.5 deg) for the shadow test of confirmed boxes.
        self._bin_rad = float(np.deg2rad(0.5))
        n_bins = int(np.ceil(2.0 * np.pi / self._bin_rad))
        azimuth = np.arctan2(cy[None, :], cx[:, None])
        self._col_bin = (np.floor((azimuth + np.pi) / self._bin_rad).astype(np.int64)) % n_bins
        self._shadow_start = np.zeros(n_bins, dtype=np.float32)
        self._reset()
        self._saves = SaveSchedule(self.config.save_interval_s, str(config.path or ""))
        if config.path is not None:
            self._load(Path(config.path))

    # -- state -------------------------------------------------------------------------------------------------
    def _reset(self) -> None:
        self.learned = False
        self._learn_start_ns: int | None = None
        self._learn_frames = 0
        self._hits = np.zeros(self.shape, dtype=np.uint16)  # learning: frames hit; update: frames hit this interval
        self._frozen_cols = np.zeros(self.shape[:2], dtype=np.bool_)
        self._interval_start_ns: int | None = None
        self._interval_frames = 0
        self.ema = np.zeros(self.shape, dtype=np.float32)
        self.background = np.zeros(self.shape, dtype=np.bool_)
        self._test_mask = self.background

    def relearn(self) -> None:
        """Forget the background and start a new learning period at the next frame."""
        LOG.info("background relearn requested")
        self._reset()

    @property
    def background_voxels(self) -> int:
        """How many voxels are background now."""
        return int(self.background.sum())

    # -- per frame ---------------------------------------------------------------------------------------------
    def voxel_index(self, xyz: F32) -> tuple[npt.NDArray[np.int64], BoolArray]:
        """Flat voxel index of each ``(N, 3)`` site point and whether it lies inside the grid."""
        rel = (xyz - self.origin_m) / self.config.voxel_m
        ijk = np.floor(rel).astype(np.int64)
        nx, ny, nz = self.shape
        inside = ((ijk[:, 0] >= 0) & (ijk[:, 0] < nx) & (ijk[:, 1] >= 0) & (ijk[:, 1] < ny) & (ijk[:, 2] >= 0)) & (
            ijk[:, 2] < nz
        )
        flat = np.where(inside, (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2], 0)
        return flat, inside

    def foreground_mask(self, xyz: F32, index: tuple[npt.NDArray[np.int64], BoolArray] | None = None) -> BoolArray:
        """True for the ``(N, 3)`` site points that are not background (all of them while learning).

        ``index`` is :meth:`voxel_index` of ``xyz`` when the caller has it already.
        """
        if not self.learned:
            return np.ones(len(xyz), dtype=np.bool_)
        flat, inside = self.voxel_index(xyz) if index is None else index
        bg = self._test_mask.reshape(-1)[flat] & inside
        return ~bg

    def observe(self, xyz: F32, stamp_ns: int, index: tuple[npt.NDArray[np.int64], BoolArray] | None = None) -> None:
        """Count the voxels hit by this frame's ``(N, 3)`` site points (call once per frame, before freezing).

        ``index`` is :meth:`voxel_index` of ``xyz`` when the caller has it already.
        """
        flat, inside = self.voxel_index(xyz) if index is None else index
        hits = self._hits.reshape(-1)
        idx = flat[inside]
        if not self.learned:
            if self._learn_start_ns is None or stamp_ns < self._learn_start_ns:  # first frame, or the clock went back
                self._learn_start_ns = stamp_ns
            hits[idx] = np.minimum(hits[idx], np.uint16(65534)) + np.uint16(1)
            self._learn_frames += 1
            if (stamp_ns - self._learn_start_ns) * 1e-9 >= self.config.learning_s and self._learn_frames >= 2:
                self._finish_learning(stamp_ns)
            return
        if self._interval_start_ns is None or stamp_ns < self._interval_start_ns:
            self._interval_start_ns = stamp_ns
        hits[idx] = np.minimum(hits[idx], np.uint16(65534)) + np.uint16(1)
        self._interval_frames += 1
        elapsed_s = (stamp_ns - self._interval_start_ns) * 1e-9
        if elapsed_s >= self.config.update_interval_s:
            # A gap without frames (sensor off, worker paused) is no evidence: count at most two intervals.
            self._update(min(elapsed_s, 2.0 * self.config.update_interval_s))
            self._interval_start_ns = stamp_ns
        self._maybe_save(stamp_ns)

    def freeze_boxes(self, boxes: F32) -> None:
        """Freeze (exclude from this interval's update) the voxel columns of confirmed ``(K, 7)`` boxes and of
        their shadow seen from the sensor."""
        if not self.learned or len(boxes) == 0:
            return
        v = self.config.voxel_m
        margin = self.config.protect_margin_m
        nx, ny, _ = self.shape
        n_bins = self._shadow_start.shape[0]
        shadow_start = np.full(n_bins, np.inf, dtype=np.float32)
        for box in boxes:
            x, y, _z, length, width, _h, _yaw = (float(b) for b in box)
            radius = 0.5 * float(np.hypot(length, width)) + margin
            i0 = max(int(np.floor((x - radius - self.origin_m[0]) / v)), 0)
            i1 = min(int(np.ceil((x + radius - self.origin_m[0]) / v)), nx)
            j0 = max(int(np.floor((y - radius - self.origin_m[1]) / v)), 0)
            j1 = min(int(np.ceil((y + radius - self.origin_m[1]) / v)), ny)
            if i0 < i1 and j0 < j1:
                self._frozen_cols[i0:i1, j0:j1] = True
            dx, dy = x - self.sensor_xy_m[0], y - self.sensor_xy_m[1]
            range_m = float(np.hypot(dx, dy))
            if range_m <= radius:
                continue
            half_rad = float(np.arcsin(min(radius / range_m, 1.0)))
            centre = float(np.arctan2(dy, dx))
            b0 = int(np.floor((centre - half_rad + np.pi) / self._bin_rad))
            b1 = int(np.floor((centre + half_rad + np.pi) / self._bin_rad))
            idx = np.arange(b0, b1 + 1) % n_bins
            shadow_start[idx] = np.minimum(shadow_start[idx], range_m - radius)
        if np.isfinite(shadow_start).any():
            self._frozen_cols |= self._col_range_m >= shadow_start[self._col_bin]

    # -- internals ---------------------------------------------------------------------------------------------
    def _finish_learning(self, stamp_ns: int) -> None:
        frac = self._hits.astype(np.float32) / float(max(self._learn_frames, 1))
        self.ema = frac
        self.background = frac >= self.config.learn_min_fraction
        self._refresh_test_mask()
        self.learned = True
        LOG.info("background learned: %d voxels over %d frames", self.background_voxels, self._learn_frames)
        self._hits[:] = 0
        self._frozen_cols[:] = False
        self._interval_start_ns = stamp_ns
        self._interval_frames = 0
        self._maybe_save(stamp_ns, force=True)

    def _update(self, elapsed_s: float) -> None:
        # Sparse: only voxels hit in this interval or with some long-term occupancy can change; the rest of the
        # grid (mostly empty space) is skipped, which keeps the update to a few milliseconds.
        cfg = self.config
        hits = self._hits.reshape(-1)
        ema = self.ema.reshape(-1)
        bg = self.background.reshape(-1)
        idx = np.flatnonzero((hits > 0) | (ema > 0.0))
        nz = self.shape[2]
        idx = idx[~self._frozen_cols.reshape(-1)[idx // nz]]
        if len(idx):
            frac = hits[idx].astype(np.float32) / float(max(self._interval_frames, 1))
            gain = np.float32(min(1.0, elapsed_s / cfg.update_tau_s))
            new = ema[idx] + (frac - ema[idx]) * gain
            new[new < _EMA_FLOOR] = 0.0
            ema[idx] = new
            add = idx[~bg[idx] & (new >= cfg.add_threshold)]
            remove = idx[bg[idx] & (new <= cfg.remove_threshold)]
            if len(add):
                bg[add] = True
                self._grow_test_mask(add)
            if len(remove):
                bg[remove] = False
                self._refresh_test_mask()
        self._hits[:] = 0
        self._frozen_cols[:] = False
        self._interval_frames = 0

    def _grow_test_mask(self, flat: npt.NDArray[np.int64]) -> None:
        """Add new background voxels (flat indices) and their dilation to the test mask, in place."""
        if self._test_mask is self.background:
            self._test_mask = self.background.copy()
        nx, ny, nz = self.shape
        i, rem = np.divmod(flat, ny * nz)
        j, k = np.divmod(rem, nz)
        d = self.config.dilate_voxels
        mask = self._test_mask
        for di in range(-d, d + 1):
            for dj in range(-d, d + 1):
                for dk in range(-d, d + 1):
                    ii, jj, kk = i + di, j + dj, k + dk
                    ok = (ii >= 0) & (ii < nx) & (jj >= 0) & (jj < ny) & (kk >= 0) & (kk < nz)
                    mask[ii[ok], jj[ok], kk[ok]] = True

    def _refresh_test_mask(self) -> None:
        self._test_mask = _dilate(self.background, self.config.dilate_voxels)

    def _meta(self) -> dict[str, object]:
        return {
            "version": _STATE_VERSION,
            "shape": list(self.shape),
            "origin_m": [float(o) for o in self.origin_m],
            "voxel_m": self.config.voxel_m,
        }

    def _maybe_save(self, stamp_ns: int, force: bool = False) -> None:
        if self.config.path is not None and self.learned:
            self._saves.offer(stamp_ns, self._submit, force)

    def _submit(self) -> None:
        if self.config.path is None or not self.learned:
            return
        STATE_WRITER.submit(
            Path(self.config.path),
            meta=np.array(json.dumps(self._meta())),
            ema=self.ema.astype(np.float16),
            background=np.packbits(self.background.reshape(-1)),
        )

    def save(self) -> None:
        """Write the learned state to ``config.path`` atomically and wait until it is on disk (no-op without a
        path or before learning; see :func:`save_and_wait`)."""
        save_and_wait(self._submit)

    def _load(self, path: Path) -> None:
        if not path.exists():
            return
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta != self._meta():
                    LOG.warning("background state %s has another geometry (%s); relearning", path, meta)
                    return
                n = int(np.prod(self.shape))
                self.ema = data["ema"].astype(np.float32).reshape(self.shape)
                self.background = np.unpackbits(data["background"])[:n].astype(bool).reshape(self.shape)
        except (OSError, ValueError, KeyError) as exc:
            LOG.warning("background state %s unreadable (%s); relearning", path, exc)
            self._reset()
            return
        self.learned = True
        self._refresh_test_mask()
        LOG.info("background loaded from %s: %d voxels", path, self.background_voxels)

    def close(self) -> None:
        """Persist the state (when a path is set)."""
        self.save()
