"""Checks of a run's recordings before any service starts, and the log tail of a service that stopped.

``spbtrack demo`` and ``spbtrack eval scene`` replay recordings through separate processes; an error found by the
ingestor would only reach its log in the run folder. :func:`check_recordings` opens every recorded source of the
site first (a pcap's header and first UDP datagrams, a KITTI folder's first frame) and raises
:class:`RecordingError` naming the file, so the console says what is wrong within a second.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from shared.config import KittiSource, PcapSource, SiteConfig


class RecordingError(ValueError):
    """A recording the run cannot replay (missing, unreadable, not of its format, or empty)."""


def _check_readable_file(path: Path, what: str) -> None:
    if not path.exists():
        raise RecordingError(f"{what} {path} does not exist")
    if not path.is_file():
        raise RecordingError(f"{what} {path} is not a file")
    if not os.access(path, os.R_OK):
        raise RecordingError(f"{what} {path} is not readable")


def check_pcap(source: PcapSource) -> None:
    """The pcap of ``source`` exists, has a supported header and at least one UDP datagram (that its filters keep).

    Raises:
        RecordingError: naming the file and what is wrong with it.
    """
    from shared.hesai.pcap import PcapError, PcapReader

    path = Path(source.path)
    _check_readable_file(path, "pcap file")
    try:
        reader = PcapReader(path, udp_port=source.udp_port, src_addr=source.source_ip)
        first = next(iter(reader), None)
    except PcapError as exc:
        raise RecordingError(f"pcap file {path}: {exc}") from None
    except (OSError, ValueError) as exc:
        raise RecordingError(f"pcap file {path} cannot be read: {exc}") from None
    if first is None:
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(reader.skipped.items())) or "none"
        raise RecordingError(
            f"pcap file {path} has no UDP datagram to replay ({reader.records} records read, skipped: {skipped})"
        )


def check_kitti(source: KittiSource) -> None:
    """The folder of ``source`` exists and its first ``.bin`` frame reads as KITTI points.

    Raises:
        RecordingError: naming the folder or file and what is wrong with it.
    """
    from services.ingestor.sources import read_kitti_bin

    folder = Path(source.path)
    if not folder.exists():
        raise RecordingError(f"KITTI folder {folder} does not exist")
    if not folder.is_dir():
        raise RecordingError(f"KITTI folder {folder} is not a folder")
    files = sorted(folder.glob("*.bin"))
    if not files:
        raise RecordingError(f"KITTI folder {folder} has no .bin frames")
    try:
        points = read_kitti_bin(files[0])
    except (OSError, ValueError) as exc:
        raise RecordingError(f"KITTI frame {files[0]} cannot be read: {exc}") from None
    if points.shape[0] == 0:
        raise RecordingError(f"KITTI frame {files[0]} has no points")


def check_recordings(site: SiteConfig) -> None:
    """Check every recorded source of ``site`` (live UDP sources are not checked).

    Raises:
        RecordingError: for the first source that cannot be replayed.
    """
    for sensor in site.sensors:
        src = sensor.source
        try:
            if isinstance(src, PcapSource):
                check_pcap(src)
            elif isinstance(src, KittiSource):
                check_kitti(src)
        except RecordingError as exc:
            raise RecordingError(f"sensor {sensor.id}: {exc}") from None


def log_tail(path: Path, lines: int = 12, max_chars: int = 3000) -> str:
    """The last ``lines`` lines of a service log, JSON records shown as ``LEVEL message``."""
    try:
        with path.open("rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 64 * 1024))
            text = fh.read().decode("utf-8", errors="replace")
    except OSError as exc:
        return f"(no log: {exc})"
    out = []
    for raw in text.splitlines()[-lines:]:
        try:
            rec = json.loads(raw)
        except ValueError:
            out.append(raw)
            continue
        if isinstance(rec, dict) and "msg" in rec:
            line = f"{rec.get('level', '')} {rec['msg']}".strip()
            if rec.get("exc"):
                line += f"\n{rec['exc']}"
            out.append(line)
        else:
            out.append(raw)
    tail = "\n".join(out)
    return tail[-max_chars:]
