"""Offline decoding of a capture to files: ``spbtrack decode PCAP --out FILE``.

``.npz`` output holds one (N, 4) float32 array per frame (``frame_0000``, ...: x, y, z, intensity); ``.pcd``
output writes one binary PCD v0.7 file per frame (``<stem>_0000.pcd``, ...). ``--profile nebula|sdk`` presets
every option to reproduce that driver (see ``services.ingestor.profiles``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.ingestor.pipeline import IngestFrame, Ingestor, IngestorConfig
from services.ingestor.profiles import profile_configs
from shared.hesai.models import detect_model
from shared.hesai.pcap import PcapReader


class DecodeToolError(ValueError):
    """The capture cannot be decoded as asked (no Hesai packets, unknown model, bad output name)."""


def detect_capture_model(path: str | Path, udp_port: int | None = None, src_addr: str | None = None) -> str:
    """The model of the first supported Hesai packet in a capture."""
    for rec in PcapReader(path, udp_port, src_addr):
        model = detect_model(rec.payload)
        if model is not None:
            return model
    raise DecodeToolError(f"{path}: no supported Hesai packets (QT128 3.2, XT32 6.1, QT64 3.1)")


def decode_capture(
    path: str | Path,
    profile: str = "default",
    model: str | None = None,
    udp_port: int | None = None,
    src_addr: str | None = None,
    **overrides: Any,
) -> tuple[list[IngestFrame], Ingestor]:
    """Decode every frame of a capture with a profile's settings (sensor clock, no replay shift).

    Args:
        path: classic pcap file.
        profile: "default", "nebula" or "sdk".
        model: sensor model, or None to detect it from the packets.
        udp_port: keep only datagrams to this port.
        src_addr: keep only datagrams from this address.
        overrides: decoder or assembler options (e.g. ``firetime_correction=False``).

    Returns:
        The frames in order (the last one is the partial frame at the end of input) and the pipeline, whose
        ``counters`` hold the drops.
    """
    frames, ingestor, _ = decode_capture_report(path, profile, model, udp_port, src_addr, **overrides)
    return frames, ingestor


def decode_capture_report(
    path: str | Path,
    profile: str = "default",
    model: str | None = None,
    udp_port: int | None = None,
    src_addr: str | None = None,
    **overrides: Any,
) -> tuple[list[IngestFrame], Ingestor, dict[str, int]]:
    """:func:`decode_capture` plus the capture records the pcap reader skipped, by reason (``truncated``: the
    file ends inside a record; ``short_link``, ``not_udp``, ...)."""
    model = model or detect_capture_model(path, udp_port, src_addr)
    dec_cfg, asm_cfg = profile_configs(profile, model, **overrides)
    ingestor = Ingestor(IngestorConfig(decoder=dec_cfg, assembler=asm_cfg, clock="sensor", batch_packets=512))
    payloads: list[bytes] = []
    stamps: list[int] = []
    reader = PcapReader(path, udp_port, src_addr)
    for rec in reader:
        payloads.append(rec.payload)
        stamps.append(rec.ts_ns)
    frames = ingestor.feed_many(payloads, stamps)
    frames.extend(ingestor.flush())
    return frames, ingestor, dict(reader.skipped)


def write_pcd(path: str | Path, points: npt.NDArray[np.float32]) -> None:
    """Write (N, 4) x, y, z, intensity as a binary PCD v0.7 file."""
    pts = np.ascontiguousarray(points, dtype="<f4")
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n"
        f"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {pts.shape[0]}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {pts.shape[0]}\nDATA binary\n"
    )
    Path(path).write_bytes(header.encode("ascii") + pts.tobytes())


def read_pcd_xyz(path: str | Path) -> npt.NDArray[np.float32]:
    """x, y, z of a binary PCD file whose first three fields are float32 x y z (as nebula writes them)."""
    data = Path(path).read_bytes()
    marker = b"DATA binary\n"
    at = data.find(marker)
    if at < 0:
        raise ValueError(f"{path}: not a binary PCD file")
    fields = sizes = None
    for line in data[:at].decode("ascii", "replace").splitlines():
        parts = line.split()
        if parts and parts[0] == "FIELDS":
            fields = parts[1:]
        if parts and parts[0] == "SIZE":
            sizes = [int(x) for x in parts[1:]]
    if fields is None or sizes is None or fields[:3] != ["x", "y", "z"] or any(s != 4 for s in sizes):
        raise ValueError(f"{path}: expected 4-byte fields starting x y z, got {fields} {sizes}")
    body = np.frombuffer(data[at + len(marker) :], "<f4")
    return body.reshape(-1, len(fields))[:, :3].copy()


def write_frames(out: str | Path, frames: list[IngestFrame]) -> list[Path]:
    """Write frames as one ``.npz`` (``frame_0000``, ...) or one ``.pcd`` per frame; returns the files written."""
    out = Path(out)
    if out.suffix == ".npz":
        np.savez_compressed(out, **{f"frame_{i:04d}": f.points for i, f in enumerate(frames)})  # type: ignore[arg-type]
        return [out]
    if out.suffix == ".pcd":
        paths = []
        for i, f in enumerate(frames):
            p = out.with_name(f"{out.stem}_{i:04d}.pcd")
            write_pcd(p, f.points)
            paths.append(p)
        return paths
    raise DecodeToolError(f"--out must end in .npz or .pcd, got {out.name!r}")
