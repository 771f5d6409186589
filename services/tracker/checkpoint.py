"""Tracker checkpoints: the tracker core's state plus the service's own, in one versioned msgpack file.

Layout: a msgpack map ``{"format": "spbtrack-tracker-checkpoint", "version": 1, "site": ..., "saved_ns": ...,
"service": {...}, "tracker": <Tracker.state_dict()>}``. numpy arrays are stored as ``{"__nd__": true, "dtype",
"shape", "data"}`` maps (little-endian numeric dtypes only; nothing is ever unpickled). Files are replaced
atomically, so a crash mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np

from services.tracker.core import Tracker
from shared.atomic import atomic_write_bytes
from shared.clock import clamp_to_host

if TYPE_CHECKING:
    from services.tracker.service import TrackerServiceConfig
    from services.tracker.site import SiteTracker

log = logging.getLogger(__name__)

FORMAT = "spbtrack-tracker-checkpoint"
VERSION = 1
_DTYPES = frozenset({"<f8", "<f4", "<i8", "<i4", "|b1", "<u8", "<u4"})
MAX_CHECKPOINT_BYTES = 512 * 1024 * 1024


class CheckpointError(ValueError):
    """A checkpoint file could not be read or is not one this build understands."""


def _pack(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        if a.dtype.str not in _DTYPES:
            raise CheckpointError(f"cannot store arrays of dtype {a.dtype}")
        return {"__nd__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(value, dict):
        return {str(k): _pack(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_pack(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _unpack(value: Any) -> Any:
    if isinstance(value, dict):
        if value.get("__nd__") is True:
            dtype = value.get("dtype")
            shape = value.get("shape")
            data = value.get("data")
            if dtype not in _DTYPES or not isinstance(shape, list) or not isinstance(data, bytes):
                raise CheckpointError(f"malformed array in checkpoint (dtype {dtype!r})")
            n = int(np.prod(shape)) if shape else 1
            if n * np.dtype(dtype).itemsize != len(data):
                raise CheckpointError(f"array of shape {shape} does not match its {len(data)} bytes")
            return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
        return {k: _unpack(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_unpack(v) for v in value]
    return value


def encode_checkpoint(site: str, saved_ns: int, tracker_state: dict[str, Any], service: dict[str, Any]) -> bytes:
    """The bytes of a checkpoint."""
    body = {
        "format": FORMAT,
        "version": VERSION,
        "site": site,
        "saved_ns": int(saved_ns),
        "service": service,
        "tracker": tracker_state,
    }
    out: bytes = msgpack.packb(_pack(body), use_bin_type=True)
    return out


def decode_checkpoint(data: bytes, site: str) -> dict[str, Any]:
    """Parse checkpoint bytes written for ``site``.

    Raises:
        CheckpointError: not a checkpoint, another version, another site, or malformed.
    """
    if len(data) > MAX_CHECKPOINT_BYTES:
        raise CheckpointError(f"checkpoint of {len(data)} bytes exceeds {MAX_CHECKPOINT_BYTES}")
    try:
        raw = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_refuse_ext)
    except CheckpointError:
        raise
    except Exception as exc:
        raise CheckpointError(f"checkpoint is not valid msgpack: {exc}") from exc
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError("not a tracker checkpoint")
    if raw.get("version") != VERSION:
        raise CheckpointError(f"checkpoint version {raw.get('version')!r}; this build reads {VERSION}")
    if raw.get("site") != site:
        raise CheckpointError(f"checkpoint of site {raw.get('site')!r}, expected {site!r}")
    body: dict[str, Any] = _unpack(raw)
    if not isinstance(body.get("tracker"), dict) or not isinstance(body.get("service"), dict):
        raise CheckpointError("checkpoint lacks the tracker or service state")
    return body


def _refuse_ext(code: int, data: bytes) -> Any:
    raise CheckpointError(f"msgpack extension type {code} is not allowed in a checkpoint")


def save_checkpoint(
    path: Path, site: str, saved_ns: int, tracker_state: dict[str, Any], service: dict[str, Any]
) -> int:
    """Write a checkpoint atomically; returns its size in bytes."""
    data = encode_checkpoint(site, saved_ns, tracker_state, service)
    atomic_write_bytes(path, data)
    return len(data)


def load_checkpoint(path: Path, site: str) -> dict[str, Any] | None:
    """Read the checkpoint at ``path``; None when there is none.

    Raises:
        CheckpointError: when the file exists but cannot be used.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    return decode_checkpoint(data, site)


