"""360° laser distance sensors of the TurtleBot3: LDS-01 (HLS-LFCD2) and LDS-02 (LD08).

Each model has a sans-IO parser (``feed(bytes) -> list[packet]``, no awaits, no clock) and a
revolution assembler (``add(packet, t_s) -> Scan | None``); :class:`LDS01` and :class:`LDS02` move
bytes from the port into them and keep only the newest complete revolution ("latest wins").
Facts and their sources: ``/work/shared/specs/hardware.md`` §2.

Output convention (both models): ``Scan.angles_rad`` counter-clockwise in the sensor frame,
ascending in [0, 2π); ``ranges_m`` NaN where the sensor reported no return (distance 0) or a
sector is missing, otherwise the measured value (which may lie outside
[``min_range_m``, ``max_range_m``]; consumers filter with those two fields).
"""

from __future__ import annotations

import abc
import asyncio
import logging
import math
import operator
import random
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, Literal, NamedTuple, Protocol, Self, TypeVar

import numpy as np
import numpy.typing as npt
import pydantic
from pydantic import BaseModel, ConfigDict, Field, model_validator

from teamd.errors import ConfigError, DeviceDisconnected, DeviceError
from teamd.io.base import DeviceCounters, FloatArray, Lidar, Scan
from teamd.io.serial_port import close_port, open_port

log = logging.getLogger(__name__)

__all__ = [
    "LDS01",
    "LDS02",
    "LatestWins",
    "Lds01Assembler",
    "Lds01Packet",
    "Lds01Parser",
    "Lds02Assembler",
    "Lds02Packet",
    "Lds02Parser",
    "LdsDriver",
    "LdsStats",
    "LidarSettings",
    "backoff_s",
    "crc8_lds02",
    "lds01_checksum_sum8",
    "lds01_checksum_xv11",
    "lidar_from_settings",
    "make_lidar",
]

Lds01Checksum = Literal["none", "xv11", "sum8"]

# ---------------------------------------------------------------------------------------------
# LDS-01 (HLS-LFCD2), hardware.md §2.1
# ---------------------------------------------------------------------------------------------

LDS01_BAUD = 230400
LDS01_SYNC = 0xFA
LDS01_INDEX0 = 0xA0
LDS01_PACKETS = 60  # 6° each
LDS01_PACKET_LEN = 42
LDS01_START = b"b"
LDS01_STOP = b"e"
LDS01_NOMINAL_RPM = 300.0
_LDS01_STRUCT = struct.Struct("<BBH" + "HHH" * 6 + "H")


_WORDS20 = struct.Struct("<20H")
_XV11_SHIFTS = tuple(range(19, -1, -1))


def lds01_checksum_xv11(packet: bytes | bytearray | memoryview, offset: int = 0) -> int:
    """Candidate (a), Neato-XV11 style (kaiaai/LDS): over bytes 0..39 as 20 LE words w_k,
    ``chk32 = (chk32 << 1) + w_k`` in uint32, then ``((chk32 & 0x7FFF) + (chk32 >> 15)) & 0x7FFF``.

    The loop unrolls to Σ w_k·2^(19−k) mod 2^32, computed here in one pass.
    """
    words = _WORDS20.unpack_from(packet, offset)
    chk32: int = sum(map(operator.lshift, words, _XV11_SHIFTS)) & 0xFFFFFFFF
    return ((chk32 & 0x7FFF) + (chk32 >> 15)) & 0x7FFF


def lds01_checksum_sum8(packet: bytes | bytearray | memoryview, offset: int = 0) -> int:
    """Candidate (b): ``(1 + sum(bytes 0..39)) mod 256``, repeated in bytes 40 and 41."""
    s = (1 + sum(packet[offset : offset + 40])) & 0xFF
    return s | (s << 8)


class Lds01Packet(NamedTuple):
    """One 42-byte LDS-01 packet: six readings covering 6° of the revolution.

    ``sector`` 0..59 is the index byte minus 0xA0; reading k has raw index ``6*sector + k``
    and ROS angle ``359 - (6*sector + k)`` degrees. ``stream_end`` is the byte offset just
    past the packet in the parser's input, so a driver can date it by its last byte.
    """

    sector: int
    rpm: float
    intensities: tuple[int, ...]
    ranges_mm: tuple[int, ...]
    checksum: int
    stream_end: int


class _StreamParser:
    """The byte-stream state both LDS parsers keep: the unparsed tail, the stream offset, and
    whether the stream is aligned on a packet boundary."""

    def __init__(self, counters: DeviceCounters | None = None) -> None:
        self.counters = counters if counters is not None else DeviceCounters()
        self.discarded_bytes = 0
        self._buf = bytearray()
        self._fed = 0
        self._aligned = False

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)

    def reset(self) -> None:
        """Forget the byte stream (a new connection); counts are kept."""
        self._buf.clear()
        self._fed = 0
        self._aligned = False


