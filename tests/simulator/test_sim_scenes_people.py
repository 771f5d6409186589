"""Scenes (geometry, doors, lines, zones), the batched pcap writer, the body model and the walkers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.simulator.generate import crossing_direction
from services.simulator.pcap_batch import BatchPcapWriter
from shared.config import LineConfig, ZoneConfig
from shared.hesai.pcap import PcapReader, PcapWriter
from shared.sim.people import (
    BodyArrays,
    BodyParams,
    WalkerOptions,
    WalkerSimulation,
    pose_bodies,
    posed_boxes,
)
from shared.sim.scenes import SCENES, build_scene, check_scene, segment_blocked


def test_batch_writer_is_byte_identical_to_the_ingestor_writer(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    payloads = rng.integers(0, 256, (301, 1127), dtype=np.uint8)
    ts = 1_767_258_000_000_000_007 + np.arange(301, dtype=np.int64) * 111_111
    src, dst = ("192.168.1.202", 10000), ("192.168.1.100", 2368)
    with PcapWriter(tmp_path / "a.pcap") as w:
        for row, t in zip(payloads, ts.tolist(), strict=True):
            w.write_udp(row.tobytes(), t, src=src, dst=dst)
    with BatchPcapWriter(tmp_path / "b.pcap") as b:
        b.write_batch(payloads[:100], ts[:100], src, dst)
        b.write_batch(payloads[100:], ts[100:], src, dst)
    assert (tmp_path / "a.pcap").read_bytes() == (tmp_path / "b.pcap").read_bytes()
    records = list(PcapReader(tmp_path / "b.pcap"))
    assert [r.ts_ns for r in records] == ts.tolist()
    assert records[7].payload == payloads[7].tobytes() and records[7].src == src


def test_batch_writer_rejects_bad_input(tmp_path: Path) -> None:
    with BatchPcapWriter(tmp_path / "x.pcap") as b:
        with pytest.raises(ValueError, match="shape"):
            b.write_batch(np.zeros((2, 10), np.uint8), np.zeros(3, np.int64), ("1.2.3.4", 1), ("1.2.3.5", 2))
        with pytest.raises(ValueError, match="IPv4"):
            b.write_batch(np.zeros((1, 10), np.uint8), np.zeros(1, np.int64), ("::1", 1), ("::2", 2))


@pytest.mark.parametrize("name", sorted(SCENES))
def test_scenes_are_valid_and_doors_count_inward_as_in(name: str) -> None:
    scene = build_scene(name)
    check_scene(scene)
    assert len(scene.sensors) >= 2 and len(scene.lines) == len(scene.doors) >= 2
    for zone in scene.zones:
        ZoneConfig(id=zone.id, polygon=list(zone.polygon), limit=zone.limit)  # CCW, valid
    w, d = scene.room_size_m
    for line in scene.lines:
        LineConfig(id=line.id, a=line.a, b=line.b)
        a, b = np.asarray(line.a), np.asarray(line.b)
        mid = (a + b) / 2.0
        inward = np.array([w / 2.0, d / 2.0]) - mid
        normal = np.array([-(b - a)[1], (b - a)[0]])  # left of a -> b
        normal /= np.linalg.norm(normal)
        assert normal @ inward > 0, f"{line.id}: the room must be on the left of a -> b"
        outside, inside = mid - normal * 0.5, mid + normal * 0.5
        assert crossing_direction(line, outside, inside) == "in"
        assert crossing_direction(line, inside, outside) == "out"
        assert crossing_direction(line, outside + (b - a) * 2, inside + (b - a) * 2) is None  # beside the line
    for portal in scene.portals:
        x, y = scene.nodes[portal]
        assert not (0 <= x <= w and 0 <= y <= d), "people appear outside the room"


def test_unknown_scene_lists_valid_names() -> None:
    with pytest.raises(ValueError, match="office"):
        build_scene("garage")


def test_segment_blocked_sees_desks() -> None:
    office = build_scene("office")
    assert segment_blocked(office, (4.0, 8.0), (4.0, 12.0))  # through a desk island
    assert not segment_blocked(office, (2.0, 7.0), (22.0, 7.0))  # the main aisle


def test_posed_body_fits_its_box_and_has_the_person_height() -> None:
    rng = np.random.default_rng(3)
    bodies = [BodyParams(1.55 + 0.1 * i, 0.9 + 0.05 * i, 30, 20, 1.2) for i in range(4)]
    arr = BodyArrays.of(bodies)
    x, y = rng.uniform(0, 10, 4), rng.uniform(0, 10, 4)
    yaw = np.array([0.0, 1.0, -2.5, np.pi])
    phase, swing = rng.uniform(0, 6.28, 4), np.array([0.0, 0.5, 1.0, 1.0])
    posed = pose_bodies(arr, x, y, yaw, phase, swing)
    boxes = posed_boxes(posed, yaw)
    assert np.all(boxes[:, 6] > -np.pi) and np.all(boxes[:, 6] <= np.pi)
    for i in range(4):
        # Sample the surfaces of all six ellipsoids: p = c + R diag(semi) u, |u| = 1.
        u = rng.normal(size=(500, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        pts = (posed.centres[i][:, None, :] + np.einsum("pab,nb->pna", posed.axes_rot[i], u)).reshape(-1, 3)
        on_surface = np.einsum("pab,pnb->pna", posed.scale_rot[i], pts.reshape(6, 500, 3) - posed.centres[i][:, None])
        assert np.allclose(np.linalg.norm(on_surface, axis=2), 1.0)
        bx, by, bz, bl, bw, bh, byaw = boxes[i]
        c, s = np.cos(byaw), np.sin(byaw)
        local_x = (pts[:, 0] - bx) * c + (pts[:, 1] - by) * s
        local_y = -(pts[:, 0] - bx) * s + (pts[:, 1] - by) * c
        assert np.all(np.abs(local_x) <= bl / 2 + 1e-6) and np.all(np.abs(local_y) <= bw / 2 + 1e-6)
        assert np.all(np.abs(pts[:, 2] - bz) <= bh / 2 + 1e-6)
        assert abs(pts[:, 2].max() - bodies[i].height_m) < 0.01  # top of the head
        assert pts[:, 2].min() < 0.05  # feet on the floor
        assert 0.35 < bw < 0.8 and bl < 0.9


def test_walkers_realistic_and_grouped() -> None:
    scene = build_scene("office")
    traj = WalkerSimulation(scene, 18, 40.0, np.random.default_rng(5)).run()
    assert len(set(traj.ids.tolist())) == len(traj.ids)
    assert len(traj.ids) > 18  # some left through a door and were replaced by newcomers
    # The population stays near the requested size.
    assert 12 <= traj.present.sum(axis=1).mean() <= 18
    # At least a third of the people walk in groups.
    assert np.mean(traj.group_size[:18] >= 2) >= 1 / 3
    # Every person is present over one contiguous stretch of time (ids are not reused).
    for p in range(len(traj.ids)):
        steps = np.flatnonzero(traj.present[:, p])
        if len(steps):
            assert steps[-1] - steps[0] + 1 == len(steps)
    # Walking speeds: mostly 1.0-1.5 m/s while walking; never a jump.
    both = traj.present[1:] & traj.present[:-1]
    speed = np.linalg.norm(np.diff(traj.xy, axis=0), axis=2)[both] / traj.dt_s
    moving = speed[speed > 0.5]
    assert 1.0 <= np.median(moving) <= 1.5
    assert speed.max() < 2.0
    # People stop and stand.
    assert traj.standing[traj.present].mean() > 0.1
    # Group members walk side by side: members of a walking group stay close (a crowd they pass through may push
    # them apart for a moment, never far).
    for g in np.unique(traj.group[traj.group_size >= 2]):
        members = np.flatnonzero(traj.group == g)
        together = traj.present[:, members].all(axis=1)
        if together.any():
            span = np.linalg.norm(traj.xy[together][:, members[0]] - traj.xy[together][:, members[1]], axis=1)
            assert np.quantile(span, 0.95) < 1.5 and span.max() < 2.5
    # Bodies never overlap: no two people closer than 0.45 m between centres.
    for t in range(0, traj.n_steps, 5):
        xy = traj.xy[t, traj.present[t]]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
        np.fill_diagonal(d, np.inf)
        assert d.min(initial=np.inf) > 0.45


def test_walker_options_are_validated() -> None:
    with pytest.raises(ValueError, match="low"):
        WalkerOptions(speed_range_mps=(1.5, 1.0))
    with pytest.raises(ValueError, match="extra"):
        WalkerOptions(speed=1.0)  # type: ignore[call-arg]


def test_trajectory_sampling_interpolates() -> None:
    traj = WalkerSimulation(build_scene("corridor"), 6, 6.0, np.random.default_rng(4)).run()
    p = int(np.flatnonzero(traj.present[40] & traj.present[41])[0])
    one = traj.sample(40.5 * traj.dt_s, p)
    assert one[0] and np.allclose(one[1:3], (traj.xy[40, p] + traj.xy[41, p]) / 2)
    many = traj.sample_many(np.array([40.0, 40.5]) * traj.dt_s, np.array([p, p]))
    assert np.allclose(many[1][1], one[1]) and np.allclose(many[1][0], traj.xy[40, p, 0])
    absent = np.flatnonzero(~traj.present[40])
    if len(absent):
        assert not traj.sample(40 * traj.dt_s, int(absent[0]))[0]


def test_walkers_deterministic_by_seed() -> None:
    scene = build_scene("lobby")
    a = WalkerSimulation(scene, 10, 10.0, np.random.default_rng(1)).run()
    b = WalkerSimulation(scene, 10, 10.0, np.random.default_rng(1)).run()
    c = WalkerSimulation(scene, 10, 10.0, np.random.default_rng(2)).run()
    assert np.array_equal(a.xy, b.xy) and np.array_equal(a.present, b.present)
    assert not np.array_equal(a.xy[: c.xy.shape[0], : c.xy.shape[1]], c.xy[: a.xy.shape[0], : a.xy.shape[1]])