class TrackerCheckpoints:
    """Restore and write one site tracker's checkpoint (the :class:`SiteTracker` state plus its output seq).

    Args:
        cfg: the service config (path, period, output rate, id and seq margins, clock window).
        site_id: the site the checkpoint belongs to.
        core: the site's pipeline, whose state is restored into and saved from.
    """

    def __init__(self, cfg: TrackerServiceConfig, site_id: str, core: SiteTracker) -> None:
        self.cfg = cfg
        self.site_id = site_id
        self.core = core

    @property
    def tracker(self) -> Tracker:
        """The site's tracker core."""
        return self.core.tracker

    def restore(self) -> bool:
        """Load the checkpoint into the core; True when one was restored (False: none, or not usable)."""
        path = self.cfg.checkpoint_path
        if path is None:
            return False
        try:
            body = load_checkpoint(path, self.site_id)
        except CheckpointError as exc:
            log.error("checkpoint %s not restored, starting fresh: %s", path, exc)
            self._skip_unknown_ids()
            return False
        if body is None:
            return False
        now_ns = time.time_ns()
        try:
            # The running config wins over the one stored with the state.
            state = {**body["tracker"], "config": self.cfg.tracker.model_dump(mode="json")}
            svc = body["service"]
            saved_ns = int(body.get("saved_ns", now_ns))
            self._clamp_restored_time(state, min(saved_ns, now_ns), now_ns)
            seq = int(svc.get("seq", 0))
            if not svc.get("clean", False):
                # The process died after this checkpoint: ids born since then are unknown, so skip past them
                # (ids are never reused), and so are the seqs published since (never republished).
                state["next_id"] = int(state["next_id"]) + self.cfg.restore_id_gap
                seq += self._seq_skip(saved_ns, now_ns)
            tracker = Tracker.from_state_dict(state)
            sensors = {int(k): [str(x) for x in v] for k, v in svc.get("track_sensors", {}).items()}
            max_id = int(svc.get("max_id_seen", 0))
        except (ValueError, TypeError, KeyError) as exc:
            log.error("checkpoint %s not usable, starting fresh: %s", path, exc)
            self._skip_unknown_ids()
            return False
        if not svc.get("clean", False):
            log.warning("unclean stop before this start: track ids and TrackFrame seq skip ahead (seq %d)", seq)
        self.core.restore(tracker, seq, sensors, max_id)
        log.info(
            "checkpoint restored from %s: %d live tracks, stamp %s, seq %d",
            path,
            tracker.num_live,
            tracker.stamp_ns,
            seq,
        )
        return True

    def _seq_skip(self, saved_ns: int, now_ns: int) -> int:
        """How far ``seq`` skips after an unclean stop: more than can have been published since the checkpoint.

        At most one TrackFrame per slot goes out, at the output rate (bursts of released slots included, twice
        the rate is a safe bound), during at most the time since the checkpoint was written; one checkpoint period
        and ``restore_seq_margin`` cover a host clock that moved in between.
        """
        elapsed_s = max(0.0, (now_ns - saved_ns) / 1e9) + self.cfg.checkpoint_period_s
        return math.ceil(2.0 * elapsed_s * self.cfg.rate_hz) + self.cfg.restore_seq_margin

    def _clamp_restored_time(self, state: dict[str, Any], ref_ns: int, now_ns: int) -> None:
        """Restore a checkpoint without a tracker time from the future (the tracks and ids are kept).

        A checkpoint saved after a frame stamped ahead of the host clock would hold the site's clock there: every
        real input after the restart would be late. The stored time is dropped (the clock starts afresh from the
        next input) and the tracks' times are brought back to the checkpoint's wall time at the latest.
        """
        stamp = state.get("stamp_ns")
        if stamp is None or clamp_to_host(int(stamp), now_ns, self.cfg.clock.ahead_s) is not None:
            return
        log.warning(
            "checkpoint tracker time %.3f s ahead of the host clock: restored without it (tracks and ids kept)",
            (int(stamp) - now_ns) / 1e9,
            extra={"reason": "clock"},
        )
        state["stamp_ns"] = None
        for name in ("born_ns", "updated_ns"):
            if name in state:
                state[name] = np.minimum(np.asarray(state[name], dtype=np.int64), np.int64(ref_ns))

    def _skip_unknown_ids(self) -> None:
        """Start a fresh tracker's ids past any id an earlier instance can have given out.

        A checkpoint file exists but cannot be used, so the ids already published are unknown; ids are never
        reused, so new ones start at the current Unix time in milliseconds (an earlier instance would have had to
        give out more than one id per millisecond of its life to reach it).
        """
        state = self.tracker.state_dict()
        state["next_id"] = max(int(state["next_id"]), time.time_ns() // 1_000_000)
        self.core.tracker = Tracker.from_state_dict(state)
        # The same for the output seq: fewer than one TrackFrame per millisecond was ever published.
        self.core.seq = max(self.core.seq, time.time_ns() // 1_000_000)
        log.warning("track ids and seq start at %d (the checkpoint's are unknown)", state["next_id"])

    def save(self, clean: bool = False) -> None:
        """Write the checkpoint now (atomically); ``clean`` marks the last one of an orderly stop.

        Raises:
            OSError: the file could not be written.
            CheckpointError: the state cannot be stored.
        """
        path = self.cfg.checkpoint_path
        if path is None:
            return
        tracker_state, site_state = self.core.state()
        service = {**site_state, "clean": clean}
        save_checkpoint(path, self.site_id, time.time_ns(), tracker_state, service)
