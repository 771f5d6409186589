"""Counting core: zones (occupancy, enter/exit, dwell, limits) and counting lines (in/out with hysteresis).

Pure: no transport, no metrics. :class:`SiteCounter` consumes one site's TrackFrames in stamp order and returns the
events they cause; its whole state (totals and the per-track memory) is a JSON-able dict, so a restart mid-way
neither loses nor double-counts a crossing.

Rules (see ``docs/site.md``):

* Only ``active`` tracks count. Candidate and lost tracks neither cross lines nor enter zones; with
  ``line_sides_from_candidates`` a candidate track updated by a detection in the frame does move its committed side
  of a line (a track becomes active a few hits after it appears, possibly already inside a line's band), and a
  crossing it makes is counted once it is active (never, if it dies a candidate).
* A line ``a -> b`` has a hysteresis band of ``line_band_m`` on each side. A track commits to a side only once it is
  farther than the band from the line; a crossing is counted when it commits to the side opposite the one it last
  committed to and its path crossed the line between ``a`` and ``b``. Right of ``a -> b`` to left is ``in``.
  Lingering or zig-zagging inside the band therefore counts once at most.
* Handover (``line_handover_s``, ``line_handover_m``): a person occluded in a doorway often loses their track and
  gets a new one that is born already inside the band, between ``a`` and ``b``. When such a track first commits to
  a side, and a track that had committed to the opposite side is no longer published, vanished at most
  ``line_handover_s`` before the new one appeared, and was last within ``line_handover_m`` of where it appeared, the
  crossing is counted for the new track; the old track can hand over to no other.
* A track enters a zone when its BEV centre is inside the polygon and exits when it is outside by more than
  ``zone_exit_margin_m``, when the tracker stops publishing it (deleted), or when it has been published without
  being active (lost, candidate) for ``absent_exit_s``.
* Occupancy above a zone's ``limit`` raises one ``occupancy_limit`` event ("exceeded"); dropping back to the limit
  raises one more ("cleared").
* Totals reset when the :class:`ResetSchedule` period changes (daily at local midnight by default), judged on the
  HOST clock in the site's time zone (:meth:`SiteCounter.check_reset`, called by the service with its own clock):
  never on a message's stamp, so one frame stamped a day ahead cannot start a new day.
* Order: frames are applied in stamp order. A frame older than the last one applied is *stale* (dropped, counted in
  ``stale``) unless its ``seq`` went back too: that is a restarted tracker, whose stamps are taken from there on
  (counted in ``tracker_restarts``), so a tracker restarted with an earlier clock never freezes counting. The
  service only passes frames whose stamps are within its clock window of the host clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any, Literal
from zoneinfo import ZoneInfo

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

from shared.clock import clamp_to_host
from shared.config import LineConfig, SiteConfig, ZoneConfig
from shared.geometry import points_in_polygon
from shared.messages import Event, EventKind, Occupancy, TrackFrame, TrackState

#: Version of :meth:`SiteCounter.state_dict`; :meth:`SiteCounter.load_state` rejects others.
STATE_VERSION = 1


class CountingOptions(BaseModel):
    """Options of the counting rules."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    line_band_m: float = Field(
        0.3, ge=0.0, le=5.0, description="Hysteresis half-width of a counting line, metres (0 = no hysteresis)"
    )
    zone_exit_margin_m: float = Field(
        0.3, ge=0.0, le=5.0, description="A track exits a zone once it is this far outside the polygon, metres"
    )
    absent_exit_s: float = Field(
        2.0, gt=0.0, le=600.0, description="A track not seen active for this long leaves every zone, seconds"
    )
    forget_s: float = Field(
        30.0, gt=0.0, le=86_400.0, description="Per-track memory is dropped after this long unseen, seconds"
    )
    candidate_forget_s: float = Field(
        3.0,
        gt=0.0,
        le=86_400.0,
        description="Per-track memory of a track that never became active is dropped this long after the tracker "
        "last published it (never less than line_handover_s), seconds: the tracker deletes such a track for good "
        "and never reuses its id, so only a handover could still read it",
    )
    max_tracks: int = Field(
        20_000, ge=1, le=1_000_000, description="Cap of remembered tracks per site (oldest forgotten first)"
    )
    line_handover_s: float = Field(
        2.0,
        ge=0.0,
        le=60.0,
        description="A track born inside a line's band inherits the committed side of a track that vanished this "
        "long before, nearby (see the module docstring); seconds, 0 disables",
    )
    line_handover_m: float = Field(
        1.0, gt=0.0, le=10.0, description="Largest distance between the vanished track and the new one, metres"
    )
    line_sides_from_candidates: bool = Field(
        True,
        description="Candidate tracks updated by a detection commit line sides too; their crossings count once "
        "the track is active (see the module docstring)",
    )


