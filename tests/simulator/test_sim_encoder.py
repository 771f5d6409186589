"""The QT128 encoder: packets the real decoder accepts, and that decode back to the rendered points."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.simulator.pcap_batch import BatchPcapWriter
from services.simulator.qt128_encoder import PACKET_SIZE, Qt128PacketEncoder
from shared.hesai.crc import crc32_mpeg2
from shared.hesai.decoder import DecoderConfig, HesaiDecoder, ReturnKind
from shared.hesai.pcap import PcapReader
from shared.sim.beams import Qt128Calibration, RotationSchedule, azimuth_step_cdeg, rotation_schedule
from shared.sim.people import BodyParams, body_primitives
from shared.sim.render import NoiseOptions, PersonPose, RenderedRotation, SensorRenderer
from shared.sim.scenes import build_scene

START_NS = 1_767_258_000_123_456_789


def _render(dual: bool, hz: int = 10, firetime: bool = True) -> tuple[RenderedRotation, RotationSchedule]:
    scene = build_scene("office")
    schedule = rotation_schedule(Qt128Calibration.load(), hz, firetime)
    renderer = SensorRenderer(scene, scene.sensors[0], schedule, dual, NoiseOptions())
    body = BodyParams(1.8, 1.0, 40, 20, 1.2)
    posed = body_primitives(body, 8.0, 7.5, 0.3, 1.0, 1.0)
    person = PersonPose(0, np.array([8.0, 7.5]), 1.8, posed.centres[0], posed.scale_rot[0], posed.reflectivity[0])
    return renderer.render([person], np.random.default_rng(0)), schedule


def _decode(tmp_path: Path, packets: np.ndarray, times_ns: np.ndarray, **cfg: object):  # type: ignore[no-untyped-def]
    path = tmp_path / "rotation.pcap"
    with BatchPcapWriter(path) as writer:
        writer.write_batch(packets, times_ns, ("192.168.1.201", 10000), ("192.168.1.100", 2368))
    records = list(PcapReader(path, udp_port=2368))
    decoder = HesaiDecoder(DecoderConfig(verify_crc=True, **cfg))
    return records, decoder.decode([r.payload for r in records])


def _crc_bitwise(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) & 0xFFFFFFFF if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
    return crc


def test_crc_matches_a_bitwise_reference() -> None:
    rng = np.random.default_rng(1)
    for n in (0, 1, 12, 30, 1028):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32_mpeg2(data) == _crc_bitwise(data)
    assert crc32_mpeg2(b"123456789") == 0x0376E6E7  # the CRC-32/MPEG-2 check value


def test_crc_matches_a_real_capture(kit: Path) -> None:
    pcap = kit / "data" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"
    payloads = [r.payload for _, r in zip(range(20), PcapReader(pcap), strict=False)]
    for p in payloads:
        assert crc32_mpeg2(p[12:1040]) == int.from_bytes(p[1040:1044], "little")
        assert crc32_mpeg2(p[1045:1057]) == int.from_bytes(p[1057:1061], "little")
        assert crc32_mpeg2(p[1061:1091]) == int.from_bytes(p[1091:1095], "little")


@pytest.mark.parametrize("dual", [False, True])
def test_packet_layout_and_tail_fields(tmp_path: Path, dual: bool) -> None:
    rendered, schedule = _render(dual)
    encoder = Qt128PacketEncoder(dual, 10, first_sequence=0xFFFFFFF0)
    packets, times_ns = encoder.encode_rotation(schedule, rendered.range_m, rendered.intensity, START_NS)
    assert packets.shape == ((900 if dual else 450), PACKET_SIZE)
    assert bytes(packets[0, :12]) == bytes(
        [0xEE, 0xFF, 3, 2, 3, 0, 128, 2, 1 if dual else 0, 4, 2 if dual else 1, 0x1D]
    )
    assert np.all(np.diff(times_ns) > 0) and times_ns[0] == START_NS
    records, batch = _decode(tmp_path, packets, times_ns, dual_return_filter=False)
    assert len(records) == len(packets)
    assert not batch.drops, batch.drops
    info = batch.packets
    # Packet time: UTC date + microseconds (sub-microsecond part dropped).
    assert np.array_equal(info.stamp_ns, (times_ns // 1000) * 1000)
    assert set(info.motor_rpm.tolist()) == {600}
    assert set(info.return_mode.tolist()) == {0x39 if dual else 0x37}
    seq = info.udp_sequence
    assert seq[0] == 0xFFFFFFF0 and seq[20] == 4  # wraps at 2^32
    assert encoder.next_sequence == (0xFFFFFFF0 + len(packets)) & 0xFFFFFFFF
    assert set(info.lidar_state.tolist()) == {1}  # normal
    # Block azimuths step 0.4 deg per firing round, starting at 0.
    assert info.azimuth_cdeg[0, 0] == 0
    step = np.diff(info.azimuth_cdeg[:, 0].astype(np.int64))
    assert set(step.tolist()) == {40 if dual else 80}


@pytest.mark.parametrize(("dual", "hz"), [(False, 10), (True, 10), (False, 5)])
def test_packets_decode_back_to_the_rendered_points(tmp_path: Path, dual: bool, hz: int) -> None:
    rendered, schedule = _render(dual, hz)
    assert rendered.person_hits(1)[0] > 50
    encoder = Qt128PacketEncoder(dual, hz)
    packets, times_ns = encoder.encode_rotation(schedule, rendered.range_m, rendered.intensity, START_NS)
    _, batch = _decode(tmp_path, packets, times_ns, dual_return_filter=False)
    # The decoder's "channel" order: firing round by round, channel by channel, returns inside.
    ranges = np.rint(rendered.range_m.astype(np.float64) / 0.004) * 0.004  # (n_returns, R)
    expected = schedule.directions[None, :, :] * ranges[:, :, None]  # (n_returns, R, 3)
    valid = ranges > 0
    exp_xyz = np.swapaxes(expected, 0, 1)[valid.T]
    exp_ring = np.broadcast_to(schedule.ray_channel[:, None], valid.T.shape)[valid.T]
    exp_int = rendered.intensity.T[valid.T]
    assert batch.n_points == len(exp_xyz) > 80_000
    assert np.abs(batch.xyz - exp_xyz).max() < 1e-5
    assert np.array_equal(batch.ring, exp_ring)
    assert np.array_equal(batch.intensity, exp_int)
    if dual:
        assert set(batch.return_id.tolist()) <= {ReturnKind.LAST, ReturnKind.STRONGEST, ReturnKind.IDENTICAL}
        # Beams grazing the person's outline carry a different last echo from the room behind.
        assert np.count_nonzero(rendered.range_m[0] != rendered.range_m[1]) > 0
        assert np.count_nonzero(batch.return_id == ReturnKind.LAST) > 0
    assert azimuth_step_cdeg(hz) == 36000 * hz // 9000


def test_decoder_without_firetime_term_disagrees(tmp_path: Path) -> None:
    """The encoder's beam azimuths include the firing delay; a decoder without that term is off by up to 0.36 deg."""
    rendered, schedule = _render(False)
    packets, times_ns = Qt128PacketEncoder(False, 10).encode_rotation(
        schedule, rendered.range_m, rendered.intensity, START_NS
    )
    _, batch = _decode(tmp_path, packets, times_ns, firetime_correction=False)
    ranges = np.rint(rendered.range_m[0].astype(np.float64) / 0.004) * 0.004
    exp = (schedule.directions * ranges[:, None])[ranges > 0]
    err = np.linalg.norm(batch.xyz - exp, axis=1)
    assert err.max() > 0.01