class Lds01Parser(_StreamParser):
    """Sans-IO LDS-01 packet parser with resync.

    A packet is accepted only by framing: sync 0xFA and index 0xA0..0xDB, followed 42 bytes on
    by another sync and index (so a packet is released once two bytes of the next one have
    arrived). ``checksum`` adds one of the two unconfirmed candidate checks on top;
    ``checksum_votes`` counts how many framed packets pass each candidate, which settles the
    question on real hardware from the logs.
    """

    def __init__(
        self, checksum: Lds01Checksum = "none", counters: DeviceCounters | None = None
    ) -> None:
        if checksum not in ("none", "xv11", "sum8"):
            raise ValueError(f"unknown LDS-01 checksum {checksum!r}; use none, xv11 or sum8")
        super().__init__(counters)
        self.checksum: Lds01Checksum = checksum
        self.checksum_votes = {"xv11": 0, "sum8": 0}

    def feed(self, data: bytes | bytearray | memoryview) -> list[Lds01Packet]:
        buf = self._buf
        buf += data
        self._fed += len(data)
        base = self._fed - len(buf)  # stream offset of buf[0]
        n = len(buf)
        out: list[Lds01Packet] = []
        pos = 0
        while True:
            p = buf.find(LDS01_SYNC, pos)
            if p < 0:
                self._discard(n - pos)
                pos = n
                break
            self._discard(p - pos)
            pos = p
            if n - pos < 2:
                break
            index = buf[pos + 1] - LDS01_INDEX0
            if not 0 <= index < LDS01_PACKETS:
                self._discard(1)
                pos += 1
                continue
            if n - pos < LDS01_PACKET_LEN + 2:
                break
            # not the successor index: after a lost packet that would also drop its neighbour
            framed = (
                buf[pos + LDS01_PACKET_LEN] == LDS01_SYNC
                and LDS01_INDEX0 <= buf[pos + LDS01_PACKET_LEN + 1] < LDS01_INDEX0 + LDS01_PACKETS
            )
            if framed and self._checksum_ok(buf, pos):
                out.append(self._decode(buf, pos, base))
                pos += LDS01_PACKET_LEN
                self._aligned = True
                continue
            self.counters.bad_frames += 1
            self._discard(1)
            pos += 1
        del buf[:pos]
        self.counters.frames += len(out)
        return out

    def _discard(self, nbytes: int) -> None:
        if nbytes <= 0:
            return
        self.discarded_bytes += nbytes
        if self._aligned:  # one resync per loss of alignment, however many bytes it takes
            self._aligned = False
            self.counters.resyncs += 1

    def _checksum_ok(self, buf: bytearray, pos: int) -> bool:
        got = buf[pos + 40] | (buf[pos + 41] << 8)
        xv11 = lds01_checksum_xv11(buf, pos) == got
        sum8 = lds01_checksum_sum8(buf, pos) == got
        self.checksum_votes["xv11"] += xv11
        self.checksum_votes["sum8"] += sum8
        if self.checksum == "xv11":
            return xv11
        if self.checksum == "sum8":
            return sum8
        return True

    def _decode(self, buf: bytearray, pos: int, base: int) -> Lds01Packet:
        v = _LDS01_STRUCT.unpack_from(buf, pos)
        return Lds01Packet(
            sector=v[1] - LDS01_INDEX0,
            rpm=v[2] / 10.0,
            intensities=v[3:21:3],
            ranges_mm=v[4:21:3],
            checksum=v[21],
            stream_end=base + pos + LDS01_PACKET_LEN,
        )


def _readonly(a: FloatArray) -> FloatArray:
    a.flags.writeable = False
    return a


_LDS01_ANGLES_RAD = _readonly(np.deg2rad(np.arange(360, dtype=np.float64)))


