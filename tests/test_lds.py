"""LDS-01 / LDS-02: sans-IO parsers and assemblers, settings, and the drivers over real ptys."""

from __future__ import annotations

import asyncio
import math
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from teamd.errors import ConfigError, DeviceDisconnected, DeviceTimeout
from teamd.io.base import FloatArray
from teamd.io.lds import (
    LDS01,
    LDS02,
    LatestWins,
    Lds01Assembler,
    Lds01Packet,
    Lds01Parser,
    Lds02Assembler,
    Lds02Packet,
    Lds02Parser,
    LidarSettings,
    backoff_s,
    crc8_lds02,
    lds01_checksum_sum8,
    lds01_checksum_xv11,
    lidar_from_settings,
    make_lidar,
)
from teamd.sim.emu_lds import (
    Lds01Emulator,
    Lds02Emulator,
    constant_ranges,
    encode_lds01_packet,
    encode_lds02_packet,
    ld08_raw_distance_mm,
    per_angle,
)


def ramp(angles_rad: FloatArray) -> FloatArray:
    """0.5 m at 0 rising to 1.5 m just below 2π: any angle mix-up shows in the ranges."""
    return 0.5 + np.mod(angles_rad, 2 * math.pi) / (2 * math.pi)


def away_from_seam(angles_rad: FloatArray, margin_rad: float = 0.1) -> FloatArray:
    a = np.mod(angles_rad, 2 * math.pi)
    return (a > margin_rad) & (a < 2 * math.pi - margin_rad)


def strip(p: Lds01Packet | Lds02Packet) -> tuple[object, ...]:
    """A packet's content without its stream position."""
    if isinstance(p, Lds01Packet):
        return (p.sector, p.rpm, p.intensities, p.ranges_mm, p.checksum)
    return (p.speed_dps, p.start_cdeg, p.end_cdeg, p.distances_mm, p.confidences, p.timestamp_ms)


def chunked(data: bytes, sizes: list[int]) -> list[bytes]:
    out, pos, i = [], 0, 0
    while pos < len(data):
        n = sizes[i % len(sizes)] if sizes else len(data)
        out.append(data[pos : pos + n])
        pos += n
        i += 1
    return out


# ---------------------------------------------------------------------------------------------
# checksums
# ---------------------------------------------------------------------------------------------


def test_crc8_table_matches_vendor_table_entries() -> None:
    # entries 0..15 and 255 of LD08 src/lipkg.cpp CrcTable; crc8 of one byte b is table[b]
    head = [0x00, 0x4D, 0x9A, 0xD7, 0x79, 0x34, 0xE3, 0xAE]
    head += [0xF2, 0xBF, 0x68, 0x25, 0x8B, 0xC6, 0x11, 0x5C]
    assert [crc8_lds02(bytes([b])) for b in range(16)] == head
    assert crc8_lds02(b"\xff") == 0xA8
    assert crc8_lds02(b"") == 0


