"""The pure ingest pipeline of one sensor: datagrams in, stamped frames out, with counters for health.

``Ingestor.feed(payload, recv_ns)`` buffers datagrams and decodes them in batches (``batch_packets``), so the
vectorised decoder runs over many packets at once; with ``decode_at_frame_end`` it also decodes as soon as a
datagram's raw azimuth shows the frame cut was passed (every channel of the frame is then in), so a frame comes out
at once and a batch can be as long as a frame (a batch's fixed cost is about a millisecond: a QT128 frame decoded in
one batch costs half what it costs in batches of 128). ``poll(now_ns)`` decodes a partial batch once the sensor has
been quiet for ``batch_max_delay_s`` (once the batch is that old, without ``decode_at_frame_end``) and flushes the
pending frames after ``idle_flush_s`` without packets, so a stalled sensor never holds a frame back. Stamps follow
the Contracts: ``clock="sensor"`` uses the scan's sensor time, ``clock="host"`` maps it onto the host receive time
of its first packet; with ``replay=True`` sensor stamps are shifted to the present by the offset of a
:class:`~services.ingestor.replay_clock.ReplayClock` (pass one clock to every sensor of a recording so they share
it): one constant per replay pass, moved only when the recording loops (``restart()``) or its sensor time goes
backwards, never because pacing lags. Packet loss is counted from the u32 UDP sequence, which wraps.

A looped recording rarely starts and ends at a cut: its last pass ends with the first packets of a scan and the
next pass begins with the last packets of another. ``end_pass()`` (at a pass's last datagram) and ``restart()``
emit the last whole scan of the pass at once and keep back such *loop fragments* (incomplete frames with less
than ``LOOP_FRAGMENT_FRACTION`` of the packets of the last complete frame, at the two ends of a pass boundary):
published, a fragment would replace the whole scan before it in a detector's newest-frame channel and land in a
tracker slot already released. They are counted in ``drops["loop_fragment"]``, never given a frame number.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from services.ingestor.frames import AssembledFrame, AssemblerConfig, FrameAssembler
from services.ingestor.replay_clock import ReplayClock
from shared.hesai.decoder import DecodedBatch, DecoderConfig, HesaiDecoder

_U32 = 1 << 32
#: An incomplete frame at a looped recording's pass boundary with fewer packets than this fraction of the last
#: complete frame's is a loop fragment: kept back and counted, not published.
LOOP_FRAGMENT_FRACTION = 0.5
#: Datagrams over which :meth:`Ingestor.feed_many` searches for a frame's end (fewer than any model's frame holds).
FRAME_END_RUN = 64
FRAME_PERIOD_RANGE_NS = (20_000_000, 250_000_000)
"""Intervals between two frame ends (the datagrams past the frame-end angle) taken as a scan period, ns: 4-50 Hz
covers every rotating Hesai mode; anything else (a gap, a replay pass's restart) predicts nothing."""
FRAME_PERIOD_TOLERANCE = 0.25
"""An interval further than this fraction from the last period is an outlier (a lost frame end, a pause): it
keeps the last period and predicts from the new end."""
_MAX_FAULT_CODES = 64


class IngestorConfig(BaseModel):
    """Options of the pure pipeline of one sensor."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    decoder: DecoderConfig = Field(default_factory=DecoderConfig, description="Packet decoder options.")
    assembler: AssemblerConfig = Field(default_factory=AssemblerConfig, description="Frame cutting options.")
    clock: Literal["sensor", "host"] = Field(
        "host", description="Frame stamps from the sensor clock (trusted, e.g. PTP) or the host receive time."
    )
    replay: bool = Field(False, description="Input is a recording: shift sensor stamps to the present.")
    batch_packets: int = Field(256, ge=1, le=8192, description="Datagrams decoded together (latency vs. cost).")
    batch_max_delay_s: float = Field(
        0.02,
        gt=0.0,
        le=1.0,
        description="poll() decodes a partial batch once its newest datagram (its oldest, without "
        "decode_at_frame_end) is this old, s.",
    )
    decode_at_frame_end: bool = Field(
        True,
        description="Also decode as soon as a datagram past the frame cut arrives (its raw azimuth read from its "
        "bytes), so a frame is out without waiting for a batch to fill, and batches can be a frame long.",
    )
    idle_flush_s: float = Field(
        0.5, gt=0.0, le=60.0, description="poll() flushes pending frames after this long without datagrams, s."
    )
    max_sequence_jump: int = Field(
        100_000, ge=2, description="A UDP sequence step above this is a sensor restart, not packet loss."
    )


@dataclass
class IngestFrame:
    """A frame ready to publish.

    Attributes:
        seq: running frame number of this pipeline.
        stamp_ns: scan start per the clock policy (replay-shifted when replaying), ns since the epoch.
        sensor_stamp_ns: the unshifted sensor time of the scan start.
        received_ns: host time the frame's last packet arrived.
        replay: the frame comes from a recording.
        clock: which clock ``stamp_ns`` follows.
        points: float32 (N, 4) x, y, z, intensity.
        time_offset_ns: uint32 (N,) point time minus the scan's sensor start time.
        ring: uint16 (N,).
        return_id: uint8 (N,) ``ReturnKind`` label (first, last, strongest, ...).
        return_index: uint8 (N,) 0 first / only echo, 1 second echo of a dual-return pair.
        complete: the scan began and ended at a cut.
        n_packets: packets that contributed.
    """

    seq: int
    stamp_ns: int
    sensor_stamp_ns: int
    received_ns: int
    replay: bool
    clock: str
    points: npt.NDArray[np.float32]
    time_offset_ns: npt.NDArray[np.uint32]
    ring: npt.NDArray[np.uint16]
    return_id: npt.NDArray[np.uint8]
    return_index: npt.NDArray[np.uint8]
    complete: bool
    n_packets: int


@dataclass
class IngestCounters:
    """Running totals of one pipeline (read by the service for metrics and health)."""

    datagrams: int = 0
    packets: int = 0
    drops: Counter[str] = field(default_factory=Counter)
    frames: int = 0
    incomplete_frames: int = 0
    points_last_frame: int = 0
    lost_packets: int = 0
    duplicate_packets: int = 0
    reordered_packets: int = 0
    sequence_resets: int = 0
    time_jumps: int = 0
    decode_s_total: float = 0.0
    decode_ms_last_batch: float = 0.0
    decode_batches: int = 0
    lidar_state: int = -1
    fault_packets: int = 0
    fault_codes: Counter[int] = field(default_factory=Counter)
    last_datagram_ns: int = 0
    last_frame_ns: int = 0
    clock_offset_ns: int = 0


class Ingestor:
    """Decode -> assemble -> stamp for one sensor (see the module docstring).

    Args:
        config: pipeline options.
        decoder: a decoder to use instead of building one from ``config.decoder``.
        replay_clock: the replay time base shared with the other sensors of the recording (``replay`` with
            ``clock="sensor"``); a private one when None.
    """

    def __init__(
        self,
        config: IngestorConfig | None = None,
        decoder: HesaiDecoder | None = None,
        replay_clock: ReplayClock | None = None,
    ) -> None:
        self.config = config or IngestorConfig()
        self.decoder = decoder or HesaiDecoder(self.config.decoder)
        self.assembler = FrameAssembler(self.decoder.spec.n_channels, self.config.assembler)
        self.counters = IngestCounters()
        self._buf: list[bytes] = []
        self._buf_recv: list[int] = []
        self._last_seq: int | None = None
        self.replay_clock = replay_clock or ReplayClock()
        self._pass = 0
        self._discontinuities = 0
        self._last_sensor_stamp_ns: int | None = None
        self._seq = 0
        self._full_packets = 0  # packets of the last complete frame (0 before the first)
        self._trim_leading = False  # the next frame is the first of a new replay pass
        # frame-end watch: the raw block azimuth (0.01 deg) past which every channel of a frame has crossed the cut
        cut = self.config.assembler
        margin_deg = self.decoder.max_azimuth_term_deg() + 1.0 if cut.cut == "channel" else 0.0
        self._frame_end_cdeg = round((cut.cut_angle_deg + margin_deg) * 100) % 36000
        self._last_rel_cdeg = -1
        self._last_end_ns: int | None = None  # host arrival of the last datagram past the frame-end angle
        self._period_ns: int | None = None  # the interval between the last two such arrivals, when plausible

    @property
    def next_frame_end_ns(self) -> int | None:
        """Host time the datagram that ends the open frame is expected, ns since the epoch: the last frame end's
        arrival plus the scan period seen between frame ends (see :data:`FRAME_PERIOD_RANGE_NS`); None until two
        frame ends a plausible period apart were fed, after a replay pass restarts, or without
        ``decode_at_frame_end``. A receiver can sleep until then instead of waking every few milliseconds."""
        if self._last_end_ns is None or self._period_ns is None:
            return None
        return self._last_end_ns + self._period_ns

    def _note_frame_end(self, recv_ns: int) -> None:
        """A datagram past the frame-end angle arrived at host time ``recv_ns``: update the period estimate."""
        last, self._last_end_ns = self._last_end_ns, int(recv_ns)
        if last is None:
            return
        gap = int(recv_ns) - last
        lo, hi = FRAME_PERIOD_RANGE_NS
        if not lo <= gap <= hi:
            self._period_ns = None
        elif self._period_ns is None or abs(gap - self._period_ns) <= FRAME_PERIOD_TOLERANCE * self._period_ns:
            self._period_ns = gap

    # ------------------------------------------------------------------ input
    def feed(self, payload: bytes, recv_ns: int) -> list[IngestFrame]:
        """Add one datagram received at host time ``recv_ns``; returns any frames it completes."""
        self._buf.append(payload)
        self._buf_recv.append(recv_ns)
        self.counters.datagrams += 1
        self.counters.last_datagram_ns = recv_ns
        if len(self._buf) >= self.config.batch_packets:
            return self._process()
        if self._past_frame_end(payload):
            self._note_frame_end(recv_ns)
            return self._process()
        return []

    def feed_many(self, payloads: list[bytes], recv_ns: list[int] | npt.NDArray[np.int64]) -> list[IngestFrame]:
        """Add many datagrams at once; returns the frames they complete: those of :meth:`feed` one datagram at a
        time, decoded in the same batches (a frame's end is found by a search over each run of
        :data:`FRAME_END_RUN` datagrams, so the watch reads a few azimuths per run, not one per datagram)."""
        recv = recv_ns.tolist() if isinstance(recv_ns, np.ndarray) else recv_ns
        if len(recv) != len(payloads):
            raise ValueError(f"{len(payloads)} payloads but {len(recv)} receive times")
        out: list[IngestFrame] = []
        total = len(payloads)
        for start in range(0, total, FRAME_END_RUN):
            stop = min(total, start + FRAME_END_RUN)
            end = self._frame_end_in(payloads, start, stop)
            if end < 0:
                out += self._fill(payloads, recv, start, stop)
            else:  # decode right after the datagram past the frame's end, as feed() would
                self._note_frame_end(recv[end])
                out += self._fill(payloads, recv, start, end + 1)
                if self._buf:
                    out += self._process()
                out += self._fill(payloads, recv, end + 1, stop)
        self.counters.datagrams += total
        if total:
            self.counters.last_datagram_ns = int(recv[-1])
        return out

    def _fill(self, payloads: list[bytes], recv: list[int], start: int, stop: int) -> list[IngestFrame]:
        """Buffer ``payloads[start:stop]``, decoding each time the buffer holds ``batch_packets``."""
        out: list[IngestFrame] = []
        n = self.config.batch_packets
        i = start
        while i < stop:
            take = min(n - len(self._buf), stop - i)
            self._buf += payloads[i : i + take]
            self._buf_recv += recv[i : i + take]
            i += take
            if len(self._buf) >= n:
                out += self._process()
        return out

    def _relative_cdeg(self, payload: bytes) -> int:
        """A datagram's raw azimuth from the frame-end angle, in [0, 36000); -1 for a datagram that is no packet."""
        az = self.decoder.packet_azimuth_cdeg(payload)
        return -1 if az < 0 else (az - self._frame_end_cdeg) % 36000

    def _past_frame_end(self, payload: bytes) -> bool:
        """True when ``payload``'s raw azimuth has passed the frame-end angle since the last datagram watched."""
        if not self.config.decode_at_frame_end:
            return False
        rel = self._relative_cdeg(payload)
        if rel < 0:
            return False
        prev, self._last_rel_cdeg = self._last_rel_cdeg, rel
        return prev - rel > 18000  # wrapped: the angle was passed (never on the first datagram: prev is -1)

    def _frame_end_in(self, payloads: list[bytes], start: int, stop: int) -> int:
        """Index of the first datagram of ``payloads[start:stop]`` past the frame-end angle, or -1.

        The last datagram tells whether the angle was passed since the last one watched; if it was, a binary
        search finds the first datagram past it (the run is shorter than a frame, so it holds one crossing at
        most; a datagram that is no packet makes the search read every datagram instead).
        """
        if not self.config.decode_at_frame_end or start >= stop:
            return -1
        prev = self._last_rel_cdeg
        if not self._past_frame_end(payloads[stop - 1]):
            return -1

        def wrapped(k: int) -> int:  # 1 past the angle, 0 before it, -1 no packet
            rel = self._relative_cdeg(payloads[k])
            return -1 if rel < 0 else int(prev - rel > 18000)

        lo, hi = start, stop - 1  # the first wrapped index lies in [lo, hi]; hi is wrapped
        while lo < hi:
            mid = (lo + hi) // 2
            w = wrapped(mid)
            if w < 0:
                return next(k for k in range(start, stop) if wrapped(k) == 1)
            if w:
                hi = mid
            else:
                lo = mid + 1
        return lo

    def poll(self, now_ns: int | None = None) -> list[IngestFrame]:
        """Decode a stale partial batch and flush frames after an idle period; call regularly when live.

        With ``decode_at_frame_end`` a partial batch is stale once its *newest* datagram is ``batch_max_delay_s``
        old: the sensor went quiet mid-frame. While datagrams flow, the frame's end decodes the batch as soon as
        it comes, and a receiver that reads a whole frame at once (waking at the frame's end, or behind) feeds
        datagrams up to a period old without splitting the frame's decode in two (a batch's fixed cost is about a
        millisecond, see the module docstring). Without the watch it is stale once its *oldest* datagram is that
        old, which bounds the wait for a frame.
        """
        now = time.time_ns() if now_ns is None else now_ns
        out: list[IngestFrame] = []
        if self._buf:
            since = self._buf_recv[-1] if self.config.decode_at_frame_end else self._buf_recv[0]
            if now - since >= self.config.batch_max_delay_s * 1e9:
                out.extend(self._process())
        last = self.counters.last_datagram_ns
        if last and now - last >= self.config.idle_flush_s * 1e9 and not self._buf:
            out.extend(self._stamp_all(self.assembler.flush()))
        return out

    def flush(self) -> list[IngestFrame]:
        """Decode everything buffered and emit every pending frame (end of input)."""
        return self._flush(trim=False)

    def end_pass(self) -> list[IngestFrame]:
        """The last datagram of a looped recording's pass was fed: emit its pending frames now, loop fragments
        kept back (see the module docstring), rather than when the next pass's first datagram comes."""
        return self._flush(trim=True)

    def restart(self) -> list[IngestFrame]:
        """Flush (loop fragments kept back), then forget the UDP sequence and start a new replay pass (before a
        looped capture restarts)."""
        out = self._flush(trim=True)
        self._trim_leading = True
        self._last_end_ns = self._period_ns = None
        self._last_seq = None
        self._pass += 1
        self._discontinuities = 0
        self._last_sensor_stamp_ns = None
        return out

    # ------------------------------------------------------------------ internals
    def _process(self) -> list[IngestFrame]:
        payloads, recv = self._buf, self._buf_recv
        self._buf, self._buf_recv = [], []
        t0 = time.perf_counter()
        batch = self.decoder.decode(payloads, np.asarray(recv, np.int64))
        frames = self.assembler.push(batch)
        elapsed = time.perf_counter() - t0
        c = self.counters
        c.decode_s_total += elapsed
        c.decode_ms_last_batch = elapsed * 1e3
        c.decode_batches += 1
        c.drops.update(batch.drops)
        c.packets += batch.packets.count
        self._track_sequence(batch)
        self._track_safety(batch)
        if batch.packets.count:
            c.clock_offset_ns = int(batch.packets.recv_ns[-1] - batch.packets.stamp_ns[-1])
        return self._stamp_all(frames)

    def _track_sequence(self, batch: DecodedBatch) -> None:
        seq = batch.packets.udp_sequence
        seq = seq[seq >= 0]
        if seq.size == 0:
            return
        c = self.counters
        prev = np.empty_like(seq)
        prev[1:] = seq[:-1]
        prev[0] = seq[0] - 1 if self._last_seq is None else self._last_seq
        step = (seq - prev) % _U32
        if ((step >= 1) & (step <= self.config.max_sequence_jump)).all():
            c.lost_packets += int((step - 1).sum())
            self._last_seq = int(seq[-1])
            return
        last = self._last_seq
        for value in seq.tolist():  # rare: duplicates, reordering or a restart in this batch
            if last is None:
                last = value
                continue
            d = (value - last) % _U32
            if d == 0:
                c.duplicate_packets += 1
            elif d <= self.config.max_sequence_jump:
                c.lost_packets += d - 1
                last = value
            elif d >= _U32 - self.config.max_sequence_jump:
                c.reordered_packets += 1  # a late packet: it was counted lost when the gap opened
                c.lost_packets = max(0, c.lost_packets - 1)
            else:
                c.sequence_resets += 1
                last = value
        self._last_seq = last

    def _track_safety(self, batch: DecodedBatch) -> None:
        pk = batch.packets
        if pk.count == 0:
            return
        c = self.counters
        c.lidar_state = int(pk.lidar_state[-1])
        faulty = pk.fault_code > 0
        if faulty.any():
            c.fault_packets += int(faulty.sum())
            codes, counts = np.unique(pk.fault_code[faulty], return_counts=True)
            for code, count in zip(codes.tolist(), counts.tolist(), strict=True):
                if code in c.fault_codes or len(c.fault_codes) < _MAX_FAULT_CODES:
                    c.fault_codes[code] += count

    def _is_fragment(self, frame: AssembledFrame) -> bool:
        return not frame.complete and frame.n_packets < LOOP_FRAGMENT_FRACTION * self._full_packets

    def _flush(self, trim: bool) -> list[IngestFrame]:
        out = self._process() if self._buf else []
        pending = self.assembler.flush()
        if trim:  # at a pass boundary: keep the loop fragments back
            kept = [f for f in pending if not self._is_fragment(f)]
            if len(kept) < len(pending):
                self.counters.drops["loop_fragment"] += len(pending) - len(kept)
            pending = kept
        out.extend(self._stamp_all(pending))
        self._last_rel_cdeg = -1
        return out

    def _stamp_all(self, frames: list[AssembledFrame]) -> list[IngestFrame]:
        self.counters.time_jumps = self.assembler.time_jumps
        if self._trim_leading and frames:
            self._trim_leading = False
            if self._is_fragment(frames[0]):  # the tail of a scan, at the start of a new pass
                self.counters.drops["loop_fragment"] += 1
                frames = frames[1:]
        return [self._stamp(f) for f in frames]

    def _stamp(self, frame: AssembledFrame) -> IngestFrame:
        cfg, c = self.config, self.counters
        sensor_stamp = frame.stamp_ns
        packet_offset = frame.stamp_ns - frame.first_packet_stamp_ns
        if cfg.clock == "host":
            stamp = frame.first_recv_ns + packet_offset
        elif cfg.replay:
            # one offset per epoch, shared with the other sensors; only the recording's own time moves it
            last = self._last_sensor_stamp_ns
            if last is not None and sensor_stamp < last - cfg.assembler.max_backward_s * 1e9:
                self._discontinuities += 1
            self._last_sensor_stamp_ns = sensor_stamp
            epoch = (self._pass, self._discontinuities)
            stamp = sensor_stamp + self.replay_clock.offset_ns(epoch, frame.first_recv_ns, frame.first_packet_stamp_ns)
            self.replay_clock.note_stamp(stamp)
        else:
            stamp = sensor_stamp
        offsets = np.subtract(frame.time_ns, sensor_stamp)
        np.clip(offsets, 0, _U32 - 1, out=offsets)
        offsets = offsets.astype(np.uint32)
        c.frames += 1
        c.incomplete_frames += 0 if frame.complete else 1
        if frame.complete:
            self._full_packets = frame.n_packets
        c.points_last_frame = frame.n_points
        c.last_frame_ns = frame.last_recv_ns
        out = IngestFrame(
            seq=self._seq,
            stamp_ns=int(stamp),
            sensor_stamp_ns=int(sensor_stamp),
            received_ns=int(frame.last_recv_ns),
            replay=cfg.replay,
            clock=cfg.clock,
            points=frame.points,
            time_offset_ns=offsets,
            ring=frame.ring,
            return_id=frame.return_id,
            return_index=frame.return_index,
            complete=frame.complete,
            n_packets=frame.n_packets,
        )
        self._seq += 1
        return out