class ResetSchedule(BaseModel):
    """When counters go back to zero: a period boundary in the site's local time."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    period: Literal["daily", "hourly", "never"] = Field(
        "daily", description="Reset period: daily (at 'at' local time), hourly (at minute of 'at'), or never"
    )
    at: str = Field("00:00", description="Local time of the daily reset as HH:MM (hourly uses the minute only)")

    @field_validator("at")
    @classmethod
    def _check_at(cls, value: str) -> str:
        hh, sep, mm = value.partition(":")
        if not sep or not hh.isdigit() or not mm.isdigit() or not (0 <= int(hh) < 24 and 0 <= int(mm) < 60):
            raise ValueError(f"reset time {value!r} must be HH:MM (00:00 to 23:59)")
        return value

    def period_id(self, stamp_ns: int, tz: ZoneInfo) -> str:
        """A label that changes exactly at each reset boundary (e.g. the local date for daily resets)."""
        if self.period == "never":
            return "all"
        hh, mm = (int(p) for p in self.at.split(":"))
        local = datetime.fromtimestamp(stamp_ns / 1e9, tz=UTC).astimezone(tz)
        if self.period == "daily":
            return (local - timedelta(hours=hh, minutes=mm)).strftime("%Y-%m-%d")
        return (local - timedelta(minutes=mm)).strftime("%Y-%m-%dT%H")


@dataclass
class _LineMemory:
    side: int = 0  # committed side: +1 left, -1 right, 0 none yet
    last_d: float | None = None
    last_t: float | None = None
    cross_t: float | None = None
    pending: str | None = None  # direction of a crossing made before the track was active
    born_in_band: bool = False  # the track's first position on this line was inside the band
    born_ns: int = 0
    born_d: float = 0.0
    born_t: float = 0.0
    handed_over: bool = False  # this (vanished) track already gave its side to a new one


@dataclass
class _ZoneMemory:
    enter_ns: int


@dataclass
class _TrackMemory:
    last_seen_ns: int
    last_active_ns: int | None = None
    lines: dict[str, _LineMemory] = field(default_factory=dict)
    zones: dict[str, _ZoneMemory] = field(default_factory=dict)


@dataclass
class LineTotals:
    """Crossings of one line since the last reset."""

    n_in: int = 0
    n_out: int = 0


@dataclass
class ZoneTotals:
    """Zone figures since the last reset."""

    enters: int = 0
    exits: int = 0
    dwell_total_s: float = 0.0
    max_occupancy: int = 0


class _Line:
    def __init__(self, cfg: LineConfig) -> None:
        self.id = cfg.id
        self.a = np.asarray(cfg.a, dtype=np.float64)
        b = np.asarray(cfg.b, dtype=np.float64)
        d = b - self.a
        self.length_m = float(np.hypot(*d))
        self.u = d / self.length_m
        self.n_left = np.array([-self.u[1], self.u[0]])

    def coords(self, xy: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Signed distance (left positive, metres) and fraction along a -> b of each point."""
        rel = xy - self.a
        return rel @ self.n_left, (rel @ self.u) / self.length_m


