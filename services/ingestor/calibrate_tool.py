"""``spbtrack calibrate``: a static sensor's height, roll and pitch from the floor plane in a recording.

The floor fit and the site alignment are the library :mod:`shared.calibration` (``floor``, ``align``); this
command reads the recordings and prints the pose blocks. Yaw and the x, y position cannot be seen from a floor:
set them by hand from the plan, or by aligning two sensors' floors and walls (``--align``).

``spbtrack calibrate --align --config SITE.yaml [RECORDINGS...]``: the full pose (yaw, x, y, height, roll, pitch) of
every sensor of a site against a reference sensor, from recordings of the overlapping static sensors and the rough
poses in the site config; prints one pose block per sensor and the residuals, and exits non-zero when a sensor could
not be aligned (too little overlap).

The command's parser is in :mod:`services.ingestor.cli` (``--help`` imports no numpy).

Inputs: a Hesai pcap (decoded by the ingest pipeline), a KITTI-style ``.bin`` (float32 x, y, z, intensity), a
``.npy`` array ``(N, >= 3)``, or live PointFrames of one sensor over Zenoh.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.calibration.floor import CalibrationError, fit_floor, pose_block, pose_from_floor

FloatArray = npt.NDArray[np.float64]


def load_points(path: Path, model: str | None = None, frames: int = 10) -> FloatArray:
    """Points of a recording: a pcap (first ``frames`` frames), a ``.bin`` or a ``.npy`` file."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return np.asarray(np.load(path, allow_pickle=False), dtype=np.float64)
    if suffix == ".bin":
        return np.fromfile(path, dtype=np.float32).reshape(-1, 4).astype(np.float64)
    if suffix in (".pcap", ".cap"):
        from services.ingestor.decode_tool import decode_capture

        decoded, _ = decode_capture(path, model=model)
        chosen = [f.points[:, :3] for f in decoded if len(f.points)][:frames]
        if not chosen:
            raise CalibrationError(f"{path}: no frames decoded")
        return np.concatenate(chosen).astype(np.float64)
    raise ValueError(f"unsupported recording {path}: use .pcap, .bin (KITTI) or .npy")


def load_frames(path: Path, model: str | None = None, frames: int = 10) -> list[FloatArray]:
    """Up to ``frames`` complete frames of a recording, one (N, 3) array each (a ``.npy``/``.bin`` is one frame).

    A pcap is decoded only as far as needed; partial scans (the file's first and last) are left out.
    """
    suffix = path.suffix.lower()
    if suffix in (".npy", ".bin"):
        return [load_points(path)[:, :3]]
    if suffix not in (".pcap", ".cap"):
        raise ValueError(f"unsupported recording {path}: use .pcap, .bin (KITTI) or .npy")
    from services.ingestor.decode_tool import detect_capture_model
    from services.ingestor.pipeline import Ingestor, IngestorConfig
    from services.ingestor.profiles import profile_configs
    from shared.hesai.pcap import PcapReader

    out: list[FloatArray] = []
    try:
        dec_cfg, asm_cfg = profile_configs("default", model or detect_capture_model(path))
        ingestor = Ingestor(IngestorConfig(decoder=dec_cfg, assembler=asm_cfg, clock="sensor", batch_packets=512))
        for rec in PcapReader(path):
            for fr in ingestor.feed(rec.payload, rec.ts_ns):
                if fr.complete and len(fr.points):
                    out.append(fr.points[:, :3].astype(np.float64))
            if len(out) >= frames:
                break
        if len(out) < frames:
            out.extend(f.points[:, :3].astype(np.float64) for f in ingestor.flush() if f.complete and len(f.points))
    except ValueError as exc:  # not a pcap, no Hesai packets, unknown model
        msg = str(exc)
        raise CalibrationError(msg if str(path) in msg else f"{path}: {msg}") from exc
    if not out:
        raise CalibrationError(f"{path}: no complete frames decoded")
    return out[:frames]