def test_encoder_rejects_wrong_shapes() -> None:
    _, schedule = _render(False)
    encoder = Qt128PacketEncoder(False, 10)
    with pytest.raises(ValueError, match="shape"):
        encoder.encode_rotation(schedule, np.zeros((1, 10)), np.zeros((1, 10), np.uint8), START_NS)


def test_a_person_at_the_rotation_seam_is_posed_for_early_and_late_rays() -> None:
    scene = build_scene("office")
    schedule = rotation_schedule(Qt128Calibration.load(), 10, True)
    renderer = SensorRenderer(scene, scene.sensors[0], schedule, False, NoiseOptions())
    body = BodyParams(1.8, 1.0, 40, 20, 1.2)

    def pose(x: float, rays: str | None) -> PersonPose:
        p = body_primitives(body, x, 7.0, 0.0, 1.0, 1.0)  # straight ahead of the sensor at (6, 7): the seam
        return PersonPose(0, np.array([x, 7.0]), 1.8, p.centres[0], p.scale_rot[0], p.reflectivity[0], rays)  # type: ignore[arg-type]

    once = renderer.render([pose(9.0, None)], np.random.default_rng(0))
    hit_t = schedule.ray_time_ns[once.person == 0] / schedule.period_ns
    # Channel azimuth offsets: rays fired at the start and at the end of the rotation both reach this person.
    assert (hit_t < 0.1).sum() > 20 and (hit_t > 0.9).sum() > 20
    twice = renderer.render([pose(9.0, "early"), pose(9.4, "late")], np.random.default_rng(0))
    on = twice.person == 0
    t = schedule.ray_time_ns[on] / schedule.period_ns
    r = twice.range_m[0][on]
    assert (t < 0.5).any() and (t >= 0.5).any()
    # Early rays see the early pose (about 3 m away), late rays the late one, 0.4 m further.
    assert np.median(r[t >= 0.5]) - np.median(r[t < 0.5]) > 0.3