@given(st.binary(min_size=1, max_size=64), st.integers(0, 511))
def test_crc8_detects_every_single_bit_error(data: bytes, bit: int) -> None:
    bit %= 8 * len(data)
    flipped = bytearray(data)
    flipped[bit // 8] ^= 1 << (bit % 8)
    assert crc8_lds02(flipped) != crc8_lds02(data)


def test_lds01_checksum_candidates_on_hand_computed_vectors() -> None:
    words = [0] * 20
    words[0] = 1  # shifted left 19 times: 2**19 -> (0) + (2**19 >> 15) = 16
    body = b"".join(w.to_bytes(2, "little") for w in words)
    assert lds01_checksum_xv11(body) == 16
    words = [0] * 19 + [5]  # the last word is not shifted
    assert lds01_checksum_xv11(b"".join(w.to_bytes(2, "little") for w in words)) == 5
    words = [0] * 18 + [0x4000, 0]  # 0x8000 -> low 15 bits 0, carry 1
    assert lds01_checksum_xv11(b"".join(w.to_bytes(2, "little") for w in words)) == 1
    assert lds01_checksum_sum8(bytes(40)) == 0x0101
    assert lds01_checksum_sum8(b"\xff" * 40) == 0xD9D9  # (1 + 40*255) % 256 = 217


# ---------------------------------------------------------------------------------------------
# LDS-01 parser
# ---------------------------------------------------------------------------------------------


@st.composite
def lds01_streams(draw: st.DrawFn, min_packets: int = 2) -> tuple[bytes, list[bytes]]:
    n = draw(st.integers(min_packets, 70))
    first = draw(st.integers(0, 59))
    rng = draw(st.randoms(use_true_random=False))
    # values <= 4000 keep 0xFA + index byte pairs out of packet bodies (real ranges <= 3500 mm)
    packets = [
        encode_lds01_packet(
            (first + i) % 60,
            rng.uniform(250.0, 350.0),
            [rng.randint(0, 4000) for _ in range(6)],
            [rng.randint(0, 4000) for _ in range(6)],
        )
        for i in range(n)
    ]
    return b"".join(packets), packets


def test_lds01_parses_fields() -> None:
    pkt = encode_lds01_packet(7, 301.5, [120, 0, 3500, 1, 2, 3], [10, 20, 30, 40, 50, 60])
    nxt = encode_lds01_packet(8, 301.5, [0] * 6, [0] * 6)
    assert len(pkt) == 42
    assert pkt[0] == 0xFA
    assert pkt[1] == 0xA7
    parser = Lds01Parser("xv11")
    out = parser.feed(pkt + nxt[:2])
    assert len(out) == 1
    p = out[0]
    assert (p.sector, p.rpm) == (7, 301.5)
    assert p.ranges_mm == (120, 0, 3500, 1, 2, 3)
    assert p.intensities == (10, 20, 30, 40, 50, 60)
    assert p.stream_end == 42
    assert parser.pending_bytes == 2
    assert parser.counters.frames == 1
    assert parser.counters.bad_frames == 0


def test_lds01_packet_waits_for_the_next_header() -> None:
    parser = Lds01Parser()
    pkt = encode_lds01_packet(59, 300.0, [1] * 6, [1] * 6)
    assert parser.feed(pkt) == []  # framing needs the next packet's sync and index
    assert len(parser.feed(b"\xfa\xa0")) == 1  # index 59 is followed by index 0


@settings(max_examples=100)  # each example is a whole stream
@given(lds01_streams(), st.lists(st.integers(1, 97), max_size=20))
def test_lds01_random_chunking_gives_the_same_packets(
    stream: tuple[bytes, list[bytes]], sizes: list[int]
) -> None:
    data, packets = stream
    whole = Lds01Parser().feed(data)
    parser = Lds01Parser()
    pieces = [p for chunk in chunked(data, sizes) for p in parser.feed(chunk)]
    assert pieces == whole
    assert len(whole) == len(packets) - 1  # all but the last, which awaits lookahead


@given(st.binary(max_size=3000), st.sampled_from(["none", "xv11", "sum8"]))
def test_lds01_random_bytes_never_raise_and_every_byte_is_accounted(
    data: bytes, checksum: str
) -> None:
    parser = Lds01Parser(checksum)  # type: ignore[arg-type]
    out = []
    for chunk in chunked(data, [1, 5, 64, 300]):
        out += parser.feed(chunk)
    assert parser.discarded_bytes + 42 * len(out) + parser.pending_bytes == len(data)
    assert parser.pending_bytes < 44
    assert parser.counters.frames == len(out)


@settings(max_examples=100)  # each example is a whole stream
@given(lds01_streams(min_packets=4), st.binary(min_size=1, max_size=200), st.data())
def test_lds01_garbage_between_frames_is_counted_and_later_frames_parse(
    stream: tuple[bytes, list[bytes]], garbage: bytes, data: st.DataObject
) -> None:
    _, packets = stream
    k = data.draw(st.integers(0, len(packets) - 2), label="garbage after packet")
    corrupted = b"".join(packets[: k + 1]) + garbage + b"".join(packets[k + 1 :])
    parser = Lds01Parser()
    got = [strip(p) for p in parser.feed(corrupted)]
    reference = [strip(p) for p in Lds01Parser().feed(b"".join(packets) + b"\xfa")]
    # the packet just before the garbage fails framing unless the garbage mimics a header,
    # and the last awaits its successor; every other packet survives, in order
    expected = [r for i, r in enumerate(reference) if i != k]
    it = iter(got)
    assert all(any(g == e for g in it) for e in expected)
    if parser.discarded_bytes:
        assert parser.counters.resyncs >= 1 or k == 0
    assert parser.discarded_bytes + 42 * len(got) + parser.pending_bytes == len(corrupted)


def test_lds01_checksum_option_rejects_a_bad_checksum_and_votes() -> None:
    packets = [encode_lds01_packet(i, 300.0, [500 + i] * 6, [9] * 6) for i in range(10)]
    bad = bytearray(packets[4])
    bad[40] ^= 0x01
    packets[4] = bytes(bad)
    data = b"".join(packets)
    strict = Lds01Parser("xv11")
    got = strict.feed(data)
    assert [p.sector for p in got] == [0, 1, 2, 3, 5, 6, 7, 8]
    assert strict.counters.bad_frames == 1
    assert strict.checksum_votes == {"xv11": 8, "sum8": 0}
    lenient = Lds01Parser("none")  # framing only: the corrupted checksum goes unnoticed
    assert [p.sector for p in lenient.feed(data)] == list(range(9))
    sum8 = Lds01Parser("sum8")
    assert sum8.feed(data) == []
    assert sum8.counters.bad_frames == 9


def test_lds01_unknown_checksum_is_rejected() -> None:
    with pytest.raises(ValueError, match="checksum"):
        Lds01Parser("crc32")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# LDS-01 assembler
# ---------------------------------------------------------------------------------------------


def lds01_revolution(
    source: object = ramp, rpm: float = 300.0, skip: frozenset[int] = frozenset()
) -> list[bytes]:
    emu = Lds01Emulator(source, rpm=rpm)  # type: ignore[arg-type]
    return [emu._packet(i) for i in range(60) if i not in skip]


def assemble01(packets: list[bytes], assembler: Lds01Assembler, t0_s: float = 0.0) -> list:  # type: ignore[type-arg]
    parser = Lds01Parser()
    scans = []
    for p in parser.feed(b"".join(packets) + b"\xfa\xa0"):
        scan = assembler.add(p, t0_s + p.sector / 300.0)
        if scan is not None:
            scans.append(scan)
    return scans


def test_lds01_revolution_maps_raw_index_to_ros_angle() -> None:
    # "no return" at raw index 0 (ROS angle 359°) shows the mapping direction
    def scene(a: FloatArray) -> FloatArray:
        r = ramp(a)
        r[np.isclose(a, math.radians(359))] = np.nan
        return r

    scans = assemble01(lds01_revolution(scene), Lds01Assembler())
    assert len(scans) == 1
    scan = scans[0]
    assert scan.angles_rad.shape == (360,)
    np.testing.assert_allclose(np.degrees(scan.angles_rad), np.arange(360), atol=1e-9)
    assert np.isnan(scan.ranges_m[359])
    assert np.isnan(scan.ranges_m).sum() == 1
    np.testing.assert_allclose(scan.ranges_m[:359], ramp(scan.angles_rad[:359]), atol=5e-4)
    assert (scan.min_range_m, scan.max_range_m) == (0.12, 3.5)
    assert np.all(scan.intensities == 1000)
    # packet 59 arrived at 59/300 s; a turn takes 0.2 s at 300 rpm: the middle is 0.1 s before
    assert scan.stamp_s == pytest.approx(59 / 300 - 0.1)


def test_lds01_missing_packets_leave_nan_sectors() -> None:
    scans = assemble01(lds01_revolution(skip=frozenset({10, 11})), Lds01Assembler())
    assert len(scans) == 1
    r = scans[0].ranges_m
    gone = np.arange(359 - 71, 359 - 60 + 1)  # raw indices 60..71
    assert np.isnan(r[gone]).all()
    assert np.isfinite(np.delete(r, gone)).all()


def test_lds01_too_few_packets_is_counted_not_emitted() -> None:
    assembler = Lds01Assembler(min_coverage=0.9)
    packets = lds01_revolution(skip=frozenset(range(20, 27)))  # 53 of 60 < 54
    packets += lds01_revolution()  # the next turn is whole
    scans = assemble01(packets, assembler)
    assert len(scans) == 1
    assert assembler.incomplete == 1


def test_lds01_ignores_the_partial_turn_before_the_first_start() -> None:
    assembler = Lds01Assembler()
    packets = lds01_revolution()[30:] + lds01_revolution()
    assert len(assemble01(packets, assembler)) == 1
    assert assembler.incomplete == 0


# ---------------------------------------------------------------------------------------------
# LDS-02 parser
# ---------------------------------------------------------------------------------------------


def test_lds02_parses_the_emanual_example_header() -> None:
    # e-manual appendix_lds_02: speed 0x0868, start 0x7EAB, end 0x82BE, timestamp 0x1A3A
    dist = [0xE0, 0xDC] + [200] * 9 + [0xB0]
    conf = [0xE4, 0xE2] + [200] * 9 + [0xEA]
    pkt = encode_lds02_packet(0x0868, 0x7EAB, 0x82BE, dist, conf, 0x1A3A)
    assert len(pkt) == 47
    assert pkt[:6] == bytes([0x54, 0x2C, 0x68, 0x08, 0xAB, 0x7E])
    assert pkt[42:46] == bytes([0xBE, 0x82, 0x3A, 0x1A])
    (p,) = Lds02Parser().feed(pkt)
    assert (p.speed_dps, p.start_cdeg, p.end_cdeg, p.timestamp_ms) == (2152, 32427, 33470, 6714)
    assert p.distances_mm[:2] == (224, 220)
    assert p.distances_mm[11] == 176
    assert p.confidences[:2] == (228, 226)
    assert p.confidences[11] == 234
    assert p.span_deg() == pytest.approx(10.43)
    angles = p.angles_deg()
    assert angles[0] == pytest.approx(324.27)
    assert angles[11] == pytest.approx(334.70)
    assert np.all(np.diff(angles) > 0)
    assert p.plausible()


def test_lds02_accepts_the_alternative_ver_len_byte() -> None:
    pkts = [
        encode_lds02_packet(2152, 1000, 2029, [300 + i] * 12, [9] * 12, i, ver_len=v)
        for i, v in enumerate((0xEC, 0x2C, 0x2D))  # 0x2D: 13 points, not this packet format
    ]
    parser = Lds02Parser()
    assert [p.distances_mm[0] for p in parser.feed(b"".join(pkts))] == [300, 301]
    assert parser.discarded_bytes == 47


def test_lds02_angles_wrap_through_zero() -> None:
    pkt = encode_lds02_packet(2152, 35500, 500, [300] * 12, [9] * 12, 0)
    (p,) = Lds02Parser().feed(pkt)
    a = p.angles_deg()
    assert a[0] == pytest.approx(355.0)
    assert a[-1] == pytest.approx(5.0)
    assert np.all((a >= 0) & (a < 360))
    assert int(np.sum(np.diff(a) < 0)) == 1


def test_lds02_implausible_span_is_a_bad_frame() -> None:
    # 40° in one packet at 2152 °/s exceeds 1.5 × 12/2300 × 2152 = 16.8°
    pkt = encode_lds02_packet(2152, 1000, 5000, [300] * 12, [9] * 12, 0)
    good = encode_lds02_packet(2152, 1000, 2029, [300] * 12, [9] * 12, 0)
    parser = Lds02Parser()
    assert len(parser.feed(pkt + good)) == 1
    assert parser.counters.bad_frames == 1
    assert parser.discarded_bytes + 47 + parser.pending_bytes == 94


@st.composite
def lds02_streams(draw: st.DrawFn, min_packets: int = 2) -> tuple[bytes, list[bytes]]:
    n = draw(st.integers(min_packets, 40))
    start = draw(st.integers(0, 35999))
    speed = draw(st.integers(1800, 2600))
    rng = draw(st.randoms(use_true_random=False))
    step_cdeg = speed * 100 / 2300
    packets = []
    for i in range(n):
        a0 = round(start + 12 * i * step_cdeg) % 36000
        a1 = round(start + (12 * i + 11) * step_cdeg) % 36000
        dist = [rng.randint(0, 8000) for _ in range(12)]
        conf = [rng.randint(0, 0x50) for _ in range(12)]
        packets.append(encode_lds02_packet(speed, a0, a1, dist, conf, i * 5))
    # keep header look-alikes out of packet bodies so survivors are exactly predictable
    assume(all(b"\x54\x2c" not in p[1:] and b"\x54\xec" not in p[1:] for p in packets))
    return b"".join(packets), packets


@settings(max_examples=100)  # each example is a whole stream
@given(lds02_streams(), st.lists(st.integers(1, 97), max_size=20))
def test_lds02_random_chunking_gives_the_same_packets(
    stream: tuple[bytes, list[bytes]], sizes: list[int]
) -> None:
    data, packets = stream
    whole = Lds02Parser().feed(data)
    assert len(whole) == len(packets)
    parser = Lds02Parser()
    assert [p for chunk in chunked(data, sizes) for p in parser.feed(chunk)] == whole


@given(st.binary(max_size=3000))
def test_lds02_random_bytes_never_raise_and_every_byte_is_accounted(data: bytes) -> None:
    parser = Lds02Parser()
    out = []
    for chunk in chunked(data, [1, 7, 100, 500]):
        out += parser.feed(chunk)
    assert parser.discarded_bytes + 47 * len(out) + parser.pending_bytes == len(data)
    assert parser.pending_bytes < 47


@settings(max_examples=100)  # each example is a whole stream
@given(
    lds02_streams(min_packets=3),
    st.sampled_from(["garbage", "truncate", "bitflip", "drop"]),
    st.binary(min_size=1, max_size=120),
    st.data(),
)
def test_lds02_corruption_loses_only_the_damaged_packet(
    stream: tuple[bytes, list[bytes]], kind: str, garbage: bytes, data: st.DataObject
) -> None:
    _, packets = stream
    k = data.draw(st.integers(0, len(packets) - 2), label="damaged packet")
    damaged = list(packets)
    lost = {k}
    if kind == "garbage":
        damaged[k] = packets[k] + garbage
        lost = set()
    elif kind == "truncate":
        damaged[k] = packets[k][: data.draw(st.integers(1, 46), label="kept bytes")]
    elif kind == "bitflip":
        bit = data.draw(st.integers(0, 47 * 8 - 1), label="bit")
        b = bytearray(packets[k])
        b[bit // 8] ^= 1 << (bit % 8)
        damaged[k] = bytes(b)
    else:
        damaged[k] = b""
    parser = Lds02Parser()
    got = [strip(p) for p in parser.feed(b"".join(damaged))]
    reference = [strip(p) for p in Lds02Parser().feed(b"".join(packets))]
    expected = [r for i, r in enumerate(reference) if i not in lost]
    it = iter(got)
    assert all(any(g == e for g in it) for e in expected)  # survivors, in order
    if kind == "bitflip":
        assert len(got) == len(packets) - 1
    if kind in ("truncate", "bitflip"):
        assert parser.discarded_bytes > 0
        if k > 0:  # the parser was aligned on packet k - 1 when the damage came
            assert parser.counters.resyncs + parser.counters.bad_frames >= 1


# ---------------------------------------------------------------------------------------------
# LDS-02 assembler
# ---------------------------------------------------------------------------------------------


def lds02_scans(emu: Lds02Emulator, assembler: Lds02Assembler, n_packets: int = 700) -> list:  # type: ignore[type-arg]
    parser = Lds02Parser()
    rate = emu.packet_rate_hz
    scans = []
    for i in range(n_packets):
        for p in parser.feed(emu._packet(i)):
            scan = assembler.add(p, (i + 1) / rate)
            if scan is not None:
                scans.append(scan)
    return scans


def test_lds02_corrected_scan_recovers_the_scene() -> None:
    scans = lds02_scans(Lds02Emulator(ramp), Lds02Assembler())
    assert len(scans) >= 5  # 700 packets × 12 / (2300 × 360/2152) ≈ 5.9 turns, first dropped
    for scan in scans:
        assert scan.angles_rad.shape == (360,)
        assert not np.isnan(scan.ranges_m).any()
        ok = away_from_seam(scan.angles_rad)
        # bins are 1°: half a bin of ramp slope (1 m per 2π) plus 1 mm quantisation
        err = np.abs(scan.ranges_m - ramp(scan.angles_rad))[ok]
        assert err.max() < 0.0025
        assert (scan.min_range_m, scan.max_range_m) == (0.16, 8.0)
    period_s = 360 / 2152
    assert np.diff([s.stamp_s for s in scans]) == pytest.approx(period_s, abs=0.01)


def gap_scene(a: FloatArray) -> FloatArray:
    """A wall at 2 m with an opening (no return) from 80° to 100°."""
    deg = np.degrees(np.mod(a, 2 * math.pi))
    return np.where((deg > 80) & (deg < 100), np.nan, 2.0)


def gap_edges_deg(scan: object) -> tuple[float, float]:
    deg = np.degrees(scan.angles_rad)  # type: ignore[attr-defined]
    gap = deg[np.isnan(scan.ranges_m) & (deg > 40) & (deg < 140)]  # type: ignore[attr-defined]
    return float(gap.min()), float(gap.max())


def test_lds02_geometry_correction_matters() -> None:
    corrected = lds02_scans(Lds02Emulator(gap_scene), Lds02Assembler())[1]
    lo, hi = gap_edges_deg(corrected)
    assert abs(lo - 81) <= 1.0
    assert abs(hi - 99) <= 1.0
    walls = np.isfinite(corrected.ranges_m)
    np.testing.assert_allclose(corrected.ranges_m[walls], 2.0, atol=1.5e-3)
    raw = lds02_scans(Lds02Emulator(gap_scene), Lds02Assembler(geometry_correction=False))[1]
    lo, hi = gap_edges_deg(raw)
    assert lo < 77
    assert hi < 95
    walls = np.isfinite(raw.ranges_m)
    assert np.nanmax(np.abs(raw.ranges_m[walls] - 2.0)) > 0.01
    plain = lds02_scans(
        Lds02Emulator(gap_scene, offset_geometry=False), Lds02Assembler(geometry_correction=False)
    )[1]
    lo, hi = gap_edges_deg(plain)
    assert abs(lo - 81) <= 1.0
    assert abs(hi - 99) <= 1.0


def test_lds02_points_mode_returns_every_point_sorted() -> None:
    scans = lds02_scans(Lds02Emulator(constant_ranges(3.0)), Lds02Assembler(bins=None))
    scan = scans[1]
    expected = 2300 * 360 / 2152
    assert abs(scan.angles_rad.size - expected) <= 12
    assert np.all(np.diff(scan.angles_rad) >= 0)
    assert scan.angles_rad[0] >= 0
    assert scan.angles_rad[-1] < 2 * math.pi
    np.testing.assert_allclose(scan.ranges_m, 3.0, atol=0.0015)


def test_lds02_nearest_return_wins_a_bin() -> None:
    emu = Lds02Emulator(constant_ranges(2.0), offset_geometry=False)
    a = Lds02Assembler(geometry_correction=False)
    pkt = encode_lds02_packet(2152, 35000, 35099, [0] * 12, [5] * 12, 0)  # a seam first
    (p,) = Lds02Parser().feed(pkt)
    a.add(p, 0.0)
    # raw 100.00°..100.99° -> ccw 259.01°..260.00°: bins 259 and 260 get several points each
    dist = [3000, 2500, 4000, 0, 1200, 1300, 5000, 900, 0, 0, 800, 700]
    conf = list(range(10, 130, 10))
    scans = []
    for i, raw in enumerate(range(0, 36000, 100)):
        d = dist if raw == 10000 else [2000] * 12
        pkt = encode_lds02_packet(2152 * 2, raw, raw + 99, d, conf, i)
        for p in Lds02Parser().feed(pkt):
            scans.append(a.add(p, 0.1))
    pkt = encode_lds02_packet(2152, 100, 199, [2000] * 12, conf, 0)
    (p,) = Lds02Parser().feed(pkt)
    scan = a.add(p, 1.0)
    assert scan is not None
    assert not any(s is not None for s in scans)
    deg = np.rint(np.degrees(scan.angles_rad)).astype(int)
    # ccw = 360 − raw; points at raw 100.00..100.45 round to bin 260, the rest to 259
    assert scan.ranges_m[deg == 260][0] == pytest.approx(1.2)  # min of 3.0, 2.5, 4.0, 1.2, 1.3
    assert scan.intensities[deg == 260][0] == 50
    assert scan.ranges_m[deg == 259][0] == pytest.approx(0.7)
    assert scan.intensities[deg == 259][0] == 120
    assert emu.packet_rate_hz == pytest.approx(2300 / 12)


def test_lds02_lost_packet_at_the_seam_still_splits_turns() -> None:
    emu = Lds02Emulator(constant_ranges(1.0))
    parser, assembler = Lds02Parser(), Lds02Assembler(min_coverage=0.8)
    scans, prev = [], 0.0
    for i in range(700):
        (p,) = parser.feed(emu._packet(i))
        a = p.angles_deg()
        if a[0] < prev or a[-1] < a[0]:  # this packet holds the wrap: lose it
            prev = float(a[-1])
            continue
        prev = float(a[-1])
        scan = assembler.add(p, i / 191.7)
        if scan is not None:
            scans.append(scan)
    assert len(scans) >= 4
    assert assembler.incomplete == 0


def test_ld08_inverse_geometry_round_trips() -> None:
    from teamd.io.lds import ld08_correct

    r_mm = np.array([160.0, 500.0, 2000.0, 8000.0])
    d = ld08_raw_distance_mm(r_mm)
    np.testing.assert_allclose(ld08_correct(d)[0], r_mm, rtol=1e-12)
    assert ld08_raw_distance_mm(np.array([0.0, 10.0])).tolist() == [0.0, 0.0]


# ---------------------------------------------------------------------------------------------
# settings, policies
# ---------------------------------------------------------------------------------------------


def test_settings_pick_the_model_and_reject_bad_options() -> None:
    assert isinstance(make_lidar("lds01", "/dev/ttyUSB0"), LDS01)
    lidar = make_lidar("lds02", "/dev/ttyUSB0", bins=720)
    assert isinstance(lidar, LDS02)
    assert lidar.settings.bins == 720
    assert lidar.settings.effective_baudrate == 115200
    assert make_lidar("lds01", "x").settings.effective_baudrate == 230400
    with pytest.raises(ConfigError, match="model"):
        make_lidar("lds03", "/dev/ttyUSB0")
    with pytest.raises(ConfigError, match="chekcsum"):
        make_lidar("lds01", "/dev/ttyUSB0", chekcsum="xv11")
    with pytest.raises(ConfigError, match="checksum do not apply to model lds02"):
        make_lidar("lds02", "/dev/ttyUSB0", checksum="xv11")
    with pytest.raises(ConfigError, match="bins"):
        make_lidar("lds02", "/dev/ttyUSB0", bins=0)
    with pytest.raises(ConfigError, match="port"):
        LDS01("")
    cfg = LidarSettings.model_validate({"model": "lds02", "port": "p", "bins": None})
    assert lidar_from_settings(cfg).settings.bins is None
    with pytest.raises(ConfigError, match="LDS01 cannot drive a lds02"):
        LDS01.from_settings(cfg)


@given(st.integers(0, 200), st.floats(0.001, 1.0), st.floats(1.0, 30.0), st.integers(0, 2**32))
def test_backoff_is_capped_jittered_and_grows(
    attempt: int, initial_s: float, max_s: float, seed: int
) -> None:
    rng = random.Random(seed)
    d = backoff_s(attempt, initial_s, max_s, rng)
    base = min(max_s, initial_s * 2.0**attempt)
    assert 0.5 * base <= d <= base <= max_s


async def test_latest_wins_keeps_the_newest_and_counts_drops() -> None:
    box: LatestWins[int] = LatestWins()
    assert LatestWins.policy == "latest wins"
    assert box.put(1) is False
    assert box.put(2) is True
    assert box.put(3) is True
    assert box.take() == 3
    assert box.take() is None
    assert box.dropped == 2
    waiter = asyncio.create_task(box.wait())
    await asyncio.sleep(0)
    box.put(4)
    await asyncio.wait_for(waiter, 1.0)
    assert box.take() == 4


# ---------------------------------------------------------------------------------------------
# drivers over real ptys
# ---------------------------------------------------------------------------------------------

FAST = {"reconnect_initial_s": 0.02, "reconnect_max_s": 0.2}


async def test_lds01_driver_reads_the_scene_and_drives_the_motor() -> None:
    async with Lds01Emulator(ramp, spin_at_power=False) as emu:
        async with LDS01(emu.port, **FAST) as lidar:
            scan = await lidar.read_scan(timeout_s=3.0)
            assert b"b" in b"".join(emu.commands)
            np.testing.assert_allclose(scan.ranges_m, ramp(scan.angles_rad), atol=5e-4)
            assert abs(scan.stamp_s - lidar.now_s()) < 1.0
            assert lidar.counters.frames >= 60
            assert lidar.counters.bad_frames == 0
            assert lidar.checksum_votes["xv11"] == lidar.counters.frames
        await emu.wait_until(lambda: not emu.streaming, 2.0)  # the driver sent "e" on close
        assert emu.commands[-1].endswith(b"e")


async def test_lds02_driver_reads_the_scene() -> None:
    async with (
        Lds02Emulator(ramp) as emu,
        LDS02(emu.port, **FAST) as lidar,
    ):
        for _ in range(2):
            scan = await lidar.read_scan(timeout_s=3.0)
            ok = away_from_seam(scan.angles_rad)
            err = np.abs(scan.ranges_m - ramp(scan.angles_rad))[ok]
            assert scan.angles_rad.shape == (360,)
            assert err.max() < 0.003
        assert lidar.counters.bad_frames == 0


async def test_driver_survives_garbage_mid_stream() -> None:
    async with Lds01Emulator(constant_ranges(1.0)) as emu, LDS01(emu.port, **FAST) as lidar:
        await lidar.read_scan(timeout_s=3.0)
        for _ in range(5):
            await emu.wait_sent(7)
            emu.inject(b"\xfa\xa3\x00\x01" + bytes(range(256)) + b"\xfa")
        await emu.wait_sent(130)
        before = lidar.stats.scans
        scan = await lidar.read_scan(timeout_s=3.0)
        assert lidar.stats.scans >= before
        assert lidar.counters.resyncs >= 1
        assert lidar.stats.discarded_bytes >= 5 * 256
        np.testing.assert_allclose(scan.ranges_m[np.isfinite(scan.ranges_m)], 1.0, atol=5e-4)


async def test_slow_reader_gets_the_latest_scan_and_drops_are_counted() -> None:
    async with Lds01Emulator(constant_ranges(1.0)) as emu, LDS01(emu.port, **FAST) as lidar:
        await lidar.read_scan(timeout_s=3.0)
        await emu.wait_sent(4 * 60, timeout_s=5.0)  # four turns go by unread
        scan = await lidar.read_scan(timeout_s=3.0)
        assert lidar.stats.scans_overwritten >= 1
        assert lidar.counters.dropped >= lidar.stats.scans_overwritten
        assert lidar.now_s() - scan.stamp_s < 0.6  # the newest turn, not the backlog's oldest


async def read_until_error(lidar: LDS01, tries: int = 3) -> None:
    for _ in range(tries):  # a finished turn may still be waiting before the error shows
        await lidar.read_scan(timeout_s=3.0)


async def test_hot_unplug_is_reported_and_the_driver_reconnects(tmp_path: Path) -> None:
    link = tmp_path / "lds"
    async with (
        Lds01Emulator(constant_ranges(1.5), link=link) as emu,
        LDS01(emu.port, **FAST) as lidar,
    ):
        await lidar.read_scan(timeout_s=3.0)
        await emu.unplug()
        with pytest.raises(DeviceDisconnected, match="disconnected"):
            await read_until_error(lidar)
        assert lidar.counters.disconnects == 1
        assert not lidar.connected
        await emu.replug()
        await lidar.wait_connected(timeout_s=5.0)
        for _ in range(2):
            scan = await lidar.read_scan(timeout_s=3.0)
            np.testing.assert_allclose(scan.ranges_m, 1.5, atol=5e-4)
        assert lidar.counters.reconnects == 1


async def test_absent_device_raises_at_open_or_connects_later(tmp_path: Path) -> None:
    link = tmp_path / "later"
    with pytest.raises(DeviceDisconnected):
        async with LDS02(f"pty:{link}"):
            pass
    async with LDS02(f"pty:{link}", require_at_open=False, **FAST) as lidar:
        with pytest.raises(DeviceDisconnected, match="reconnecting"):
            await lidar.read_scan(timeout_s=1.0)
        async with Lds02Emulator(constant_ranges(2.0), link=link):
            await lidar.wait_connected(timeout_s=5.0)
            scan = await lidar.read_scan(timeout_s=3.0)
            np.testing.assert_allclose(scan.ranges_m, 2.0, atol=2e-3)


async def test_wrong_model_times_out_with_counted_garbage() -> None:
    async with Lds01Emulator() as emu, LDS02(emu.port, **FAST) as lidar:
        with pytest.raises(DeviceTimeout):
            await lidar.read_scan(timeout_s=0.5)
        assert lidar.counters.timeouts == 1
        assert lidar.stats.discarded_bytes > 0
        assert lidar.counters.frames == 0
        assert lidar.connected  # a wrong model is not a disconnect


def test_per_angle_adapter_maps_none_to_nan() -> None:
    src = per_angle(lambda a: None if a > 1.0 else 2.0 * a)
    np.testing.assert_array_equal(src(np.array([0.5, 2.0])), [1.0, np.nan])
