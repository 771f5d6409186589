"""Count history: events and per-minute / per-hour aggregates per line and zone, behind a storage interface.

:class:`HistoryStore` is the interface; :class:`SqliteHistory` the default (one embedded file, stdlib ``sqlite3``,
WAL mode). A server database can replace it by implementing the same few methods.

Aggregates are kept per ``(site, kind, target, bucket)``: ``kind`` is ``line`` (columns ``n_in``, ``n_out``) or
``zone`` (``n_enter``, ``n_exit``, ``occupancy_max``); ``bucket_s`` is the bucket's start in Unix seconds (UTC
minute or hour boundary). They are updated in the same transaction as the raw events, so they always agree.

The store also keeps the counting service's live state, as opaque JSON texts in two parts: the *totals* (small)
are committed in ONE transaction with the batch of events that produced them (:meth:`HistoryStore.record_events`
with ``state``), so after a crash at any moment the restored totals equal the stored events and no running count
(``Event.count``) is handed out twice; the *per-track memory* (large: every remembered track) is saved less often
(:meth:`HistoryStore.save_state` with ``tracks``) with a mark of the last event stored before it, and
:meth:`HistoryStore.events_after` gives the events stored since, which the service replays into that memory.
"""

from __future__ import annotations

import csv
import io
import sqlite3
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from shared.messages import Event, EventKind

Resolution = Literal["minute", "hour"]
TargetKind = Literal["line", "zone"]
RESOLUTION_S: dict[str, int] = {"minute": 60, "hour": 3600}


@dataclass(frozen=True)
class AggregateRow:
    """One bucket of one line or zone."""

    site: str
    kind: str
    target: str
    resolution: str
    bucket_s: int
    n_in: int
    n_out: int
    n_enter: int
    n_exit: int
    occupancy_max: int


CSV_COLUMNS = [f for f in AggregateRow.__dataclass_fields__]