def live_points(endpoint: list[str], site: str, sensor: str, frames: int, timeout_s: float) -> FloatArray:
    """Points of ``frames`` PointFrames of one sensor received over Zenoh."""
    from shared import keys
    from shared.codec import CodecError, decode
    from shared.config import TransportConfig
    from shared.messages import PointFrame
    from shared.transport import open_transport

    chunks: list[npt.NDArray[np.float32]] = []
    with open_transport(TransportConfig(connect=endpoint)) as t:
        sub = t.subscribe(keys.points_key(site, sensor), "ring", 2)
        deadline = time.monotonic() + timeout_s
        while len(chunks) < frames and time.monotonic() < deadline:
            s = sub.recv(0.5)
            if s is None:
                continue
            try:
                chunks.append(decode(s.payload, PointFrame).points[:, :3])
            except CodecError:
                continue
    if not chunks:
        raise CalibrationError(f"no PointFrames of {site}/{sensor} within {timeout_s} s")
    return np.concatenate(chunks).astype(np.float64)


def run_calibrate(args: argparse.Namespace) -> int:
    """``spbtrack calibrate`` (the arguments of its parser in :mod:`services.ingestor.cli`); the exit code."""
    if args.align:
        return _cmd_align(args)
    if len(args.recording) > 1:
        print("give one recording (several only with --align)", file=sys.stderr)
        return 2
    try:
        if args.recording:
            pts = load_points(args.recording[0], args.model, args.frames)
        elif args.site and args.sensor:
            pts = live_points(args.connect, args.site, args.sensor, args.frames, args.timeout_s)
        else:
            print("give a recording (pcap, .bin, .npy) or --site and --sensor for live frames", file=sys.stderr)
            return 2
        fit = fit_floor(
            pts, args.max_tilt_deg, args.threshold_m, args.iterations, mount=args.mount, min_height_m=args.min_height_m
        )
    except (CalibrationError, ValueError, OSError) as exc:
        print(f"calibration failed: {exc}", file=sys.stderr)
        return 1
    est = pose_from_floor(fit)
    print(
        f"# floor: {fit.inliers} of {fit.points} points within {args.threshold_m} m, rms {fit.rms_m * 100:.1f} cm; "
        f"normal in the sensor frame ({fit.normal[0]:.4f}, {fit.normal[1]:.4f}, {fit.normal[2]:.4f})"
    )
    print(f"# height {est.height_m:.3f} m, roll {est.roll_deg:.2f} deg, pitch {est.pitch_deg:.2f} deg")
    print(pose_block(est, args.x_m, args.y_m, args.yaw_deg), end="")
    return 0


def align_recordings(
    site_sensors: Sequence[str], items: Sequence[Path], pcap_sources: dict[str, Path]
) -> dict[str, Path]:
    """Which recording belongs to which sensor for ``--align``.

    ``items`` may be empty (the config's pcap sources), one folder (``pcap/<sensor>.pcap`` as written by
    ``spbtrack simulate``, or ``<sensor>.pcap``), files named after their sensor, or ``SENSOR=PATH`` pairs.

    Raises:
        ValueError: a recording of an unknown sensor, or a missing file.
    """
    out: dict[str, Path] = {}
    if not items:
        out = {s: pcap_sources[s] for s in site_sensors if s in pcap_sources}
    elif len(items) == 1 and items[0].is_dir():
        folder = items[0]
        for s in site_sensors:
            for cand in (folder / "pcap" / f"{s}.pcap", folder / f"{s}.pcap"):
                if cand.is_file():
                    out[s] = cand
                    break
        if not out:
            raise ValueError(f"{folder}: no pcap/<sensor>.pcap or <sensor>.pcap for the sensors {list(site_sensors)}")
    else:
        for item in items:
            sid, sep, path = str(item).partition("=")
            sid, rec = (sid, Path(path)) if sep else (item.stem, item)
            if sid not in site_sensors:
                raise ValueError(f"{item}: no sensor {sid!r} in the site config (sensors: {list(site_sensors)})")
            out[sid] = rec
    for sid, rec in out.items():
        if not rec.is_file():
            raise ValueError(f"sensor {sid}: recording {rec} not found")
    return out


