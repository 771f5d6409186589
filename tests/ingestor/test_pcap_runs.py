"""The pcap reader's vectorised scan of equal-length records gives what its record loop gives, record for record."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from shared.hesai.pcap import PcapReader

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "hesai"
QT128 = FIX / "qt128" / "qt128_dual_2scans.pcap"
# byte offsets inside a record's Ethernet frame that the short path reads: ethertype, IPv4 version/IHL, flags and
# fragment offset, protocol, total length, source address, UDP destination port and length
FIELDS = (12, 13, 14, 20, 21, 23, 16, 17, 26, 29, 36, 37, 38, 39)


def _read(path: Path, loop: bool, **kw: object) -> tuple[list[int], list[bytes], dict[str, int], int]:
    reader = PcapReader(path, **kw)  # type: ignore[arg-type]
    stamps: list[int] = []
    payloads: list[bytes] = []
    # with addresses the reader parses every record in its loop (the addresses are built one by one)
    for times, data, _ in reader.blocks(addresses=loop):
        stamps += times
        payloads += data
    return stamps, payloads, dict(reader.skipped), reader.records


def _mutated(tmp_path: Path, seed: int) -> Path:
    data = bytearray(QT128.read_bytes())
    rec = 16 + int.from_bytes(data[32:36], "little")
    n = (len(data) - 24) // rec
    rng = random.Random(seed)
    for _ in range(rng.choice([1, 4, 30])):
        at = 24 + rng.randrange(n) * rec + 16 + rng.choice(FIELDS)
        data[at] = rng.randrange(256)
    if seed % 4 == 0:  # one record length changed: the records after it no longer line up
        data[24 + rng.randrange(n) * rec + 8] = rng.randrange(256)
    if seed % 3 == 0:
        del data[rng.randrange(24, len(data)) :]
    path = tmp_path / f"mutated_{seed}.pcap"
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("filters", [{}, {"udp_port": 2368}, {"src_addr": "192.168.1.201"}])
def test_runs_give_the_records_the_loop_gives(tmp_path: Path, seed: int, filters: dict[str, object]) -> None:
    path = QT128 if seed == 0 else _mutated(tmp_path, seed)
    fast = _read(path, loop=False, **filters)
    assert fast == _read(path, loop=True, **filters)
    if seed == 0:
        assert fast[3] == 1800 and len(fast[1]) == 1800 and not fast[2]


def test_filtered_and_damaged_records_are_counted_in_a_run(tmp_path: Path) -> None:
    data = bytearray(QT128.read_bytes())
    rec = 16 + int.from_bytes(data[32:36], "little")
    eth = 24 + 16  # the first record's Ethernet frame
    data[eth + 100 * rec + 36 : eth + 100 * rec + 38] = (2369).to_bytes(2, "big")  # another port
    data[eth + 200 * rec + 38 : eth + 200 * rec + 40] = (60_000).to_bytes(2, "big")  # UDP length past the frame
    path = tmp_path / "damaged.pcap"
    path.write_bytes(bytes(data))
    stamps, payloads, skipped, records = _read(path, loop=False, udp_port=2368)
    assert records == 1800 and len(payloads) == len(stamps) == 1799
    assert skipped == {"port_filtered": 1, "udp_truncated": 1}