def rows_to_csv(rows: Sequence[AggregateRow]) -> str:
    """CSV text (header line first) of aggregate rows."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in rows:
        writer.writerow([getattr(r, c) for c in CSV_COLUMNS])
    return buf.getvalue()


def rows_to_json(rows: Sequence[AggregateRow]) -> list[dict[str, object]]:
    """Aggregate rows as JSON-able dicts."""
    return [asdict(r) for r in rows]


class HistoryStore(ABC):
    """Where count history lives."""

    @abstractmethod
    def record_events(self, events: Sequence[Event], state: str | None = None, tracks: str | None = None) -> None:
        """Store events and fold them into the aggregates; with ``state`` (the totals) and ``tracks`` (the
        per-track memory, marked as including these events), save them too; all in one transaction."""

    @abstractmethod
    def save_state(self, state: str, tracks: str | None = None) -> None:
        """Replace the saved totals (JSON text) and, with ``tracks``, the per-track memory, in one transaction.

        The per-track memory is marked with the last event stored so far (see :meth:`events_after`).
        """

    @abstractmethod
    def load_state(self) -> str | None:
        """The saved totals, or None when none were saved."""

    @abstractmethod
    def load_tracks(self) -> tuple[str, int] | None:
        """The saved per-track memory and its mark, or None when none was saved."""

    @abstractmethod
    def events_after(self, mark: int, limit: int = 1_000_000) -> list[Event]:
        """Events stored after the per-track memory of ``mark`` was saved, in the order they were stored."""

    @abstractmethod
    def record_occupancy(self, site: str, zone: str, stamp_ns: int, count: int) -> None:
        """Fold an occupancy sample into the zone's ``occupancy_max`` aggregates."""

    @abstractmethod
    def aggregates(
        self,
        site: str | None,
        resolution: Resolution,
        since_s: int,
        until_s: int,
        kind: TargetKind | None = None,
        target: str | None = None,
    ) -> list[AggregateRow]:
        """Buckets with ``since_s <= bucket_s < until_s``, ordered by site, kind, target, bucket."""

    @abstractmethod
    def events(self, site: str | None, since_ns: int, until_ns: int, limit: int = 10_000) -> list[Event]:
        """Stored events with ``since_ns <= stamp_ns < until_ns`` in stamp order."""

    @abstractmethod
    def prune(self, before_ns: int) -> int:
        """Delete raw events older than ``before_ns`` (aggregates stay; the newest event is always kept, so that
        the marks of :meth:`events_after` never repeat); returns how many."""

    @abstractmethod
    def close(self) -> None:
        """Release the storage."""


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS events (
    site TEXT NOT NULL, stamp_ns INTEGER NOT NULL, kind TEXT NOT NULL, zone TEXT, line TEXT,
    track_id INTEGER, direction TEXT, count INTEGER, dwell_s REAL, detail TEXT NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS events_site_stamp ON events (site, stamp_ns);
CREATE TABLE IF NOT EXISTS aggregates (
    site TEXT NOT NULL, kind TEXT NOT NULL, target TEXT NOT NULL, resolution TEXT NOT NULL, bucket_s INTEGER NOT NULL,
    n_in INTEGER NOT NULL DEFAULT 0, n_out INTEGER NOT NULL DEFAULT 0,
    n_enter INTEGER NOT NULL DEFAULT 0, n_exit INTEGER NOT NULL DEFAULT 0,
    occupancy_max INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (site, kind, target, resolution, bucket_s)
);
CREATE TABLE IF NOT EXISTS live_state (
    id INTEGER PRIMARY KEY CHECK (id = 1), saved_ns INTEGER NOT NULL, state TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS live_tracks (
    id INTEGER PRIMARY KEY CHECK (id = 1), saved_ns INTEGER NOT NULL, mark INTEGER NOT NULL, state TEXT NOT NULL
);
"""

# The mark of a per-track memory is the rowid of the last event stored before it. SQLite hands out rowid
# max(rowid) + 1, so rowids only grow while the newest row is kept: prune never deletes it.
_SAVE_TRACKS = """
INSERT INTO live_tracks (id, saved_ns, mark, state) VALUES (1, ?, (SELECT COALESCE(MAX(rowid), 0) FROM events), ?)
ON CONFLICT (id) DO UPDATE SET saved_ns = excluded.saved_ns, mark = excluded.mark, state = excluded.state
"""

_SAVE_STATE = """
INSERT INTO live_state (id, saved_ns, state) VALUES (1, ?, ?)
ON CONFLICT (id) DO UPDATE SET saved_ns = excluded.saved_ns, state = excluded.state
"""

_UPSERT = """
INSERT INTO aggregates (site, kind, target, resolution, bucket_s, n_in, n_out, n_enter, n_exit, occupancy_max)
VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
ON CONFLICT (site, kind, target, resolution, bucket_s) DO UPDATE SET
    n_in = n_in + excluded.n_in, n_out = n_out + excluded.n_out,
    n_enter = n_enter + excluded.n_enter, n_exit = n_exit + excluded.n_exit,
    occupancy_max = max(occupancy_max, excluded.occupancy_max)
"""

SCHEMA_VERSION = "1"


class SqliteHistory(HistoryStore):
    """:class:`HistoryStore` in one SQLite file (``":memory:"`` for a throw-away store). Thread-safe.

    Raises:
        ValueError: when the file holds a history of another schema version.
    """

    def __init__(self, path: Path | str) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)
        row = self._db.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
        if row is None:
            self._db.execute("INSERT INTO meta (key, value) VALUES ('schema', ?)", (SCHEMA_VERSION,))
        elif row[0] != SCHEMA_VERSION:
            raise ValueError(f"history {self.path} has schema {row[0]}, this build reads {SCHEMA_VERSION}")

    @staticmethod
    def _agg_rows(
        site: str, kind: str, target: str, stamp_ns: int, values: tuple[int, int, int, int, int]
    ) -> list[tuple[object, ...]]:
        out: list[tuple[object, ...]] = []
        for res, size_s in RESOLUTION_S.items():
            bucket = (stamp_ns // 1_000_000_000) // size_s * size_s
            out.append((site, kind, target, res, bucket, *values))
        return out

    def record_events(self, events: Sequence[Event], state: str | None = None, tracks: str | None = None) -> None:
        if not events:
            if state is not None:
                self.save_state(state, tracks)
            return
        ev_rows = []
        agg_rows: list[tuple[object, ...]] = []
        for e in events:
            ev_rows.append(
                (
                    e.site,
                    e.stamp_ns,
                    e.kind.value,
                    e.zone,
                    e.line,
                    e.track_id,
                    e.direction,
                    e.count,
                    e.dwell_s,
                    e.detail,
                )
            )
            if e.kind == EventKind.LINE_CROSS and e.line is not None:
                vals = (1, 0, 0, 0, 0) if e.direction == "in" else (0, 1, 0, 0, 0)
                agg_rows += self._agg_rows(e.site, "line", e.line, e.stamp_ns, vals)
            elif e.kind == EventKind.ZONE_ENTER and e.zone is not None:
                agg_rows += self._agg_rows(e.site, "zone", e.zone, e.stamp_ns, (0, 0, 1, 0, e.count or 0))
            elif e.kind == EventKind.ZONE_EXIT and e.zone is not None:
                agg_rows += self._agg_rows(e.site, "zone", e.zone, e.stamp_ns, (0, 0, 0, 1, 0))
        with self._lock:
            self._db.execute("BEGIN")
            try:
                self._db.executemany(
                    "INSERT INTO events (site, stamp_ns, kind, zone, line, track_id, direction, count, dwell_s, "
                    "detail) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    ev_rows,
                )
                self._db.executemany(_UPSERT, agg_rows)
                if state is not None:
                    self._db.execute(_SAVE_STATE, (time.time_ns(), state))
                if tracks is not None:
                    self._db.execute(_SAVE_TRACKS, (time.time_ns(), tracks))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def save_state(self, state: str, tracks: str | None = None) -> None:
        now = time.time_ns()
        with self._lock:
            if tracks is None:
                self._db.execute(_SAVE_STATE, (now, state))
                return
            self._db.execute("BEGIN")
            try:
                self._db.execute(_SAVE_STATE, (now, state))
                self._db.execute(_SAVE_TRACKS, (now, tracks))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def load_state(self) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT state FROM live_state WHERE id = 1").fetchone()
        return None if row is None else str(row[0])

    def load_tracks(self) -> tuple[str, int] | None:
        with self._lock:
            row = self._db.execute("SELECT state, mark FROM live_tracks WHERE id = 1").fetchone()
        return None if row is None else (str(row[0]), int(row[1]))

    def events_after(self, mark: int, limit: int = 1_000_000) -> list[Event]:
        sql = (
            "SELECT site, stamp_ns, kind, zone, line, track_id, direction, count, dwell_s, detail FROM events "
            "WHERE rowid > ? ORDER BY rowid LIMIT ?"
        )
        with self._lock:
            rows = self._db.execute(sql, (int(mark), int(limit))).fetchall()
        return [_event_of(r) for r in rows]

    def record_occupancy(self, site: str, zone: str, stamp_ns: int, count: int) -> None:
        rows = self._agg_rows(site, "zone", zone, stamp_ns, (0, 0, 0, 0, int(count)))
        with self._lock:
            self._db.execute("BEGIN")
            try:
                self._db.executemany(_UPSERT, rows)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def aggregates(
        self,
        site: str | None,
        resolution: Resolution,
        since_s: int,
        until_s: int,
        kind: TargetKind | None = None,
        target: str | None = None,
    ) -> list[AggregateRow]:
        if resolution not in RESOLUTION_S:
            raise ValueError(f"resolution must be one of {sorted(RESOLUTION_S)}, got {resolution!r}")
        sql = (
            "SELECT site, kind, target, resolution, bucket_s, n_in, n_out, n_enter, n_exit, occupancy_max "
            "FROM aggregates WHERE resolution = ? AND bucket_s >= ? AND bucket_s < ?"
        )
        params: list[object] = [resolution, int(since_s), int(until_s)]
        for col, value in (("site", site), ("kind", kind), ("target", target)):
            if value is not None:
                sql += f" AND {col} = ?"
                params.append(value)
        sql += " ORDER BY site, kind, target, bucket_s"
        with self._lock:
            rows = self._db.execute(sql, params).fetchall()
        return [AggregateRow(*r) for r in rows]

    def events(self, site: str | None, since_ns: int, until_ns: int, limit: int = 10_000) -> list[Event]:
        sql = (
            "SELECT site, stamp_ns, kind, zone, line, track_id, direction, count, dwell_s, detail FROM events "
            "WHERE stamp_ns >= ? AND stamp_ns < ?"
        )
        params: list[object] = [int(since_ns), int(until_ns)]
        if site is not None:
            sql += " AND site = ?"
            params.append(site)
        sql += " ORDER BY stamp_ns, rowid LIMIT ?"
        params.append(int(limit))
        with self._lock:
            rows = self._db.execute(sql, params).fetchall()
        return [_event_of(r) for r in rows]

    def prune(self, before_ns: int) -> int:
        with self._lock:
            cur = self._db.execute(
                "DELETE FROM events WHERE stamp_ns < ? AND rowid < (SELECT MAX(rowid) FROM events)", (int(before_ns),)
            )
            return int(cur.rowcount)

    def close(self) -> None:
        with self._lock:
            self._db.close()


def _event_of(r: tuple[Any, ...]) -> Event:
    """The Event of one ``events`` row (columns in their table order)."""
    return Event(
        site=r[0],
        stamp_ns=r[1],
        kind=EventKind(r[2]),
        zone=r[3],
        line=r[4],
        track_id=r[5],
        direction=r[6],
        count=r[7],
        dwell_s=r[8],
        detail=r[9],
    )
