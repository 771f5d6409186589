"""Generated scenes end to end: site config, ground truth consistency, pcaps through the real ingest pipeline."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.cli import main as spbtrack
from services.ingestor.frames import AssemblerConfig
from services.ingestor.pipeline import Ingestor, IngestorConfig
from services.simulator.generate import SimulationOptions, crossing_direction, generate
from services.simulator.groundtruth import GroundTruthError, load_ground_truth
from shared.config import load_site
from shared.geometry import points_in_polygon
from shared.hesai.pcap import PcapReader
from shared.sim.scenes import build_scene


def _frames(out: Path) -> list[dict[str, Any]]:
    lines = (out / "ground_truth" / "frames.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def _crossings(out: Path) -> list[dict[str, Any]]:
    lines = (out / "ground_truth" / "crossings.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


@pytest.fixture(scope="module")
def corridor(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("corridor")
    opts = SimulationOptions(scene="corridor", people=8, duration_s=4.0, seed=3)
    report = generate(opts, out, progress=None, workers=1)
    assert report.n_frames == 40 and report.n_sensors == 2
    return out


def test_site_config_loads_and_points_at_the_pcaps(corridor: Path) -> None:
    site = load_site(corridor / "site.yaml")
    scene = build_scene("corridor")
    assert site.site == "corridor"
    assert [s.id for s in site.sensors] == [s.id for s in scene.sensors]
    for cfg, spec in zip(site.sensors, scene.sensors, strict=True):
        assert cfg.model == "qt128" and cfg.clock == "sensor"
        assert cfg.source.kind == "pcap" and Path(cfg.source.path).is_file()
        assert cfg.pose.position_m == spec.position_m and cfg.pose.rotation_deg == spec.rotation_deg
    assert {z.id for z in site.zones} == {z.id for z in scene.zones}
    assert {ln.id for ln in site.lines} == {d.id for d in scene.doors}
    text = (corridor / "site.yaml").read_text()
    assert "pcap/qt_a.pcap" in text and str(corridor) not in text  # relative paths


def test_ground_truth_is_consistent(corridor: Path) -> None:
    frames = _frames(corridor)
    scene = build_scene("corridor")
    meta = json.loads((corridor / "ground_truth" / "scene.json").read_text())
    assert len(frames) == meta["n_frames"] == 40
    assert [f["stamp_ns"] for f in frames] == [meta["first_stamp_ns"] + k * meta["period_ns"] for k in range(40)]
    seen: dict[int, list[int]] = {}
    boxes: dict[tuple[int, int], np.ndarray] = {}
    for f in frames:
        ids = [p["id"] for p in f["people"]]
        assert len(ids) == len(set(ids))
        for p in f["people"]:
            seen.setdefault(p["id"], []).append(f["frame"])
            box = np.asarray(p["box"])
            boxes[(f["frame"], p["id"])] = box
            assert 1.4 < box[5] < 2.05 and abs(box[2] - box[5] / 2) < 0.05 and -np.pi < box[6] <= np.pi
            inside = {z.id for z in scene.zones if points_in_polygon(box[None, :2], np.asarray(z.polygon))[0]}
            assert set(p["zones"]) == inside
        for zone in scene.zones:
            assert f["occupancy"][zone.id] == sum(zone.id in p["zones"] for p in f["people"])
    # Ids persist: each id is present over one contiguous run of frames and moves at walking pace.
    for pid, ks in seen.items():
        assert ks == list(range(ks[0], ks[-1] + 1)), pid
        for k in ks[1:]:
            step = np.linalg.norm(boxes[(k, pid)][:2] - boxes[(k - 1, pid)][:2])
            assert step < 0.3, (pid, k, step)  # < 3 m/s at 10 Hz
    # Crossings match the trajectories: the last step over the segment before the centre is 0.2 m past the line on
    # the side opposite the one it last stood on (0.2 m away or more).
    expected = []
    lines = {ln.id: ln for ln in scene.lines}
    side: dict[tuple[int, str], int] = {}
    last_step: dict[tuple[int, str], tuple[int, str] | None] = {}
    for f in frames[1:]:
        for p in f["people"]:
            before = boxes.get((f["frame"] - 1, p["id"]))
            if before is None:
                continue
            now = np.asarray(p["box"][:2])
            for line_id, line in lines.items():
                key = (p["id"], line_id)
                d = crossing_direction(line, before[:2], now)
                if d is not None:
                    last_step[key] = (f["frame"], d)
                a, b = np.asarray(line.a), np.asarray(line.b)
                u = (b - a) / np.linalg.norm(b - a)
                dist = float(u[0] * (now[1] - a[1]) - u[1] * (now[0] - a[0]))
                if abs(dist) < 0.2:
                    continue
                s_now = 1 if dist > 0 else -1
                step = last_step.get(key)
                if (
                    side.get(key, 0) not in (0, s_now)
                    and step is not None
                    and step[1] == ("in" if s_now > 0 else "out")
                ):
                    expected.append((step[0], line_id, p["id"], step[1]))
                side[key] = s_now
                last_step[key] = None
    got = [(c["frame"], c["line"], c["id"], c["direction"]) for c in _crossings(corridor)]
    assert sorted(got) == sorted(expected)
    assert len(got) >= 1


def test_ground_truth_loader(corridor: Path, tmp_path: Path) -> None:
    gt = load_ground_truth(corridor)
    raw = _frames(corridor)
    assert len(gt.frames) == len(raw) == 40 and gt.period_ns == 100_000_000
    f7 = gt.frames[7]
    assert f7.ids.tolist() == [p["id"] for p in raw[7]["people"]]
    assert np.allclose(f7.boxes, [p["box"] for p in raw[7]["people"]])
    assert set(f7.hits) == {"qt_a", "qt_b"} and f7.visible().sum() <= len(f7.ids)
    assert gt.frame_at(f7.stamp_ns + 3_000_000) is f7  # a scan cut a few ms off the rotation start
    assert gt.frame_at(f7.stamp_ns - 40_000_000) is f7
    assert gt.frame_at(gt.frames[-1].stamp_ns + 200_000_000) is None
    counts = gt.true_counts()
    assert set(counts) == {
        (line, d) for line in ("end_west", "end_east", "office_a", "office_b") for d in ("in", "out")
    }
    assert sum(counts.values()) == len(_crossings(corridor)) >= 1
    broken = tmp_path / "broken"
    shutil.copytree(corridor / "ground_truth", broken / "ground_truth")
    (broken / "ground_truth" / "frames.jsonl").write_text('{"frame": 0}\n')
    with pytest.raises(GroundTruthError, match=r"frames\.jsonl"):
        load_ground_truth(broken)
    with pytest.raises(GroundTruthError, match="cannot read"):
        load_ground_truth(tmp_path / "nowhere")


def test_pcaps_decode_to_points_on_the_people(corridor: Path) -> None:
    site = load_site(corridor / "site.yaml")
    frames = _frames(corridor)
    for j, sensor in enumerate(site.sensors):
        records = list(PcapReader(sensor.source.path))  # type: ignore[union-attr]
        assert len(records) == 40 * 450
        assert {r.src for r in records} == {(f"192.168.1.{201 + j}", 10000)}
        ingest = Ingestor(IngestorConfig(clock="sensor", assembler=AssemblerConfig(cut="packet")))
        decoded = ingest.feed_many([r.payload for r in records], [r.ts_ns for r in records]) + ingest.flush()
        assert ingest.counters.lost_packets == 0
        assert len(decoded) == 40
        pose = sensor.pose.to_pose()
        total_hits = total_in = 0
        for got, truth in zip(decoded, frames, strict=True):
            assert got.stamp_ns - truth["stamp_ns"] < 20_000  # the first firing of the rotation
            assert 80_000 < len(got.points) <= 86_400
            site_xyz = pose.apply(got.points[:, :3])
            for p in truth["people"]:
                hits = p["hits"][sensor.id]
                x, y, z, length, width, h, yaw = p["box"]
                c, s = np.cos(yaw), np.sin(yaw)
                dx, dy = site_xyz[:, 0] - x, site_xyz[:, 1] - y
                lx, ly = dx * c + dy * s, -dx * s + dy * c
                # Margin: the beams sweep past a person up to one rotation after the frame start.
                inside = (
                    (np.abs(lx) < length / 2 + 0.25)
                    & (np.abs(ly) < width / 2 + 0.25)
                    & (site_xyz[:, 2] > 0.1)
                    & (site_xyz[:, 2] < z + h / 2 + 0.05)
                )
                n_in = int(inside.sum())
                if hits >= 30:
                    assert n_in >= 0.7 * hits, (sensor.id, truth["frame"], p["id"], hits, n_in)
                total_hits += hits
                total_in += n_in
        assert total_hits > 500
        assert 0.8 * total_hits < total_in < 1.3 * total_hits


def test_determinism_by_seed_and_worker_count(tmp_path: Path) -> None:
    # Noise chunks of 4 frames: 3 workers cut each of the 2 sensors into 3 pieces, 2 workers keep one per sensor.
    opts = SimulationOptions(scene="office", people=5, duration_s=1.0, seed=11, noise_chunk_frames=4)
    generate(opts, tmp_path / "a", progress=None, workers=1)
    generate(opts, tmp_path / "b", progress=None, workers=3)
    generate(opts.model_copy(update={"seed": 12}), tmp_path / "c", progress=None, workers=2)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 7  # no pieces left behind
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    assert sorted(p.name for p in (tmp_path / "b" / "pcap").iterdir()) == ["qt_east.pcap", "qt_west.pcap"]
    assert (tmp_path / "a" / "pcap" / "qt_west.pcap").read_bytes() != (
        tmp_path / "c" / "pcap" / "qt_west.pcap"
    ).read_bytes()
    # The pieces join into one capture: UDP sequence, IP ids and times run on without a seam.
    ingest = Ingestor(IngestorConfig(clock="sensor", assembler=AssemblerConfig(cut="packet")))
    records = list(PcapReader(tmp_path / "b" / "pcap" / "qt_east.pcap"))
    assert len(records) == 10 * 450
    assert all(b.ts_ns > a.ts_ns for a, b in itertools.pairwise(records))
    decoded = ingest.feed_many([r.payload for r in records], [r.ts_ns for r in records]) + ingest.flush()
    assert len(decoded) == 10
    assert ingest.counters.lost_packets == 0


def test_cli_dual_return_at_5_hz(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "dual"
    code = spbtrack(
        ["simulate", "--scene", "lobby", "--people", "4", "--duration", "0.4", "--seed", "2",
         "--hz", "5", "--dual", "--quiet", "--workers", "1", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "x real time" in printed
    site = load_site(out / "site.yaml")
    assert len(site.sensors) == 3
    records = list(PcapReader(site.sensors[0].source.path))  # type: ignore[union-attr]
    assert len(records) == 2 * 1800  # 2 rotations of 1800 firing rounds (0.2 deg steps), one packet each
    ingest = Ingestor(IngestorConfig(clock="sensor", assembler=AssemblerConfig(cut="packet")))
    decoded = ingest.feed_many([r.payload for r in records], [r.ts_ns for r in records]) + ingest.flush()
    assert len(decoded) == 2
    assert len(decoded[0].points) > 160_000  # 1800 rounds x 96 channels, a few dropouts and duplicates


def test_cli_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert spbtrack(["simulate", "--people", "-1", "--out", str(tmp_path / "x")]) == 2
    assert "people" in capsys.readouterr().err
    assert spbtrack(["simulate", "--site", "two words", "--out", str(tmp_path / "x")]) == 2
    assert "site" in capsys.readouterr().err
    with pytest.raises(ValueError, match="valid"):
        SimulationOptions(scene="garage")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert spbtrack(["simulate", "--duration", "0.1", "--quiet", "--out", str(blocker / "x")]) == 1
    assert "cannot write" in capsys.readouterr().err