def _cmd_align(args: argparse.Namespace) -> int:
    from shared.calibration.align import AlignmentError, AlignOptions, align_site
    from shared.config import ConfigError, PcapSource, load_site, read_yaml

    config = args.config
    if config is None and len(args.recording) == 1 and (args.recording[0] / "site.yaml").is_file():
        config = args.recording[0] / "site.yaml"
    if config is None:
        print("calibrate --align: give --config SITE.yaml with the sensors' rough poses", file=sys.stderr)
        return 2
    try:
        site = load_site(config)
        sources = {s.id: Path(s.source.path) for s in site.sensors if isinstance(s.source, PcapSource)}
        ids = [s.id for s in site.sensors]
        recordings = align_recordings(ids, args.recording, sources)
        overrides: dict[str, float | int] = {"yaw_search_deg": args.yaw_search_deg}
        if args.min_mutual_inliers is not None:
            overrides["min_mutual_inliers"] = args.min_mutual_inliers
        if args.min_inlier_fraction is not None:
            overrides["min_inlier_fraction"] = args.min_inlier_fraction
        options = AlignOptions.model_validate(overrides)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"calibrate --align: {exc}", file=sys.stderr)
        return 2
    if len(recordings) < 2:
        print(
            f"calibrate --align: needs recordings of two or more sensors, found {sorted(recordings)} "
            f"(sensors in {config}: {ids})",
            file=sys.stderr,
        )
        return 2
    reference = args.reference or next(s for s in ids if s in recordings)
    if reference not in recordings:
        print(f"calibrate --align: no recording of the reference sensor {reference!r}", file=sys.stderr)
        return 2
    rough = {s.id: s.pose.to_pose() for s in site.sensors}
    try:
        frames = {sid: load_frames(recordings[sid], args.model, args.frames) for sid in ids if sid in recordings}
        results = align_site(frames, rough, reference, options)
    except (AlignmentError, CalibrationError, ValueError, OSError) as exc:
        print(f"alignment failed: {exc}", file=sys.stderr)
        return 1
    failed = [r for r in results if not r.ok]
    print(f"# site {site.site}: {len(results)} sensors aligned to {reference} ({args.frames} frames each)")
    for r in results:
        x, y, z = r.pose.position_m
        roll, pitch, yaw = r.pose.rotation_deg
        if r.reference:
            print(f"# {r.sensor}: reference (yaw, x, y as configured); floor rms {r.floor_rms_m * 100:.1f} cm")
        elif r.icp is not None:
            weak = ""
            if r.icp.weak_direction is not None:
                wx, wy = r.icp.weak_direction
                weak = f"; WARNING: position along ({wx:.2f}, {wy:.2f}) is weakly constrained (few cross walls)"
            status = "" if r.ok else "ALIGNMENT FAILED: "
            print(
                f"# {r.sensor}: {status}residual rms {r.icp.rms_m * 100:.1f} cm, {r.icp.inlier_fraction:.0%} "
                f"of wall points are inliers ({r.icp.mutual_inliers} mutual); floor rms "
                f"{r.floor_rms_m * 100:.1f} cm{weak}"
            )
        if not r.ok:
            print(f"# {r.sensor}: ALIGNMENT FAILED: {r.message}")
            print(f"calibrate --align: {r.sensor}: {r.message}", file=sys.stderr)
            continue
        print(
            f"{r.sensor}:\n  pose:\n    position_m: [{x:.3f}, {y:.3f}, {z:.3f}]\n"
            f"    rotation_deg: [{roll:.2f}, {pitch:.2f}, {yaw:.2f}]"
        )
    if args.out is not None:
        raw = read_yaml(config)
        poses = {r.sensor: r.pose for r in results if r.ok}
        for s in raw.get("sensors", []):
            if s.get("id") in poses:
                p = poses[s["id"]]
                s["pose"] = {
                    "position_m": [round(v, 4) for v in p.position_m],
                    "rotation_deg": [round(v, 3) for v in p.rotation_deg],
                }
        import yaml

        args.out.write_text(yaml.safe_dump(raw, sort_keys=False), encoding="utf-8")
        print(f"# site config with the aligned poses: {args.out}")
    if failed:
        print(f"calibrate --align: {len(failed)} of {len(results)} sensors not aligned", file=sys.stderr)
        return 1
    return 0
