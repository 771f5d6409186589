"""Frame (scan) assembly from decoded Hesai batches.

Two cut rules, chosen by ``AssemblerConfig.cut``:

* ``"channel"`` (nebula): every channel moves to the next scan when its own corrected azimuth wraps past the
  cut angle (an azimuth exactly at the cut belongs to the scan before); a scan is complete once every channel
  has crossed. Every point of a scan then has a corrected azimuth within one turn starting at the cut angle.
* ``"packet"`` (Hesai SDK): a new frame starts at the packet whose first block's raw azimuth crosses the start
  angle; whole packets belong to one frame.

The sensor clock jumping forward by more than ``max_gap_s`` or backward by more than ``max_backward_s`` ends
all pending frames (flushed as incomplete) and restarts the cutter, so a jump never stalls output. The first
frame of a stream and frames flushed at a jump or at end of input are marked ``complete=False``.
State is bounded: at most ``max_pending_frames`` frames are held open.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from shared.hesai.decoder import DecodedBatch


class AssemblerConfig(BaseModel):
    """Options of the frame assembler."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cut: Literal["channel", "packet"] = Field(
        "channel", description="'channel': per-channel cut on the corrected azimuth (nebula); "
        "'packet': cut when a packet's raw azimuth crosses the start angle (Hesai SDK)."
    )  # fmt: skip
    cut_angle_deg: float = Field(0.0, ge=0.0, lt=360.0, description="Cut / frame start azimuth, Hesai degrees.")
    max_gap_s: float = Field(0.5, gt=0.0, description="A forward sensor-time jump above this ends the frame, s.")
    max_backward_s: float = Field(0.05, gt=0.0, description="A backward sensor-time jump above this ends the frame, s.")
    max_pending_frames: int = Field(3, ge=1, le=16, description="Frames held open at most (older are flushed).")


@dataclass
class AssembledFrame:
    """One scan of points (arrays share length N, in decoder output order).

    Attributes:
        points: float32 (N, 4) x, y, z (metres) and intensity.
        ring: uint16 (N,) 0-based channel.
        return_id: uint8 (N,) ``ReturnKind``.
        return_index: uint8 (N,) 0 first / only echo, 1 second echo of a dual-return pair.
        time_ns: int64 (N,) absolute sensor time of each point.
        stamp_ns: sensor time of the scan start: the earliest point time (first packet time if empty).
        first_recv_ns: host receive time of the first packet that contributed.
        first_packet_stamp_ns: sensor time of that packet.
        last_recv_ns: host receive time of the last packet that contributed.
        n_packets: packets that contributed at least one firing to the scan.
        complete: the scan began and ended at a cut (not the stream's first, not flushed early).
        index: running index of the frame within this assembler.
    """

    points: npt.NDArray[np.float32]
    ring: npt.NDArray[np.uint16]
    return_id: npt.NDArray[np.uint8]
    return_index: npt.NDArray[np.uint8]
    time_ns: npt.NDArray[np.int64]
    stamp_ns: int
    first_recv_ns: int
    first_packet_stamp_ns: int
    last_recv_ns: int
    n_packets: int
    complete: bool
    index: int = 0

    @property
    def n_points(self) -> int:
        """Number of points."""
        return int(self.points.shape[0])

    @property
    def xyz(self) -> npt.NDArray[np.float32]:
        """(N, 3) view of the coordinates."""
        return self.points[:, :3]


@dataclass
class _Chunk:
    """Points of one batch that belong to a scan: ``batch`` arrays ``[lo, hi)``, or only rows ``picked``."""

    batch: DecodedBatch
    lo: int
    hi: int
    picked: npt.NDArray[np.int64] | None = None

    @property
    def size(self) -> int:
        return self.hi - self.lo if self.picked is None else int(self.picked.shape[0])


@dataclass
class _Pending:
    chunks: list[_Chunk] = field(default_factory=list)
    first_recv_ns: int = -1
    first_stamp_ns: int = -1
    last_recv_ns: int = -1
    n_packets: int = 0
    starts_at_cut: bool = True