class _Zone:
    def __init__(self, cfg: ZoneConfig) -> None:
        self.id = cfg.id
        self.polygon = np.asarray(cfg.polygon, dtype=np.float64)
        self.limit = cfg.limit
        self._ab = np.roll(self.polygon, -1, axis=0) - self.polygon  # (K, 2) edges
        self._ab2 = np.maximum((self._ab * self._ab).sum(axis=1), 1e-12)

    def inside(self, xy: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
        return points_in_polygon(xy, self.polygon)

    def distance_m(self, xy: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Distance of each point to the polygon's boundary, metres."""
        a, ab = self.polygon, self._ab
        rel = xy[:, None, :] - a[None, :, :]  # (N, K, 2)
        t = np.clip((rel * ab[None]).sum(axis=2) / self._ab2[None], 0.0, 1.0)
        closest = a[None] + t[..., None] * ab[None]
        dist: npt.NDArray[np.float64] = np.linalg.norm(xy[:, None, :] - closest, axis=2).min(axis=1)
        return dist


class SiteCounter:
    """Zones and counting lines of one site, fed with its TrackFrames in stamp order.

    Args:
        site: the site config (zones, lines, time zone).
        options: counting rules.
        schedule: when totals reset.
    """

    def __init__(
        self, site: SiteConfig, options: CountingOptions | None = None, schedule: ResetSchedule | None = None
    ) -> None:
        self.site = site.site
        self.options = options or CountingOptions()
        self.schedule = schedule or ResetSchedule()
        self.tz = ZoneInfo(site.timezone)
        self.lines = [_Line(c) for c in site.lines]
        self.zones = [_Zone(c) for c in site.zones]
        self.line_totals: dict[str, LineTotals] = {ln.id: LineTotals() for ln in self.lines}
        self.zone_totals: dict[str, ZoneTotals] = {z.id: ZoneTotals() for z in self.zones}
        self.period: str | None = None
        self.last_stamp_ns: int | None = None
        self.last_seq: int | None = None
        self.active_tracks = 0
        self._tracks: dict[int, _TrackMemory] = {}
        self._over_limit: dict[str, bool] = {z.id: False for z in self.zones}
        self.frames = 0
        self.stale = 0
        self.tracker_restarts = 0
        #: Set when the per-track memory changed in a way its events do not tell (:meth:`replay` cannot redo it:
        #: a handover marks the vanished track); the service then saves the memory with the events, and clears it.
        self.memory_save_due = False
        # Tracks born, or whose committed side changed, since the memory was last saved in full (see state_dict).
        self._fresh: set[int] = set()
        self._restored_fresh: set[int] = set()

    # ----------------------------------------------------------------------------------------------- queries
    def occupancy_ids(self, zone_id: str) -> list[int]:
        """Ids of the tracks inside ``zone_id`` now, sorted."""
        return sorted(tid for tid, m in self._tracks.items() if zone_id in m.zones)

    def occupancy(self, stamp_ns: int | None = None) -> list[Occupancy]:
        """The Occupancy message of every zone."""
        stamp = stamp_ns if stamp_ns is not None else (self.last_stamp_ns or 0)
        out = []
        for z in self.zones:
            ids = self.occupancy_ids(z.id)
            out.append(
                Occupancy(site=self.site, zone=z.id, stamp_ns=stamp, count=len(ids), track_ids=ids, limit=z.limit)
            )
        return out

    # ----------------------------------------------------------------------------------------------- update
    def reset_totals(self) -> None:
        """Set every total to zero (occupancy and per-track memory are kept)."""
        self.line_totals = {ln.id: LineTotals() for ln in self.lines}
        self.zone_totals = {z.id: ZoneTotals() for z in self.zones}
        for z in self.zones:
            self.zone_totals[z.id].max_occupancy = len(self.occupancy_ids(z.id))

    def check_reset(self, now_ns: int) -> bool:
        """Reset totals when the host time ``now_ns`` falls in a new schedule period; True when it did.

        The caller passes its host clock (never a message's stamp); the first call only sets the period.
        """
        period = self.schedule.period_id(now_ns, self.tz)
        if self.period is None:
            self.period = period
            return False
        if period != self.period:
            self.period = period
            self.reset_totals()
            return True
        return False

    def process(self, frame: TrackFrame) -> list[Event]:
        """Apply one TrackFrame; returns the events it causes, in order.

        A frame older than the last one processed is stale and ignored (counted in ``stale``), unless its ``seq``
        is lower than the last one's too: a restarted tracker, taken from here on (``tracker_restarts``). Totals do
        not reset here: see :meth:`check_reset`.
        """
        if frame.site != self.site:
            raise ValueError(f"frame of site {frame.site!r} given to the counter of site {self.site!r}")
        stamp = frame.stamp_ns
        if self.last_stamp_ns is not None and stamp < self.last_stamp_ns:
            if self.last_seq is None or frame.seq >= self.last_seq:
                self.stale += 1
                return []
            self.tracker_restarts += 1
        self.last_stamp_ns = stamp
        self.last_seq = frame.seq
        self.frames += 1
        events: list[Event] = []

        active = [t for t in frame.tracks if t.state == TrackState.ACTIVE]
        self.active_tracks = len(active)
        for t in frame.tracks:
            mem = self._tracks.get(t.id)
            if mem is None:
                mem = self._tracks[t.id] = _TrackMemory(last_seen_ns=stamp)
                self._fresh.add(t.id)
            mem.last_seen_ns = stamp
        movers = list(active)
        if self.options.line_sides_from_candidates:
            movers += [t for t in frame.tracks if t.state == TrackState.CANDIDATE and t.since_update_s <= 0.0]
        if movers:
            m_ids = [t.id for t in movers]
            m_xy = np.array([(t.box[0], t.box[1]) for t in movers], dtype=np.float64)
            countable = [t.state == TrackState.ACTIVE for t in movers]
            for line in self.lines:
                events.extend(self._update_line(line, m_ids, m_xy, stamp, countable))
        if active:
            ids = [t.id for t in active]
            xy = np.array([(t.box[0], t.box[1]) for t in active], dtype=np.float64)
            for t_id in ids:
                self._tracks[t_id].last_active_ns = stamp
            for zone in self.zones:
                events.extend(self._update_zone(zone, ids, xy, stamp))
        events.extend(self._expire(stamp, {t.id for t in frame.tracks}))
        events.extend(self._check_limits(stamp))
        return events

    def _count(self, line: _Line, t_id: int, direction: Literal["in", "out"], stamp: int) -> Event:
        totals = self.line_totals[line.id]
        if direction == "in":
            totals.n_in += 1
            total = totals.n_in
        else:
            totals.n_out += 1
            total = totals.n_out
        return Event(
            site=self.site,
            stamp_ns=stamp,
            kind=EventKind.LINE_CROSS,
            line=line.id,
            track_id=t_id,
            direction=direction,
            count=total,
            detail=f"track {t_id} crossed {line.id} {direction}",
        )

    def _update_line(
        self, line: _Line, ids: list[int], xy: npt.NDArray[np.float64], stamp: int, countable: list[bool]
    ) -> list[Event]:
        band = self.options.line_band_m
        d_all, t_all = line.coords(xy)
        events = []
        for t_id, d, t, can in zip(ids, d_all.tolist(), t_all.tolist(), countable, strict=True):
            mem = self._tracks[t_id].lines.get(line.id)
            if mem is None:
                mem = self._tracks[t_id].lines[line.id] = _LineMemory(
                    born_in_band=abs(d) <= band and band > 0.0 and 0.0 <= t <= 1.0, born_ns=stamp, born_d=d, born_t=t
                )
            if can and mem.pending is not None:
                events.append(self._count(line, t_id, "in" if mem.pending == "in" else "out", stamp))
                mem.pending = None
            if (
                mem.last_d is not None
                and mem.last_t is not None
                and ((mem.last_d < 0.0 <= d) or (d < 0.0 <= mem.last_d))
            ):
                span = mem.last_d - d
                frac = mem.last_d / span if span != 0.0 else 0.0
                mem.cross_t = mem.last_t + (t - mem.last_t) * frac
            mem.last_d, mem.last_t = d, t
            if abs(d) <= band and band > 0.0:
                continue
            if band == 0.0 and d == 0.0:
                continue
            side = 1 if d > 0.0 else -1
            if mem.side == 0 and mem.born_in_band and self._take_handover(line, t_id, mem, -side, stamp):
                mem.side, mem.cross_t = -side, mem.born_t
            if mem.side != 0 and side != mem.side and mem.cross_t is not None and 0.0 <= mem.cross_t <= 1.0:
                direction: Literal["in", "out"] = "in" if side > 0 else "out"
                if can:
                    events.append(self._count(line, t_id, direction, stamp))
                else:
                    # a crossing and its return before activation cancel out
                    mem.pending = None if mem.pending is not None and mem.pending != direction else direction
            if side != mem.side:
                mem.cross_t = None
                self._fresh.add(t_id)  # a side change without a count is not in the events: see state_dict
            mem.side = side
        return events

    def _take_handover(self, line: _Line, t_id: int, mem: _LineMemory, side: int, stamp: int) -> bool:
        """Whether a vanished track on ``side`` of ``line`` hands its side over to the new track ``t_id``."""
        window_ns = int(self.options.line_handover_s * 1e9)
        if window_ns <= 0:
            return False
        born_xy = line.a + line.u * (mem.born_t * line.length_m) + line.n_left * mem.born_d
        best: tuple[float, _LineMemory] | None = None
        for other_id, other in self._tracks.items():
            om = other.lines.get(line.id)
            if other_id == t_id or om is None or om.handed_over or om.side != side or om.last_d is None:
                continue
            gone_ns = other.last_seen_ns
            if gone_ns >= stamp or gone_ns < mem.born_ns - window_ns:
                continue
            assert om.last_t is not None
            xy = line.a + line.u * (om.last_t * line.length_m) + line.n_left * om.last_d
            dist = float(np.hypot(*(xy - born_xy)))
            if dist <= self.options.line_handover_m and (best is None or dist < best[0]):
                best = (dist, om)
        if best is None:
            return False
        best[1].handed_over = True
        self.memory_save_due = True
        return True

    def _update_zone(self, zone: _Zone, ids: list[int], xy: npt.NDArray[np.float64], stamp: int) -> list[Event]:
        inside = zone.inside(xy)
        outside_far = ~inside
        if self.options.zone_exit_margin_m > 0.0:
            # Only a track outside the polygon that is in the zone can leave it: the others need no distance.
            leaving = np.array([zone.id in self._tracks[t].zones for t in ids], dtype=bool) & ~inside
            outside_far = np.zeros_like(inside)
            if leaving.any():
                outside_far[leaving] = zone.distance_m(xy[leaving]) > self.options.zone_exit_margin_m
        events = []
        for t_id, is_in, is_far in zip(ids, inside.tolist(), outside_far.tolist(), strict=True):
            mem = self._tracks[t_id]
            if is_in and zone.id not in mem.zones:
                mem.zones[zone.id] = _ZoneMemory(enter_ns=stamp)
                events.append(self._enter_event(zone, t_id, stamp))
            elif is_far and zone.id in mem.zones:
                events.append(self._exit_event(zone, t_id, stamp, "left the zone"))
        return events

    def _enter_event(self, zone: _Zone, t_id: int, stamp: int) -> Event:
        totals = self.zone_totals[zone.id]
        totals.enters += 1
        count = len(self.occupancy_ids(zone.id))
        totals.max_occupancy = max(totals.max_occupancy, count)
        return Event(
            site=self.site,
            stamp_ns=stamp,
            kind=EventKind.ZONE_ENTER,
            zone=zone.id,
            track_id=t_id,
            count=count,
            detail=f"track {t_id} entered {zone.id}",
        )

    def _exit_event(self, zone: _Zone, t_id: int, stamp: int, why: str) -> Event:
        mem = self._tracks[t_id]
        entered = mem.zones.pop(zone.id)
        dwell_s = max(0.0, (stamp - entered.enter_ns) / 1e9)
        totals = self.zone_totals[zone.id]
        totals.exits += 1
        totals.dwell_total_s += dwell_s
        count = len(self.occupancy_ids(zone.id))
        return Event(
            site=self.site,
            stamp_ns=stamp,
            kind=EventKind.ZONE_EXIT,
            zone=zone.id,
            track_id=t_id,
            count=count,
            dwell_s=dwell_s,
            detail=f"track {t_id} {why} {zone.id} after {dwell_s:.1f} s",
        )

    def _expire(self, stamp: int, present: set[int]) -> list[Event]:
        # A track the tracker no longer publishes was deleted by its life cycle: it leaves its zones now. A track
        # still published but not active (lost, or back to candidate) keeps its zones for absent_exit_s, so brief
        # occlusions do not make occupancy flicker.
        events = []
        absent_ns = int(self.options.absent_exit_s * 1e9)
        forget_ns = int(self.options.forget_s * 1e9)
        # A track that never became active and is no longer published was deleted by the tracker (only tracks
        # that were active are parked in its memory, published as lost): nothing but a handover reads it again.
        never_active_ns = int(max(self.options.candidate_forget_s, self.options.line_handover_s) * 1e9)
        zones = {z.id: z for z in self.zones}
        for t_id in list(self._tracks):
            mem = self._tracks[t_id]
            last_active = mem.last_active_ns if mem.last_active_ns is not None else mem.last_seen_ns
            if mem.zones and (t_id not in present or stamp - last_active > absent_ns):
                for zone_id in sorted(mem.zones):
                    if zone_id in zones:
                        events.append(self._exit_event(zones[zone_id], t_id, stamp, "was lost in"))
                    else:
                        mem.zones.pop(zone_id)
            unseen_ns = stamp - mem.last_seen_ns
            if not mem.zones and (
                unseen_ns > forget_ns or (mem.last_active_ns is None and unseen_ns > never_active_ns)
            ):
                del self._tracks[t_id]
                self._fresh.discard(t_id)
        if len(self._tracks) > self.options.max_tracks:
            oldest = sorted(self._tracks, key=lambda k: self._tracks[k].last_seen_ns)
            for t_id in oldest[: len(self._tracks) - self.options.max_tracks]:
                mem = self._tracks[t_id]
                for zone_id in sorted(mem.zones):
                    if zone_id in zones:
                        events.append(self._exit_event(zones[zone_id], t_id, stamp, "was forgotten in"))
                del self._tracks[t_id]
                self._fresh.discard(t_id)
        return events

    def _check_limits(self, stamp: int) -> list[Event]:
        events = []
        for z in self.zones:
            count = len(self.occupancy_ids(z.id))
            totals = self.zone_totals[z.id]
            totals.max_occupancy = max(totals.max_occupancy, count)
            if z.limit is None:
                continue
            over = count > z.limit
            if over != self._over_limit[z.id]:
                self._over_limit[z.id] = over
                what = "exceeded" if over else "cleared"
                events.append(
                    Event(
                        site=self.site,
                        stamp_ns=stamp,
                        kind=EventKind.OCCUPANCY_LIMIT,
                        zone=z.id,
                        count=count,
                        detail=f"{what}: {count} in {z.id}, limit {z.limit}",
                    )
                )
        return events

    def over_limit(self, zone_id: str) -> bool:
        """True while the zone's occupancy is above its limit."""
        return self._over_limit.get(zone_id, False)

    # ----------------------------------------------------------------------------------------------- state
    def state_dict(self, tracks: bool = True) -> dict[str, Any]:
        """Everything needed to continue after a restart, as JSON-able values.

        With ``tracks=False``: the totals, the clock, the limit flags and, under ``fresh``, the memory of the tracks
        born or moved to another side since the memory was last saved in full (:meth:`memory_saved`): the part to
        commit with every event, small whatever the crowd. The rest of the memory (:meth:`tracks_dict`) can be
        saved less often and brought up to date with :meth:`replay`; a new track's memory is thus as new as the
        totals from its first event on, so a crossing it makes while the process is down or in the frame the
        process dies with is judged from where it was, as for every track before.
        """
        state: dict[str, Any] = {
            "version": STATE_VERSION,
            "site": self.site,
            "period": self.period,
            "last_stamp_ns": self.last_stamp_ns,
            "last_seq": self.last_seq,
            "lines": {k: [v.n_in, v.n_out] for k, v in self.line_totals.items()},
            "zones": {k: [v.enters, v.exits, v.dwell_total_s, v.max_occupancy] for k, v in self.zone_totals.items()},
            "over_limit": dict(self._over_limit),
        }
        if tracks:
            state["tracks"] = self.tracks_dict()
        else:
            state["fresh"] = self.tracks_dict(self._fresh)
        return state

    def memory_saved(self) -> None:
        """The whole per-track memory was saved: tracks born or moved from now on are ``fresh`` again."""
        self._fresh.clear()

    def tracks_dict(self, only: set[int] | None = None) -> dict[str, Any]:
        """The per-track memory (committed sides, crossings under way, zone entries), as JSON-able values; with
        ``only``, of those tracks."""
        tracks = self._tracks if only is None else {t: self._tracks[t] for t in only if t in self._tracks}
        return {
            str(t_id): {
                "seen": m.last_seen_ns,
                "active": m.last_active_ns,
                "lines": {
                    k: [
                        v.side,
                        v.last_d,
                        v.last_t,
                        v.cross_t,
                        v.pending,
                        [v.born_in_band, v.born_ns, v.born_d, v.born_t, v.handed_over],
                    ]
                    for k, v in m.lines.items()
                },
                "zones": {k: v.enter_ns for k, v in m.zones.items()},
            }
            for t_id, m in tracks.items()
        }

    def load_state(self, state: dict[str, Any], now_ns: int | None = None, ahead_s: float = 2.0) -> None:
        """Continue from :meth:`state_dict` output. Lines and zones no longer configured are ignored; a state
        without ``tracks`` restores no per-track memory but its ``fresh`` tracks (which replace older memory of
        the same tracks, and which :meth:`replay` leaves alone: they are as new as the totals).

        With the host time ``now_ns``, a state whose time lies more than ``ahead_s`` ahead of it (saved after a
        frame from the future) is restored without that time: the totals come back, the stamp and the per-track
        memory (kept on that bad clock) do not, and the clock restarts from the next sane frame.

        Raises:
            ValueError: when the state is of another version or site, or malformed.
        """
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"counter state version {state.get('version')!r} is not {STATE_VERSION}")
        if state.get("site") != self.site:
            raise ValueError(f"counter state of site {state.get('site')!r}, expected {self.site!r}")
        try:
            self.period = state["period"]
            self.last_stamp_ns = None if state["last_stamp_ns"] is None else int(state["last_stamp_ns"])
            last_seq = state.get("last_seq")
            self.last_seq = None if last_seq is None else int(last_seq)
            from_future = False
            if now_ns is not None and self.last_stamp_ns is not None:
                from_future = clamp_to_host(self.last_stamp_ns, now_ns, ahead_s) is None
                if from_future:
                    self.last_stamp_ns = None
                    self.last_seq = None
            for k, (n_in, n_out) in state["lines"].items():
                if k in self.line_totals:
                    self.line_totals[k] = LineTotals(int(n_in), int(n_out))
            for k, (enters, exits, dwell, max_occ) in state["zones"].items():
                if k in self.zone_totals:
                    self.zone_totals[k] = ZoneTotals(int(enters), int(exits), float(dwell), int(max_occ))
            for k, v in state["over_limit"].items():
                if k in self._over_limit:
                    self._over_limit[k] = bool(v)
            lines = set(self.line_totals)
            zones = set(self.zone_totals)
            self._tracks = {}
            fresh = state.get("fresh", {})
            self._restored_fresh = set() if from_future else {int(t) for t in fresh}
            for t_key, m in [*state.get("tracks", {}).items(), *fresh.items()]:
                if from_future:
                    break
                self._tracks[int(t_key)] = _TrackMemory(
                    last_seen_ns=int(m["seen"]),
                    last_active_ns=None if m["active"] is None else int(m["active"]),
                    lines={k: _line_memory(v) for k, v in m["lines"].items() if k in lines},
                    zones={k: _ZoneMemory(int(v)) for k, v in m["zones"].items() if k in zones},
                )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed counter state: {exc}") from exc

    def replay(self, events: Sequence[Event]) -> int:
        """Bring restored per-track memory up to date with events counted after it was saved; returns how many
        applied.

        A ``line_cross`` commits its track to the side it crossed to (``in``: left), with no crossing under way;
        a ``zone_enter`` puts the track in the zone from the event's stamp; a ``zone_exit`` takes it out. So a
        crossing or entry counted after the memory was saved is never counted again after a restart. Events of
        other sites, lines or zones no longer configured, and of tracks restored from ``fresh`` (as new as the
        totals), are skipped. Totals are not touched: they were committed with the events.
        """
        lines = set(self.line_totals)
        zones = set(self.zone_totals)
        applied = 0
        for e in events:
            if e.site != self.site or e.track_id is None or e.track_id in self._restored_fresh:
                continue
            target_known = (e.kind == EventKind.LINE_CROSS and e.line in lines) or (
                e.kind in (EventKind.ZONE_ENTER, EventKind.ZONE_EXIT) and e.zone in zones
            )
            if not target_known:
                continue
            mem = self._tracks.get(e.track_id)
            if mem is None:
                mem = self._tracks[e.track_id] = _TrackMemory(last_seen_ns=e.stamp_ns)
            mem.last_seen_ns = max(mem.last_seen_ns, e.stamp_ns)
            mem.last_active_ns = max(mem.last_active_ns or e.stamp_ns, e.stamp_ns)
            if e.kind == EventKind.LINE_CROSS and e.line is not None:
                line_mem = mem.lines.get(e.line)
                if line_mem is None:
                    line_mem = mem.lines[e.line] = _LineMemory(born_ns=e.stamp_ns)
                line_mem.side = 1 if e.direction == "in" else -1
                # Where the track was is not known any more: the next frame sets it, a crossing needs another.
                line_mem.last_d = line_mem.last_t = line_mem.cross_t = None
                line_mem.pending = None
            elif e.kind == EventKind.ZONE_ENTER and e.zone is not None:
                mem.zones[e.zone] = _ZoneMemory(enter_ns=e.stamp_ns)
            elif e.zone is not None:
                mem.zones.pop(e.zone, None)
            applied += 1
        return applied


def _line_memory(values: list[Any]) -> _LineMemory:
    side, d, t, c = values[:4]
    pending = values[4] if len(values) > 4 else None  # states saved before pending crossings existed have 4
    if pending not in (None, "in", "out"):
        raise ValueError(f"pending crossing direction {pending!r}")
    mem = _LineMemory(int(side), d, t, c, pending)
    if len(values) > 5:  # states saved before handovers existed have 5
        in_band, born_ns, born_d, born_t, handed = values[5]
        mem.born_in_band, mem.born_ns, mem.born_d = bool(in_band), int(born_ns), float(born_d)
        mem.born_t, mem.handed_over = float(born_t), bool(handed)
    return mem


@dataclass
class RollUp:
    """Figures summed over every site a counting consumer follows (people in all buildings)."""

    people: int
    occupancy: int
    n_in: int
    n_out: int
    sites: int


def roll_up(counters: dict[str, SiteCounter]) -> RollUp:
    """Sum active tracks, zone occupancy and line crossings over ``counters``."""
    people = sum(c.active_tracks for c in counters.values())
    occupancy = sum(len(c.occupancy_ids(z.id)) for c in counters.values() for z in c.zones)
    n_in = sum(t.n_in for c in counters.values() for t in c.line_totals.values())
    n_out = sum(t.n_out for c in counters.values() for t in c.line_totals.values())
    return RollUp(people=people, occupancy=occupancy, n_in=n_in, n_out=n_out, sites=len(counters))