class Lds01Assembler:
    """Sans-IO revolution assembly for LDS-01 packets (ROS angle = 359 − raw index, §2.1).

    A revolution is emitted when packet 59 arrives, or when the index wraps without it. Missing
    packets leave NaN sectors; a revolution with fewer than ``min_coverage`` of its 60 packets
    is counted in ``incomplete`` and not emitted. Packets before the first revolution start are
    ignored (the sensor was mid-turn when we started listening).
    """

    def __init__(self, min_coverage: float = 0.9) -> None:
        if not 0.0 <= min_coverage <= 1.0:
            raise ValueError(f"min_coverage must be in [0, 1], got {min_coverage}")
        self.min_coverage = min_coverage
        self.incomplete = 0
        # packets are only kept per packet; arrays are built once per revolution
        self._packets: list[Lds01Packet | None] = [None] * LDS01_PACKETS
        self._count = 0
        self._collecting = False
        self._last_index: int | None = None
        self._t_last_s = 0.0

    def reset(self) -> None:
        """Drop the revolution in progress (a new connection); counts are kept."""
        self._clear()
        self._collecting = False
        self._last_index = None

    def add(self, packet: Lds01Packet, t_s: float) -> Scan | None:
        """Add one packet whose last byte arrived at ``t_s``; return a finished revolution."""
        out: Scan | None = None
        index = packet.sector
        wrapped = self._last_index is not None and index <= self._last_index
        if self._collecting and wrapped:
            out = self._finish()
        elif not self._collecting and (index == 0 or wrapped):
            self._collecting = True
        self._last_index = index
        if not self._collecting:
            return None
        self._count += self._packets[index] is None
        self._packets[index] = packet
        self._t_last_s = t_s
        if index == LDS01_PACKETS - 1:
            out = self._finish()
        return out

    def _clear(self) -> None:
        self._packets = [None] * LDS01_PACKETS
        self._count = 0

    def _finish(self) -> Scan | None:
        packets, n_have = self._packets, self._count
        self._clear()
        if n_have == 0:
            return None
        if n_have < self.min_coverage * LDS01_PACKETS:
            self.incomplete += 1
            return None
        missing = (0,) * 6
        ranges_mm = np.array(
            [p.ranges_mm if p is not None else missing for p in packets], dtype=np.float64
        ).ravel()
        intens = np.array(
            [p.intensities if p is not None else missing for p in packets], dtype=np.float64
        ).ravel()
        rpm = sum(p.rpm for p in packets if p is not None) / n_have
        period_s = 60.0 / rpm if rpm > 1.0 else 60.0 / LDS01_NOMINAL_RPM
        last = self._last_index if self._last_index is not None else LDS01_PACKETS - 1
        # the last packet seen ends sector `last`; the middle is half a turn before sector 59 ends
        stamp_s = self._t_last_s + ((LDS01_PACKETS - 1 - last) / LDS01_PACKETS - 0.5) * period_s
        # ROS angle j holds raw index 359 - j: reversing the raw order sorts by angle
        ranges_m = np.where(ranges_mm > 0, ranges_mm / 1000.0, np.nan)[::-1].copy()
        return Scan(_LDS01_ANGLES_RAD, ranges_m, intens[::-1].copy(), stamp_s, 3.5, 0.12)


# ---------------------------------------------------------------------------------------------
# LDS-02 (LD08), hardware.md §2.2
# ---------------------------------------------------------------------------------------------

LDS02_BAUD = 115200
LDS02_HEADER = 0x54
LDS02_VER_LEN = (0x2C, 0xEC)  # the vendor driver also accepts 0x2C with the top 3 bits set
LDS02_PACKET_LEN = 47
LDS02_POINTS = 12
LDS02_SAMPLE_HZ = 2300.0
LDS02_TIMESTAMP_WRAP_MS = 30000  # [unconfirmed]; only informative here
_LDS02_STRUCT = struct.Struct("<BBHH" + "HB" * 12 + "HHB")
# LD08 optics: the beam origin is offset from the rotation axis (LD08 src/transform.cpp)
LD08_OFFSET_X_MM = 5.9
LD08_OFFSET_Y_MM = -20.14
LD08_SLOPE = 0.11923


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_4D = _crc8_table(0x4D)


def crc8_lds02(data: bytes | bytearray | memoryview) -> int:
    """CRC-8, polynomial 0x4D, init 0, MSB first, no final XOR (LD08 ``CrcTable``)."""
    crc = 0
    table = _CRC8_4D
    for b in data:
        crc = table[crc ^ b]
    return crc


class Lds02Packet(NamedTuple):
    """One 47-byte LDS-02 packet: 12 points between ``start_cdeg`` and ``end_cdeg``.

    Raw angles are in 0.01° and grow in the sensor's (clockwise) rotation direction.
    ``speed_dps`` is the rotation speed in degrees per second.
    """

    speed_dps: int
    start_cdeg: int
    end_cdeg: int
    distances_mm: tuple[int, ...]
    confidences: tuple[int, ...]
    timestamp_ms: int
    stream_end: int

    def span_deg(self) -> float:
        return ((self.end_cdeg - self.start_cdeg) % 36000) / 100.0

    def angles_deg(self) -> FloatArray:
        """Raw (clockwise) angle of each point, linearly interpolated start..end, in [0, 360).

        The vendor truncates the step to whole 0.01° (C integer division); we interpolate
        exactly and, as the vendor does, pin the last point to the end angle.
        """
        step = self.span_deg() / (LDS02_POINTS - 1)
        angles = self.start_cdeg / 100.0 + step * np.arange(LDS02_POINTS, dtype=np.float64)
        angles[-1] = (self.end_cdeg % 36000) / 100.0
        return np.mod(angles, 360.0)

    def plausible(self) -> bool:
        """The vendor's check: the packet spans at most 1.5× what the speed allows."""
        return self.span_deg() <= self.speed_dps * LDS02_POINTS / LDS02_SAMPLE_HZ * 1.5


