"""The range-image background of a static spinning sensor: the organised path of the geometric detector.

A spinning multi-channel LiDAR (the QT128: 128 channels) sees, per channel and azimuth, the same static surface in
every rotation. For a sensor that does not move, the background is therefore one range per (channel, azimuth bin)
cell, learned once; a return clearly nearer than its cell's background range is foreground, every other return
(walls, furniture, floor, anything behind them) is dropped before the site transform, the floor estimate and the
voxel background. Indoors that leaves a few thousand of the ~85,000 points of a dual-return frame.

Life cycle (times from the frame stamps):

1. **Learning** (``learning_s``, by default the voxel background's, from the first frame with channels): up to
   ``learn_samples`` frames, spread evenly over the period, give each cell its nearest return (none: infinitely
   far). The cell's background range is the
   ``learn_fraction`` quantile of those: in that share of the frames something was at or before it, so a person who
   stood in the cell for less than the rest of the period is not learned. The floor of the last learning frame is
   kept too (:class:`~services.detector.ground.GroundModel`): the floor of a static sensor does not move, and the
   floor points are background, so it could not be estimated from the foreground later.
2. **Removed objects**: every ``update_interval_s`` one frame is compared with the background; a cell whose nearest
   return lies clearly *beyond* its background range (a chair taken away) raises its long-term share (an exponential
   average, ``update_tau_s``). Above ``moved_threshold`` the cell stops dropping anything (its range becomes
   infinite) and its points go on to the voxel background (:mod:`services.detector.background`), which learns the
   new surface. Objects that arrive (nearer than the background) always go on to the voxel model, so the range test
   only ever drops returns at or beyond a surface that was there while it learned.
3. **Persistence**: next to the voxel state (``<path>.range.npz``), written atomically at the end of learning, every
   ``save_interval_s`` and on close, and loaded at start when its geometry (channels, bins, sensor pose) matches.

The caller keeps the unorganised path for frames without channels; this model only ever sees frames with them.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from services.detector.background import SaveSchedule, save_and_wait
from services.detector.ground import GroundModel
from shared.atomic import STATE_WRITER

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]

LOG = logging.getLogger(__name__)
_STATE_VERSION = 1


class RangeImageConfig(BaseModel):
    """Options of the range-image background (the organised path of a static sensor)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(
        True,
        description="Use the range image for frames that carry a channel per point, on a static sensor with the "
        "background on (other frames take the unorganised path).",
    )
    channels: int = Field(
        128, ge=1, le=1024, description="Channels of the sensor; points of a higher channel are never dropped."
    )
    azimuth_bins: int = Field(
        512,
        ge=16,
        le=8192,
        description="Azimuth bins per rotation (512: 0.7 deg wide on average, 0.45-0.9 deg; at least one QT128 "
        "column at 5-10 Hz in each).",
    )
    margin_m: float = Field(
        0.25,
        ge=0.0,
        le=3.0,
        description="A return is foreground only when nearer than its cell's background by this much, metres "
        "(about the voxel background's dilated voxel).",
    )
    margin_fraction: float = Field(
        0.01, ge=0.0, le=0.5, description="Further margin as a share of the background range (range noise)."
    )
    learning_s: float | None = Field(
        None, gt=0.0, le=86400.0, description="Length of the learning period, seconds (None: the voxel background's)."
    )
    learn_samples: int = Field(
        48,
        ge=2,
        le=1000,
        description="Frames sampled over the learning period (memory: 2 bytes x channels x bins each).",
    )
    learn_fraction: float | None = Field(
        None,
        gt=0.0,
        le=1.0,
        description="Share of the sampled frames in which a cell must have a return at or before its background "
        "range (None: the voxel background's learn_min_fraction).",
    )
    update_interval_s: float = Field(1.0, gt=0.0, le=3600.0, description="Period of the removed-object check, s.")
    update_tau_s: float = Field(
        600.0, gt=0.0, description="Time constant of the long-term share of frames beyond the background, seconds."
    )
    moved_threshold: float = Field(
        0.8, gt=0.0, le=1.0, description="Long-term share beyond the background above which a cell drops nothing."
    )
    path: str | None = Field(
        None, description="State file (.npz); None: beside the voxel background's file (in memory without one)."
    )
    save_interval_s: float = Field(60.0, gt=0.0, description="Period of saving the state to `path`, seconds.")