class FrameAssembler:
    """Cuts a stream of decoded batches into frames (see the module docstring).

    Args:
        n_channels: channels of the sensor.
        config: assembler options.
    """

    def __init__(self, n_channels: int, config: AssemblerConfig | None = None) -> None:
        self.config = config or AssemblerConfig()
        self.n_channels = n_channels
        self._max_gap_ns = int(self.config.max_gap_s * 1e9)
        self._max_back_ns = int(self.config.max_backward_s * 1e9)
        self._frames_out = 0
        self.incomplete_frames = 0
        self.time_jumps = 0
        self._reset_state()

    def _reset_state(self) -> None:
        self._last_a: npt.NDArray[np.float64] | None = None
        self._chan_scan = np.zeros(self.n_channels, np.int64)
        self._seg_first_scan = 0
        self._pending: dict[int, _Pending] = {}
        self._last_stamp: int | None = None

    # ------------------------------------------------------------------ public
    def push(self, batch: DecodedBatch) -> list[AssembledFrame]:
        """Add a decoded batch; returns the frames it completes (oldest first)."""
        P = batch.packets.count
        if P == 0:
            return []
        stamps = batch.packets.stamp_ns
        prev = np.empty(P, np.int64)
        prev[1:] = stamps[:-1]
        prev[0] = stamps[0] if self._last_stamp is None else self._last_stamp
        step = stamps - prev
        jumps = np.flatnonzero((step > self._max_gap_ns) | (step < -self._max_back_ns))
        out: list[AssembledFrame] = []
        bounds = [0, *jumps.tolist(), P]
        for k in range(len(bounds) - 1):
            i0, i1 = bounds[k], bounds[k + 1]
            if k > 0:  # this segment starts at a clock jump
                self.time_jumps += 1
                out.extend(self.flush())
            if i1 > i0:
                out.extend(self._push_segment(batch, i0, i1))
        self._last_stamp = int(stamps[-1])
        return out

    def flush(self) -> list[AssembledFrame]:
        """Emit every pending frame (as incomplete) and restart the cutter."""
        out = [self._emit(s, complete=False) for s in sorted(self._pending)]
        self._reset_state()
        return out

    # ------------------------------------------------------------------ cutting
    def _shifted(self, az_deg: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Azimuths relative to the cut, in (0, 360]: the cut itself belongs to the scan before."""
        a = az_deg - self.config.cut_angle_deg
        np.add(a, 360.0, out=a, where=a <= 0.0)
        return a

    def _crossings(self, batch: DecodedBatch, i0: int, i1: int) -> tuple[npt.NDArray[np.int64], ...]:
        """Rows (firing groups from packet i0) and channels where a channel crosses the cut; updates state.

        Returns (rows, channels, start) where ``start`` is the scan id of every channel before the first row.
        A channel crosses between consecutive rows when its shifted azimuth drops by more than half a turn.
        """
        G = batch.n_groups
        C = self.n_channels
        n_rows = (i1 - i0) * G
        base = i0 * G
        if self.config.cut == "channel":
            # Only firings whose group azimuth lies near the cut (within the channels' largest azimuth term
            # plus a step), or around a jump in azimuth, can cross it: the corrected azimuths are computed
            # for those rows only.
            ga = self._shifted(batch.group_azimuth_deg.reshape(-1)[base : base + n_rows])
            margin = float(np.abs(batch.azimuth_terms_deg).max()) + 2.0
            near = (ga < margin) | (ga > 360.0 - margin)
            step = np.abs(np.diff(ga))
            jump = (step > 2.0) & (step < 360.0 - 2.0)
            near[1:] |= jump
            near[:-1] |= jump
            near[0] = True  # compared with the previous batch's last row (a gap may lie in between)
            near[-1] = True  # the next batch's reference
            cand = np.flatnonzero(near)
            a = self._shifted(batch.firing_azimuth(base + cand))
        else:
            cand = np.arange(n_rows)
            raw = batch.packets.azimuth_cdeg[i0:i1, 0].astype(np.float64) / 100.0 - self.config.cut_angle_deg
            np.add(raw, 360.0, out=raw, where=raw < 0.0)  # in [0, 360): a packet at the start angle opens a frame
            a = np.repeat(raw, G)[:, None]
        if self._last_a is None:
            first = a[0] if a.shape[1] == C else np.repeat(a[0], C)
            if self.config.cut == "channel":
                near_cut = (first <= 90.0) | (first >= 270.0)
                after = first <= 180.0
                if near_cut.all() and after.any() and not after.all():
                    self._chan_scan = self._chan_scan + after.astype(np.int64)
            self._last_a = first.copy()
            self._seg_first_scan = int(self._chan_scan.min())
        start = self._chan_scan.copy()
        rows_l: list[npt.NDArray[np.int64]] = []
        chans_l: list[npt.NDArray[np.int64]] = []
        if cand[0] == 0:  # the previous batch's last row against this one's first
            head = np.flatnonzero((self._last_a - a[0]) > 180.0) if a.shape[1] == C else None
            if head is None:
                head = np.arange(C) if (self._last_a[0] - a[0, 0]) > 180.0 else np.zeros(0, np.int64)
            rows_l.append(np.zeros(head.shape[0], np.int64))
            chans_l.append(head)
        adjacent = np.flatnonzero(cand[1:] == cand[:-1] + 1)  # consecutive candidate rows k-1, k
        if adjacent.size:
            inner = (a[adjacent] - a[adjacent + 1]) > 180.0
            r_i, c_i = np.nonzero(inner)
            if a.shape[1] != C:  # packet cut: every channel crosses together
                c_i = np.tile(np.arange(C), r_i.shape[0])
                r_i = np.repeat(r_i, C)
            rows_l.append(cand[adjacent[r_i] + 1])
            chans_l.append(c_i.astype(np.int64))
        rows = np.concatenate(rows_l) if rows_l else np.zeros(0, np.int64)
        chans = np.concatenate(chans_l) if chans_l else np.zeros(0, np.int64)
        np.add.at(self._chan_scan, chans, 1)
        last = a[-1]
        self._last_a = last.copy() if a.shape[1] == C else np.repeat(last, C)
        return rows, chans, start

    def _push_segment(self, batch: DecodedBatch, i0: int, i1: int) -> list[AssembledFrame]:
        G = batch.n_groups
        C = self.n_channels
        done_before = int(self._chan_scan.min())
        rows, chans, start = self._crossings(batch, i0, i1)
        lo, hi = np.searchsorted(batch.packet, [i0, i1])
        ring = batch.ring[lo:hi]
        start_uniform = int(start.min()) == int(start.max())
        if start_uniform and rows.size == C and int(np.bincount(chans, minlength=C).min()) == 1:
            return self._push_one_crossing(
                batch, (i0, i1, int(lo), int(hi)), rows + i0 * G, chans, int(start[0]), done_before
            )
        uniform = not rows.size and start_uniform
        # common case: no channel crosses and all are in one scan, so every point goes there
        if uniform:
            s_lo = s_hi = int(start[0])
            sid: npt.NDArray[np.int64] | None = None
        else:
            sid = None if start_uniform else start.take(ring)
            if rows.size:
                per_chan = np.bincount(chans, minlength=C)
                if per_chan.max() <= 1:  # each channel crosses at most once in this segment
                    # a point moves on when its row (packet * G + group, as in the batch) reaches its channel's
                    cross_row = np.full(C, np.iinfo(np.int64).max, np.int64)
                    cross_row[chans] = rows + i0 * G
                    pk_pt = batch.packet[lo:hi]
                    row = pk_pt if G == 1 else pk_pt.astype(np.int64) * G + batch.group[lo:hi]
                    moved = row >= cross_row.take(ring)
                    sid = moved.view(np.uint8).astype(np.int64) + int(start[0]) if sid is None else sid + moved
                else:
                    row = (batch.packet[lo:hi].astype(np.int64) - i0) * G + batch.group[lo:hi]
                    order = np.lexsort((rows, chans))
                    rows_s, chans_s = rows[order], chans[order]
                    first = np.searchsorted(chans_s, np.arange(C))
                    # per point: crossings of its channel at or before its row
                    key = chans_s * (1 << 40) + rows_s
                    crossed = np.searchsorted(key, ring.astype(np.int64) * (1 << 40) + row, side="right") - first[ring]
                    sid = (start.take(ring) if sid is None else sid) + crossed
            assert sid is not None
            s_lo, s_hi = (int(sid.min()), int(sid.max())) if sid.size else (0, -1)
        recv = batch.packets.recv_ns
        stamps = batch.packets.stamp_ns
        for s in range(s_lo, s_hi + 1):
            if sid is None or s_lo == s_hi:
                chunk = _Chunk(batch, int(lo), int(hi))
                pk = batch.packet[lo:hi]
            else:
                picked = np.flatnonzero(sid == s)
                if picked.size == 0:
                    continue
                picked += lo
                chunk = _Chunk(batch, int(lo), int(hi), picked)
                pk = batch.packet.take(picked)
            pend = self._pending.get(s)
            if pend is None:
                pend = _Pending(starts_at_cut=s > self._seg_first_scan)
                pend.first_recv_ns = int(recv[pk[0]])
                pend.first_stamp_ns = int(stamps[pk[0]])
                self._pending[s] = pend
            pend.last_recv_ns = int(recv[pk[-1]])
            pend.n_packets += int(np.count_nonzero(pk[1:] != pk[:-1])) + 1
            pend.chunks.append(chunk)
        return self._close_done(done_before, recv, stamps, i0, i1)

    def _push_one_crossing(
        self,
        batch: DecodedBatch,
        span: tuple[int, int, int, int],
        cross_rows: npt.NDArray[np.int64],
        chans: npt.NDArray[np.int64],
        s: int,
        done_before: int,
    ) -> list[AssembledFrame]:
        """The common segment: every channel crosses the cut once, so scan ``s`` ends and ``s + 1`` begins here.

        Points are sorted by firing row (packet x groups + group), so the rows before the first crossing all stay
        in ``s`` and those from the last crossing on all move to ``s + 1``: those two runs stay index ranges (one
        contiguous copy each at emission); only the points between the first and the last crossing row are told
        apart one by one. ``span`` is (first packet, packet past the end, first point, point past the end).
        """
        i0, i1, lo, hi = span
        G = batch.n_groups
        pk_pt = batch.packet[lo:hi]
        r_first, r_last = int(cross_rows.min()), int(cross_rows.max())
        # first point of the first crossing row and of the last one (rows of packets i0..i1 only)
        a, b = (int(x) for x in self._row_search(batch, lo, hi, (r_first, r_last)))
        stay: list[_Chunk] = [_Chunk(batch, lo, a)] if a > lo else []
        move: list[_Chunk] = []
        if b > a:
            cross_row = np.empty(self.n_channels, np.int64)
            cross_row[chans] = cross_rows
            pk_mid = pk_pt[a - lo : b - lo]
            row = pk_mid if G == 1 else pk_mid.astype(np.int64) * G + batch.group[a:b]
            moved = row >= cross_row.take(batch.ring[a:b])
            kept = np.flatnonzero(~moved)
            gone = np.flatnonzero(moved)
            if kept.size:
                stay.append(_Chunk(batch, a, b, kept + a))
            if gone.size:
                move.append(_Chunk(batch, a, b, gone + a))
        if hi > b:
            move.append(_Chunk(batch, b, hi))
        recv = batch.packets.recv_ns
        stamps = batch.packets.stamp_ns
        for scan, chunks in ((s, stay), (s + 1, move)):
            if not chunks:
                continue
            packets = [batch.packet[c.lo : c.hi] if c.picked is None else batch.packet.take(c.picked) for c in chunks]
            pend = self._pending.get(scan)
            if pend is None:
                pend = _Pending(starts_at_cut=scan > self._seg_first_scan)
                pend.first_recv_ns = int(recv[packets[0][0]])
                pend.first_stamp_ns = int(stamps[packets[0][0]])
                self._pending[scan] = pend
            pend.last_recv_ns = int(recv[packets[-1][-1]])
            pend.n_packets += _distinct_runs(packets)
            pend.chunks.extend(chunks)
        return self._close_done(done_before, recv, stamps, i0, i1)

    @staticmethod
    def _row_search(batch: DecodedBatch, lo: int, hi: int, rows: tuple[int, int]) -> npt.NDArray[np.intp]:
        """Index of the first point at or after each firing row (flat packet x groups + group), in ``[lo, hi)``."""
        G = batch.n_groups
        pk = batch.packet[lo:hi]
        if G == 1:
            return np.searchsorted(pk, np.asarray(rows, pk.dtype)) + lo
        out = np.empty(2, np.intp)
        for k, r in enumerate(rows):
            p, g = divmod(r, G)
            p_lo, p_hi = (int(x) for x in np.searchsorted(pk, [p, p + 1]))
            out[k] = p_lo + int(np.searchsorted(batch.group[lo + p_lo : lo + p_hi], g)) + lo
        return out

    def _close_done(
        self,
        done_before: int,
        recv: npt.NDArray[np.int64],
        stamps: npt.NDArray[np.int64],
        i0: int,
        i1: int,
    ) -> list[AssembledFrame]:
        """Emit the scans every channel has left, then the oldest ones beyond ``max_pending_frames``."""
        out: list[AssembledFrame] = []
        done_below = int(self._chan_scan.min())
        for s in range(min(done_before, *self._pending) if self._pending else done_before, done_below):
            if s not in self._pending:  # a scan with no points at all: still a frame
                self._pending[s] = _Pending(
                    first_recv_ns=int(recv[i0]), first_stamp_ns=int(stamps[i0]), last_recv_ns=int(recv[i1 - 1]),
                    starts_at_cut=s > self._seg_first_scan,
                )  # fmt: skip
            out.append(self._emit(s, complete=self._pending[s].starts_at_cut))
        while len(self._pending) > self.config.max_pending_frames:
            out.append(self._emit(min(self._pending), complete=False))
        return out

    def _emit(self, s: int, complete: bool) -> AssembledFrame:
        pend = self._pending.pop(s)
        pts, ring, ret, ret_i, t = _gather(pend.chunks)
        stamp = int(t.min()) if t.size else pend.first_stamp_ns
        if not complete:
            self.incomplete_frames += 1
        frame = AssembledFrame(
            points=pts,
            ring=ring,
            return_id=ret,
            return_index=ret_i,
            time_ns=t,
            stamp_ns=stamp,
            first_recv_ns=pend.first_recv_ns,
            first_packet_stamp_ns=pend.first_stamp_ns,
            last_recv_ns=pend.last_recv_ns,
            n_packets=pend.n_packets,
            complete=complete,
            index=self._frames_out,
        )
        self._frames_out += 1
        return frame


def _distinct_runs(packets: list[npt.NDArray[Any]]) -> int:
    """Distinct packets in a sorted sequence of packet indices given in consecutive pieces."""
    n, last = 0, None
    for pk in packets:
        if pk.size == 0:
            continue
        n += int(np.count_nonzero(pk[1:] != pk[:-1])) + (0 if last == int(pk[0]) else 1)
        last = int(pk[-1])
    return n


def _gather(chunks: list[_Chunk]) -> tuple[npt.NDArray[Any], ...]:
    """The points, rings, return labels, return indices and times of a scan's chunks, each copied once."""
    if len(chunks) == 1 and chunks[0].picked is None:  # one batch range: views, no copy
        c = chunks[0]
        b, sl = c.batch, slice(c.lo, c.hi)
        return b.points[sl], b.ring[sl], b.return_id[sl], b.return_index[sl], b.time_ns[sl]
    n = sum(c.size for c in chunks)
    out: tuple[npt.NDArray[Any], ...] = (
        np.empty((n, 4), np.float32),
        np.empty(n, np.uint16),
        np.empty(n, np.uint8),
        np.empty(n, np.uint8),
        np.empty(n, np.int64),
    )
    pos = 0
    for c in chunks:
        b, k = c.batch, c.size
        srcs: tuple[npt.NDArray[Any], ...] = (b.points, b.ring, b.return_id, b.return_index, b.time_ns)
        for src, dst in zip(srcs, out, strict=True):
            if c.picked is None:
                dst[pos : pos + k] = src[c.lo : c.hi]
            else:  # mode="clip" writes straight into the output (the rows are in range)
                src.take(c.picked, axis=0, out=dst[pos : pos + k], mode="clip")
        pos += k
    return out