class Lds02Parser(_StreamParser):
    """Sans-IO LDS-02 packet parser: header 0x54 0x2C, CRC-8/0x4D over bytes 0..45, resync.

    A CRC-valid packet that spans more angle than its speed allows is counted as a bad frame
    and dropped, as the vendor driver does.
    """

    def feed(self, data: bytes | bytearray | memoryview) -> list[Lds02Packet]:
        buf = self._buf
        buf += data
        self._fed += len(data)
        base = self._fed - len(buf)
        n = len(buf)
        out: list[Lds02Packet] = []
        pos = 0
        while True:
            p = buf.find(LDS02_HEADER, pos)
            if p < 0:
                self._discard(n - pos)
                pos = n
                break
            self._discard(p - pos)
            pos = p
            if n - pos < 2:
                break
            if buf[pos + 1] not in LDS02_VER_LEN:
                self._discard(1)
                pos += 1
                continue
            if n - pos < LDS02_PACKET_LEN:
                break
            end = pos + LDS02_PACKET_LEN
            view = memoryview(buf)[pos : end - 1]
            try:
                crc_ok = crc8_lds02(view) == buf[end - 1]
            finally:
                view.release()
            if not crc_ok:
                self.counters.bad_frames += 1
                self._discard(1)
                pos += 1
                continue
            packet = self._decode(buf, pos, base)
            pos = end
            self._aligned = True
            if packet.plausible():
                out.append(packet)
            else:
                self.counters.bad_frames += 1
                self.discarded_bytes += LDS02_PACKET_LEN
        del buf[:pos]
        self.counters.frames += len(out)
        return out

    def _discard(self, nbytes: int) -> None:
        if nbytes <= 0:
            return
        self.discarded_bytes += nbytes
        if self._aligned:
            self._aligned = False
            self.counters.resyncs += 1

    @staticmethod
    def _decode(buf: bytearray, pos: int, base: int) -> Lds02Packet:
        v = _LDS02_STRUCT.unpack_from(buf, pos)
        return Lds02Packet(
            speed_dps=v[2],
            start_cdeg=v[3],
            distances_mm=v[4:28:2],
            confidences=v[5:28:2],
            end_cdeg=v[28],
            timestamp_ms=v[29],
            stream_end=base + pos + LDS02_PACKET_LEN,
        )