def higher_quantile(samples: list[npt.NDArray[np.floating]], q: float) -> F32:
    """Per cell, the ``q`` quantile of the samples (one array of cells each) by numpy's ``higher`` method (the
    ``ceil((n - 1) q)``-th smallest), float32; equal to ``np.quantile(np.stack(samples), q, axis=0,
    method="higher")``, at a third of its cost: the samples of a cell are laid side by side, so the selection runs
    along contiguous rows (95 -> 28 ms for 48 samples of a QT128's 65,536 cells)."""
    n = len(samples)
    k = min(max(int(np.ceil((n - 1) * q)), 0), n - 1)
    by_cell = np.stack(samples, axis=1).astype(np.float32)  # (cells, S), C order
    return np.partition(by_cell, k, axis=1)[:, k].copy()


class RangeImageBackground:
    """Learned background range per (channel, azimuth bin) of one static sensor (see the module notes).

    Args:
        config: the options.
        pose_key: the sensor pose the state belongs to (a loaded state with another pose is not used).
        learning_s: the learning period when ``config.learning_s`` is None, seconds.
        learn_fraction: the learning quantile when ``config.learn_fraction`` is None.
    """

    def __init__(
        self,
        config: RangeImageConfig,
        pose_key: tuple[float, ...],
        learning_s: float = 30.0,
        learn_fraction: float = 0.65,
    ) -> None:
        self.config = config
        self.learning_s = float(config.learning_s if config.learning_s is not None else learning_s)
        self.learn_fraction = float(config.learn_fraction if config.learn_fraction is not None else learn_fraction)
        if self.learning_s <= 0.0 or not 0.0 < self.learn_fraction <= 1.0:
            raise ValueError(f"learning_s ({self.learning_s}) and learn_fraction ({self.learn_fraction}) out of range")
        self.pose_key = tuple(round(float(v), 6) for v in pose_key)
        self.n_cells = config.channels * config.azimuth_bins
        self._reset()
        self._saves = SaveSchedule(config.save_interval_s, str(config.path or ""))
        if config.path is not None:
            self._load(Path(config.path))

    # -- state -------------------------------------------------------------------------------------------------
    def _reset(self) -> None:
        self.learned = False
        self.ground: GroundModel | None = None
        self.background_m = np.full(self.n_cells, np.inf, dtype=np.float32)
        self._moved = np.zeros(self.n_cells, dtype=np.float32)
        # The squared range under which a return is foreground, per cell (+1 cell for channels out of range).
        self._limit2 = np.full(self.n_cells + 1, np.inf, dtype=np.float32)
        self._samples: list[npt.NDArray[np.float16]] = []
        self._learn_start_ns: int | None = None
        self._next_sample_ns: int | None = None
        self._next_update_ns: int | None = None

    def relearn(self) -> None:
        """Forget the background (and the floor) and learn again from the next frame."""
        self._reset()

    @property
    def background_cells(self) -> int:
        """How many cells have a finite background range."""
        return int(np.isfinite(self.background_m).sum())

    # -- per frame ---------------------------------------------------------------------------------------------
    def cells(self, points: F32, ring: npt.NDArray[np.integer]) -> I64:
        """The cell of each ``(N, 3+)`` sensor-frame point of channel ``ring`` (``n_cells`` for a channel beyond
        ``channels``: a cell that never drops).

        The azimuth bin is taken on a pseudo-angle, ``x / (|x| + |y|)`` folded by the sign of ``y``: increasing with
        the azimuth like it but five times cheaper than ``arctan2``; its bins are between 2 pi / bins and twice
        that wide (a static sensor sees each direction in the same bin every rotation, which is all that counts).
        """
        x, y = points[:, 0], points[:, 1]
        den = np.abs(x)
        den += np.abs(y)
        den += np.float32(1e-30)  # a point on the axis (x = y = 0) gets q = 0, not NaN
        q = np.divide(x, den)  # [-1, 1]
        lower = y < 0
        # y >= 0: 3 - q in [2, 4]; y < 0: q + 1 in [0, 2]; times bins / 4.
        np.subtract(np.float32(3.0), q, out=q, where=~lower)
        np.add(q, np.float32(1.0), out=q, where=lower)
        q *= np.float32(self.config.azimuth_bins / 4.0)
        with np.errstate(invalid="ignore"):
            b = q.astype(np.int32)  # a non-finite point (the detector drops them first) bins anywhere valid
        np.minimum(b, self.config.azimuth_bins - 1, out=b)
        np.maximum(b, 0, out=b)
        cell = ring.astype(np.int64)
        big = len(cell) > 0 and int(cell.max()) >= self.config.channels
        if big:
            beyond = cell >= self.config.channels
        cell *= self.config.azimuth_bins
        cell += b
        if big:
            cell[beyond] = self.n_cells
        return cell

    def foreground(self, range2_m2: F32, cell: I64) -> npt.NDArray[np.int64]:
        """Indices of the returns (squared range, cell) clearly nearer than their cell's background (all of them
        before the model is learned)."""
        if not self.learned:
            return np.arange(len(cell), dtype=np.int64)
        return np.flatnonzero(range2_m2 < self._limit2[cell])

    def observe(self, range2_m2: F32, cell: I64, stamp_ns: int, ground: GroundModel | None) -> None:
        """Take one frame (squared ranges and cells of its returns) for learning or the removed-object check.

        ``ground`` is the floor estimated on this frame (needed while learning; the last one is kept)."""
        cfg = self.config
        if not self.learned:
            if self._learn_start_ns is None or stamp_ns < self._learn_start_ns:  # first frame, or the clock went back
                self._learn_start_ns = stamp_ns
                self._next_sample_ns = stamp_ns
                self._samples = []
            step_ns = int(self.learning_s * 1e9 / cfg.learn_samples)
            assert self._next_sample_ns is not None
            if stamp_ns >= self._next_sample_ns and len(self._samples) < cfg.learn_samples:
                # float16: half the memory (6 MB for 48 QT128 samples), a few cm at 60 m against a 0.25 m margin.
                self._samples.append(self._nearest_m(range2_m2, cell).astype(np.float16))
                self._next_sample_ns = stamp_ns + step_ns
            if ground is not None:
                self.ground = ground
            if (stamp_ns - self._learn_start_ns) * 1e-9 >= self.learning_s and len(self._samples) >= 2:
                self._finish_learning(stamp_ns)
            return
        if self._next_update_ns is None or stamp_ns < self._next_update_ns - int(2 * cfg.update_interval_s * 1e9):
            self._next_update_ns = stamp_ns
        if stamp_ns >= self._next_update_ns:
            self._update(range2_m2, cell)
            self._next_update_ns = stamp_ns + int(cfg.update_interval_s * 1e9)
        self._maybe_save(stamp_ns)

    # -- internals ---------------------------------------------------------------------------------------------
    def _nearest_m(self, range2_m2: F32, cell: I64) -> F32:
        """The nearest return of each cell of one frame, metres (inf without a return)."""
        near2 = np.full(self.n_cells + 1, np.inf, dtype=np.float32)
        np.minimum.at(near2, cell, range2_m2)
        return np.sqrt(near2[: self.n_cells])

    def _finish_learning(self, stamp_ns: int) -> None:
        self.background_m = higher_quantile(self._samples, self.learn_fraction)
        self._samples = []
        self._moved[:] = 0.0
        self._refresh_limits()
        self.learned = True
        self._next_update_ns = stamp_ns
        LOG.info("range-image background learned: %d of %d cells", self.background_cells, self.n_cells)
        self._maybe_save(stamp_ns, force=True)

    def _margin_m(self, bg: F32) -> F32:
        """How much nearer than its background ``bg`` (metres) a return must be to count, metres."""
        return np.maximum(self.config.margin_m, self.config.margin_fraction * bg)

    def _refresh_limits(self) -> None:
        bg = self.background_m
        with np.errstate(invalid="ignore"):
            limit = bg - self._margin_m(bg)
        limit = np.where(np.isfinite(bg), np.maximum(limit, 0.0), np.inf).astype(np.float32)
        self._limit2[: self.n_cells] = limit * limit

    def _update(self, range2_m2: F32, cell: I64) -> None:
        cfg = self.config
        near = self._nearest_m(range2_m2, cell)
        bg = self.background_m
        finite = np.isfinite(bg)
        with np.errstate(invalid="ignore"):
            beyond = finite & np.isfinite(near) & (near > bg + self._margin_m(bg))
        gain = np.float32(min(1.0, cfg.update_interval_s / cfg.update_tau_s))
        self._moved += (beyond.astype(np.float32) - self._moved) * gain
        gone = finite & (self._moved >= cfg.moved_threshold)
        if gone.any():
            LOG.info("range-image background: %d cells now beyond their learned range", int(gone.sum()))
            self.background_m[gone] = np.inf
            self._moved[gone] = 0.0
            self._refresh_limits()

    def _meta(self) -> dict[str, object]:
        return {
            "version": _STATE_VERSION,
            "channels": self.config.channels,
            "azimuth_bins": self.config.azimuth_bins,
            "pose": list(self.pose_key),
        }

    def _maybe_save(self, stamp_ns: int, force: bool = False) -> None:
        if self.config.path is not None and self.learned:
            self._saves.offer(stamp_ns, self._submit, force)

    def _submit(self) -> None:
        if self.config.path is None or not self.learned:
            return
        g = self.ground if self.ground is not None else GroundModel.flat()
        STATE_WRITER.submit(
            Path(self.config.path),
            meta=np.array(json.dumps(self._meta())),
            background_m=self.background_m.copy(),  # copies: the writer's thread reads them later
            moved=self._moved.astype(np.float16),
            ground_heights_m=np.array(g.heights_m, copy=True),
            ground_geometry=np.array([g.origin_xy_m[0], g.origin_xy_m[1], g.cell_m, *g.plane], np.float64),
        )

    def save(self) -> None:
        """Write the learned state to ``config.path`` atomically and wait until it is on disk (no-op without a
        path or before learning; see :func:`~services.detector.background.save_and_wait`)."""
        save_and_wait(self._submit)

    def _load(self, path: Path) -> None:
        if not path.exists():
            return
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta != self._meta():
                    LOG.warning("range-image state %s has another geometry or pose (%s); relearning", path, meta)
                    return
                background = data["background_m"].astype(np.float32)
                moved = data["moved"].astype(np.float32)
                heights = data["ground_heights_m"].astype(np.float32)
                geo = data["ground_geometry"].astype(np.float64)
            if background.shape != (self.n_cells,) or moved.shape != (self.n_cells,) or geo.shape != (6,):
                raise ValueError("array shapes do not match the geometry")
        except (OSError, ValueError, KeyError) as exc:
            LOG.warning("range-image state %s unreadable (%s); relearning", path, exc)
            self._reset()
            return
        self.background_m = background
        self._moved = moved
        self.ground = GroundModel(
            (float(geo[0]), float(geo[1])), float(geo[2]), heights, (float(geo[3]), float(geo[4]), float(geo[5]))
        )
        self._refresh_limits()
        self.learned = True
        LOG.info("range-image background loaded from %s: %d cells", path, self.background_cells)

    def close(self) -> None:
        """Persist the state (when a path is set)."""
        self.save()


def range2_m2(points: F32) -> F32:
    """Squared range of ``(N, 3+)`` float32 points, m^2 (column by column: several times faster than einsum)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r2 = x * x
    r2 += y * y
    r2 += z * z
    return r2


def state_path_for(background_path: str | None) -> str | None:
    """The range-image state file that goes with a voxel background file (None for None)."""
    if background_path is None:
        return None
    p = Path(background_path)
    return str(p.with_name(p.stem + ".range.npz"))