def ld08_correct(distance_mm: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The LD08 offset geometry: (range from the rotation axis in mm, angle shift in degrees).

    x = d + 5.9, y = 0.11923·d − 20.14, d' = hypot(x, y), shift = atan(y / x)
    (LD08 ``SlTransform::Transform``); the right-hand angle is (360 − raw) + shift.
    """
    x = distance_mm + LD08_OFFSET_X_MM
    y = distance_mm * LD08_SLOPE + LD08_OFFSET_Y_MM
    return np.hypot(x, y), np.degrees(np.arctan(y / x))


class Lds02Assembler:
    """Sans-IO revolution assembly for LDS-02 packets (LD08 ``AssemblePacket``/``ToLaserscan``).

    A revolution ends where a point's raw angle falls more than 180° below the previous one (the
    vendor uses 350°, which misses the wrap when a packet near 0° is lost). Angles become
    counter-clockwise as (360 − raw), plus the LD08 offset-geometry shift when
    ``geometry_correction`` is on. With ``bins`` set, points are binned to ``bins`` equal
    sectors centred on k·360°/bins keeping the nearest return per sector (the vendor keeps the
    minimum too); with ``bins=None`` every point is returned, sorted by angle. Revolutions with
    fewer than ``min_coverage`` of the points the speed implies are counted in ``incomplete``.
    """

    def __init__(
        self,
        bins: int | None = 360,
        geometry_correction: bool = True,
        min_coverage: float = 0.9,
    ) -> None:
        if bins is not None and not 1 <= bins <= 8192:
            raise ValueError(f"bins must be in 1..8192 or None, got {bins}")
        if not 0.0 <= min_coverage <= 1.0:
            raise ValueError(f"min_coverage must be in [0, 1], got {min_coverage}")
        self.bins = bins
        self.geometry_correction = geometry_correction
        self.min_coverage = min_coverage
        self.incomplete = 0
        # (packet, first point, end point) per packet; arrays are built once per revolution
        self._segments: list[tuple[Lds02Packet, int, int]] = []
        self._n_points = 0
        self._collecting = False
        self._prev_angle: float | None = None
        self._speed_sum = 0.0
        self._speed_n = 0
        self._bin_angles = (
            _readonly(np.arange(bins, dtype=np.float64) * (2.0 * math.pi / bins))
            if bins is not None
            else None
        )

    def reset(self) -> None:
        """Drop the revolution in progress (a new connection); counts are kept."""
        self._clear()
        self._collecting = False
        self._prev_angle = None

    def add(self, packet: Lds02Packet, t_s: float) -> Scan | None:
        """Add one packet whose last byte arrived at ``t_s``; return a finished revolution."""
        start = (packet.start_cdeg % 36000) / 100.0
        end = (packet.end_cdeg % 36000) / 100.0
        prev, self._prev_angle = self._prev_angle, end
        self._speed_sum += packet.speed_dps
        self._speed_n += 1
        if prev is not None and start < prev - 180.0:
            i = 0  # the wrap fell between packets
        elif end < start:  # the wrap is inside this packet (spans are far below 180°)
            i = int(np.flatnonzero(np.diff(packet.angles_deg()) < -180.0)[0]) + 1
        else:
            self._push(packet, 0, LDS02_POINTS)
            return None
        self._push(packet, 0, i)
        out: Scan | None = None
        if self._collecting:
            # the revolution ended just before point i, measured (12 - i) samples before t_s
            out = self._finish(t_s - (LDS02_POINTS - i) / LDS02_SAMPLE_HZ)
        self._collecting = True
        self._clear()
        self._speed_sum, self._speed_n = packet.speed_dps, 1
        self._push(packet, i, LDS02_POINTS)
        return out

    def _push(self, packet: Lds02Packet, lo: int, hi: int) -> None:
        if self._collecting and hi > lo:
            self._segments.append((packet, lo, hi))
            self._n_points += hi - lo

    def _clear(self) -> None:
        self._segments = []
        self._n_points = 0
        self._speed_sum = 0.0
        self._speed_n = 0

    def _points(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Raw angles (deg, clockwise), distances (mm) and confidences of the revolution."""
        segs = self._segments
        start_c = np.array([p.start_cdeg for p, _, _ in segs], dtype=np.float64) % 36000
        end_c = np.array([p.end_cdeg for p, _, _ in segs], dtype=np.float64) % 36000
        step = np.mod(end_c - start_c, 36000.0) / (100.0 * (LDS02_POINTS - 1))
        ang = start_c[:, None] / 100.0 + step[:, None] * np.arange(LDS02_POINTS)
        ang[:, -1] = end_c / 100.0  # pinned to the end angle, as Lds02Packet.angles_deg
        ang = np.mod(ang, 360.0)
        dist = np.array([p.distances_mm for p, _, _ in segs], dtype=np.float64)
        conf = np.array([p.confidences for p, _, _ in segs], dtype=np.float64)
        keep = np.ones(ang.shape, dtype=bool)
        for j, (_, lo, hi) in enumerate(segs):
            if lo or hi != LDS02_POINTS:
                keep[j, :lo] = False
                keep[j, hi:] = False
        return ang[keep], dist[keep], conf[keep]

    def _finish(self, end_s: float) -> Scan | None:
        if not self._segments:
            return None
        speed_dps = self._speed_sum / self._speed_n if self._speed_n else 0.0
        if speed_dps <= 0.0:
            self.incomplete += 1
            return None
        expected = LDS02_SAMPLE_HZ * 360.0 / speed_dps
        if self._n_points < self.min_coverage * expected:
            self.incomplete += 1
            return None
        raw_deg, dist_mm, conf = self._points()
        valid = dist_mm > 0
        angle_deg = 360.0 - raw_deg
        range_mm = dist_mm
        if self.geometry_correction:
            corrected_mm, shift_deg = ld08_correct(dist_mm[valid])
            angle_deg[valid] += shift_deg
            range_mm = dist_mm.copy()
            range_mm[valid] = corrected_mm
        angle_deg = np.mod(angle_deg, 360.0)
        ranges_m = np.where(valid, range_mm / 1000.0, np.nan)
        stamp_s = end_s - 0.5 * 360.0 / speed_dps
        if self.bins is None or self._bin_angles is None:
            order = np.argsort(angle_deg, kind="stable")
            return Scan(
                np.deg2rad(angle_deg[order]), ranges_m[order], conf[order], stamp_s, 8.0, 0.16
            )
        return self._binned(angle_deg, ranges_m, conf, valid, stamp_s, self._bin_angles)

    def _binned(
        self,
        angle_deg: FloatArray,
        ranges_m: FloatArray,
        conf: FloatArray,
        valid: npt.NDArray[np.bool_],
        stamp_s: float,
        bin_angles: FloatArray,
    ) -> Scan:
        assert self.bins is not None
        nb = self.bins
        b = np.rint(angle_deg[valid] * (nb / 360.0)).astype(np.int64) % nb
        r = ranges_m[valid]
        c = conf[valid]
        out_r = np.full(nb, np.nan, dtype=np.float64)
        out_c = np.zeros(nb, dtype=np.float64)
        if b.size:
            order = np.lexsort((r, b))  # by bin, then nearest first
            first = np.unique(b[order], return_index=True)[1]
            pick = order[first]
            out_r[b[pick]] = r[pick]
            out_c[b[pick]] = c[pick]
        return Scan(bin_angles, out_r, out_c, stamp_s, 8.0, 0.16)


# ---------------------------------------------------------------------------------------------
# Settings and the async drivers
# ---------------------------------------------------------------------------------------------

_LDS01_ONLY = frozenset({"checksum", "start_motor", "stop_on_close"})
_LDS02_ONLY = frozenset({"bins", "geometry_correction"})


class LidarSettings(BaseModel):
    """Which LiDAR and how to drive it. Options that do not apply to ``model`` are an error."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: Literal["lds01", "lds02"]
    port: str = Field(min_length=1, description="device path, pty:/dev/pts/N or pyserial URL")
    baudrate: int | None = Field(default=None, gt=0, description="default 230400 / 115200")
    # LDS-01 only
    checksum: Lds01Checksum = "none"
    start_motor: bool = True
    stop_on_close: bool = True
    # LDS-02 only
    bins: int | None = Field(default=360, ge=1, le=8192)
    geometry_correction: bool = True
    # both
    min_coverage: float = Field(default=0.9, ge=0.0, le=1.0)
    require_at_open: bool = True
    reconnect_initial_s: float = Field(default=0.05, gt=0.0, le=60.0)
    reconnect_max_s: float = Field(default=2.0, gt=0.0, le=600.0)
    read_size: int = Field(default=4096, ge=64, le=1 << 20)

    @model_validator(mode="after")
    def _options_fit_model(self) -> Self:
        foreign = _LDS02_ONLY if self.model == "lds01" else _LDS01_ONLY
        wrong = sorted(foreign & self.model_fields_set)
        if wrong:
            raise ValueError(f"option(s) {', '.join(wrong)} do not apply to model {self.model}")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be >= reconnect_initial_s")
        return self

    @property
    def effective_baudrate(self) -> int:
        if self.baudrate is not None:
            return self.baudrate
        return LDS01_BAUD if self.model == "lds01" else LDS02_BAUD


def _settings(model: str, port: str, opts: dict[str, Any]) -> LidarSettings:
    try:
        return LidarSettings(model=model, port=port, **opts)
    except pydantic.ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors()
        )
        raise ConfigError(f"lidar settings ({model} on {port!r}): {problems}") from exc


def backoff_s(attempt: int, initial_s: float, max_s: float, rng: random.Random) -> float:
    """Reconnect delay: doubling from ``initial_s``, capped at ``max_s``, jittered to 50–100 %."""
    base = min(max_s, initial_s * 2.0 ** min(attempt, 60))
    return base * rng.uniform(0.5, 1.0)


T = TypeVar("T")


class LatestWins(Generic[T]):
    """A one-slot mailbox whose overflow policy is "latest wins": a new item replaces an unread
    one and the replaced one is counted in ``dropped``, so a slow reader never builds a backlog.
    """

    policy: ClassVar[str] = "latest wins"

    def __init__(self) -> None:
        self._item: T | None = None
        self._changed = asyncio.Event()
        self.dropped = 0

    def put(self, item: T) -> bool:
        """Store ``item``; True when it replaced an unread one."""
        replaced = self._item is not None
        self.dropped += replaced
        self._item = item
        self._changed.set()
        return replaced

    def take(self) -> T | None:
        item, self._item = self._item, None
        return item

    def poke(self) -> None:
        """Wake waiters without an item (the link changed state)."""
        self._changed.set()

    async def wait(self) -> None:
        """Wait for the next ``put`` or ``poke``."""
        self._changed.clear()
        await self._changed.wait()


@dataclass
class LdsStats:
    """Scan-level counts; packet-level ones are in ``Device.counters``."""

    bytes_in: int = 0
    scans: int = 0
    scans_overwritten: int = 0
    scans_incomplete: int = 0
    discarded_bytes: int = 0


class _Packet(Protocol):
    @property
    def stream_end(self) -> int: ...


P = TypeVar("P", bound=_Packet)
P_co = TypeVar("P_co", bound=_Packet, covariant=True)
P_contra = TypeVar("P_contra", bound=_Packet, contravariant=True)


class _Parser(Protocol[P_co]):
    discarded_bytes: int

    def feed(self, data: bytes | bytearray | memoryview) -> Sequence[P_co]: ...

    def reset(self) -> None: ...


class _Assembler(Protocol[P_contra]):
    incomplete: int

    def add(self, packet: P_contra, t_s: float) -> Scan | None: ...

    def reset(self) -> None: ...


Streams = tuple[asyncio.StreamReader, asyncio.StreamWriter]


class LdsDriver(Lidar, Generic[P]):
    """Common async machinery: one reader task per open driver, reconnect, latest scan wins.

    ``counters.frames`` / ``bad_frames`` / ``resyncs`` count packets, ``counters.dropped``
    counts revolutions lost (overwritten unread, or incomplete), ``disconnects`` /
    ``reconnects`` the link. While the port is gone, :meth:`read_scan` raises
    DeviceDisconnected at once and the reader task reopens the port with capped, jittered
    backoff; the parser and assembler restart with the new byte stream.
    """

    MODEL: ClassVar[Literal["lds01", "lds02"]]
    NAME: ClassVar[str]
    # warn once per connection when this many bytes produced no packet
    _NO_FRAME_WARN_BYTES: ClassVar[int] = 8192

    def __init__(self, port: str, *, now: Callable[[], float] | None = None, **opts: Any) -> None:
        super().__init__(now=now)
        self.settings = _settings(self.MODEL, port, opts)
        self.port = self.settings.port
        self.stats = LdsStats()
        self._mailbox: LatestWins[Scan] = LatestWins()
        self._link_up = asyncio.Event()
        self._down_reason = "not opened"
        self._streams: Streams | None = None
        self._task: asyncio.Task[None] | None = None
        self._rng = random.Random()
        self._byte_s = 10.0 / self.settings.effective_baudrate  # 8N1: 10 bit times per byte
        self._parser: _Parser[P] = self._new_parser()
        self._assembler: _Assembler[P] = self._new_assembler()

    @classmethod
    def from_settings(
        cls, settings: LidarSettings, *, now: Callable[[], float] | None = None
    ) -> Self:
        if settings.model != cls.MODEL:
            raise ConfigError(f"{cls.__name__} cannot drive a {settings.model} (settings.model)")
        opts = settings.model_dump(exclude={"model", "port"}, exclude_unset=True)
        return cls(settings.port, now=now, **opts)

    # -- model hooks ---------------------------------------------------------------------------

    @abc.abstractmethod
    def _new_parser(self) -> _Parser[P]: ...

    @abc.abstractmethod
    def _new_assembler(self) -> _Assembler[P]: ...

    async def _on_connect(self, writer: asyncio.StreamWriter) -> None:
        """Send whatever the sensor needs to start streaming."""

    async def _before_close(self, writer: asyncio.StreamWriter) -> None:
        """Send whatever the sensor needs to stop; the caller tolerates errors."""

    # -- public state --------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._link_up.is_set()

    @property
    def down_reason(self) -> str:
        """Why the link is down ("" while it is up)."""
        return "" if self.connected else self._down_reason

    async def wait_connected(self, timeout_s: float | None = 5.0) -> None:
        """Wait until the port is open (e.g. after a replug); DeviceTimeout if not in time."""
        try:
            async with asyncio.timeout(timeout_s):
                await self._link_up.wait()
        except TimeoutError as exc:
            raise self._count_timeout("wait_connected", timeout_s or 0.0) from exc

    # -- lifecycle -----------------------------------------------------------------------------

    async def _open(self) -> None:
        streams: Streams | None
        try:
            streams = await self._connect()
        except DeviceDisconnected as exc:
            if self.settings.require_at_open:
                raise
            log.warning("%s: %s absent at open (%s); will keep trying", self.NAME, self.port, exc)
            self._down_reason = str(exc)
            streams = None
        self._task = asyncio.create_task(self._run(streams), name=f"{self.NAME}:{self.port}")

    async def _close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
            except Exception:  # already logged by _run; closing must not raise
                log.debug("%s: reader task had failed", self.NAME)
        streams, self._streams = self._streams, None
        self._set_link(False, "closed")
        if streams is not None:
            try:
                async with asyncio.timeout(0.5):
                    await self._before_close(streams[1])
            except (OSError, TimeoutError) as exc:
                log.debug("%s: could not send stop: %s", self.NAME, exc)
            await close_port(streams[1])

    async def _connect(self) -> Streams:
        reader, writer = await open_port(self.port, self.settings.effective_baudrate)
        try:
            async with asyncio.timeout(1.0):
                await self._on_connect(writer)
        except (OSError, TimeoutError) as exc:
            await close_port(writer)
            raise DeviceDisconnected(f"{self.NAME} on {self.port}: start failed: {exc}") from exc
        self._parser.reset()  # a new byte stream: no framing state carries over
        self._assembler.reset()
        self._streams = (reader, writer)
        self._set_link(True, "")
        return reader, writer

    def _set_link(self, up: bool, reason: str) -> None:
        if up:
            self._link_up.set()
        else:
            self._link_up.clear()
            self._down_reason = reason
        self._mailbox.poke()

    async def _run(self, streams: Streams | None) -> None:
        attempt = 0
        s = self.settings
        try:
            while True:
                if streams is None:
                    delay_s = backoff_s(
                        attempt, s.reconnect_initial_s, s.reconnect_max_s, self._rng
                    )
                    await asyncio.sleep(delay_s)
                    attempt += 1
                    try:
                        streams = await self._connect()
                    except DeviceError as exc:
                        log.debug("%s: reconnect to %s failed: %s", self.NAME, self.port, exc)
                        continue
                    self.counters.reconnects += 1
                    log.info("%s: reconnected to %s", self.NAME, self.port)
                    attempt = 0
                try:
                    await self._pump(streams[0])
                    reason = "end of stream"
                except OSError as exc:  # serial.SerialException is an OSError
                    reason = f"{type(exc).__name__}: {exc}"
                self.counters.disconnects += 1
                log.warning("%s: %s disconnected (%s)", self.NAME, self.port, reason)
                self._streams = None
                self._set_link(False, reason)
                await close_port(streams[1])
                streams = None
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug, not a device fault: report it, do not retry
            log.exception("%s: reader task failed", self.NAME)
            self._set_link(False, f"reader failed: {type(exc).__name__}: {exc}")
            raise

    async def _pump(self, reader: asyncio.StreamReader) -> None:
        fed = 0
        frames = 0
        warned = False
        parser = self._parser
        assembler = self._assembler
        while True:
            data = await reader.read(self.settings.read_size)
            if not data:
                return
            t_s = self.now_s()
            fed += len(data)
            self.stats.bytes_in += len(data)
            packets = parser.feed(data)
            frames += len(packets)
            for packet in packets:
                # date each packet by its last byte, not by when the whole chunk arrived
                scan = assembler.add(packet, t_s - (fed - packet.stream_end) * self._byte_s)
                if scan is not None:
                    self._publish(scan)
            self._sync_stats()
            if not warned and frames == 0 and fed >= self._NO_FRAME_WARN_BYTES:
                warned = True
                log.warning(
                    "%s on %s: %d bytes and no valid packet; wrong model or baud rate?",
                    self.NAME,
                    self.port,
                    fed,
                )

    def _publish(self, scan: Scan) -> None:
        self.stats.scans += 1
        if self._mailbox.put(scan):
            self.stats.scans_overwritten += 1
            self.counters.dropped += 1

    def _sync_stats(self) -> None:
        new = self._assembler.incomplete - self.stats.scans_incomplete
        if new > 0:
            self.stats.scans_incomplete += new
            self.counters.dropped += new
        self.stats.discarded_bytes = self._parser.discarded_bytes

    async def _read_scan(self) -> Scan:
        while True:
            scan = self._mailbox.take()
            if scan is not None:
                return scan
            task = self._task
            if task is not None and task.done():
                raise DeviceError(f"{self.NAME} on {self.port}: {self._down_reason}")
            if not self.connected:
                raise DeviceDisconnected(
                    f"{self.NAME} on {self.port} is disconnected ({self._down_reason}); "
                    "reconnecting in the background"
                )
            await self._mailbox.wait()


class LDS01(LdsDriver[Lds01Packet]):
    """ROBOTIS LDS-01 (HLS-LFCD2) at 230400 baud: ``b`` starts the motor, ``e`` stops it.

    Units bought after October 2017 spin at power-on; ``b`` is sent anyway (harmless) unless
    ``start_motor=False``. ``checksum`` is "none" (framing only, the default, because neither
    candidate algorithm is confirmed), "xv11" or "sum8"; see :class:`Lds01Parser`.
    """

    MODEL = "lds01"
    NAME = "LDS-01"

    def _new_parser(self) -> Lds01Parser:
        return Lds01Parser(self.settings.checksum, self.counters)

    def _new_assembler(self) -> Lds01Assembler:
        return Lds01Assembler(self.settings.min_coverage)

    async def _on_connect(self, writer: asyncio.StreamWriter) -> None:
        if self.settings.start_motor:
            writer.write(LDS01_START)
            await writer.drain()

    @property
    def checksum_votes(self) -> dict[str, int]:
        """How many framed packets passed each candidate checksum (to settle §2.1 on hardware)."""
        parser = self._parser
        assert isinstance(parser, Lds01Parser)
        return dict(parser.checksum_votes)

    async def _before_close(self, writer: asyncio.StreamWriter) -> None:
        if self.settings.stop_on_close:
            writer.write(LDS01_STOP)
            await writer.drain()


class LDS02(LdsDriver[Lds02Packet]):
    """ROBOTIS LDS-02 (LD08) at 115200 baud; transmit-only, it streams once spinning stably.

    ``bins`` (default 360, 1° sectors like the LDS-01) or None for every point;
    ``geometry_correction`` applies the LD08 offset geometry (default on, as the vendor does).
    """

    MODEL = "lds02"
    NAME = "LDS-02"

    def _new_parser(self) -> Lds02Parser:
        return Lds02Parser(self.counters)

    def _new_assembler(self) -> Lds02Assembler:
        s = self.settings
        return Lds02Assembler(s.bins, s.geometry_correction, s.min_coverage)


_DRIVERS: dict[str, type[LdsDriver[Any]]] = {"lds01": LDS01, "lds02": LDS02}


def lidar_from_settings(
    settings: LidarSettings, *, now: Callable[[], float] | None = None
) -> LdsDriver[Any]:
    return _DRIVERS[settings.model].from_settings(settings, now=now)


def make_lidar(
    model: str, port: str, *, now: Callable[[], float] | None = None, **opts: Any
) -> LdsDriver[Any]:
    """The driver for ``model`` ("lds01" or "lds02"); bad options raise ConfigError."""
    settings = _settings(model, port, opts)
    return lidar_from_settings(settings, now=now)
