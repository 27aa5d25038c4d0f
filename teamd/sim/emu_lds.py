"""Byte-level LDS-01 / LDS-02 emulators on real pseudo-terminals.

Each emulator opens a pty, exposes ``.port`` (``pty:/dev/pts/N``, or ``pty:<link>`` when a
stable symlink is asked for, the way udev names a real sensor) and streams the sensor's packets
at the sensor's own rate, so :mod:`teamd.io.lds` runs unchanged against it. What the sensor
"sees" comes from a :data:`RangeSource`: a vectorised callable from counter-clockwise sensor
angles (rad) to ranges (m; NaN, inf or <= 0 for no return), which the simulator can back with
ray casting. ``unplug()`` / ``replug()`` close and recreate the pty to test hot-unplug; with
``link`` set the port string survives the replug (a bare ``/dev/pts/N`` does not come back).

Packet layouts: ``/work/shared/specs/hardware.md`` §2.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import struct
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Literal, Self

import numpy as np

from teamd.io.base import FloatArray
from teamd.io.lds import (
    LD08_OFFSET_X_MM,
    LD08_OFFSET_Y_MM,
    LD08_SLOPE,
    LDS01_INDEX0,
    LDS01_PACKETS,
    LDS01_START,
    LDS01_STOP,
    LDS01_SYNC,
    LDS02_HEADER,
    LDS02_POINTS,
    LDS02_SAMPLE_HZ,
    LDS02_TIMESTAMP_WRAP_MS,
    crc8_lds02,
    ld08_correct,
    lds01_checksum_sum8,
    lds01_checksum_xv11,
)

log = logging.getLogger(__name__)

__all__ = [
    "Lds01Emulator",
    "Lds02Emulator",
    "RangeSource",
    "constant_ranges",
    "encode_lds01_packet",
    "encode_lds02_packet",
    "ld08_raw_distance_mm",
    "per_angle",
]

RangeSource = Callable[[FloatArray], FloatArray]
"""angles_rad (n,) counter-clockwise in the sensor frame -> ranges_m (n,); NaN/inf/<=0 = none."""

EmuChecksum = Literal["xv11", "sum8", "zero"]


def constant_ranges(range_m: float) -> RangeSource:
    """Every beam sees a wall at ``range_m`` (a circular room)."""

    def source(angles_rad: FloatArray) -> FloatArray:
        return np.full(angles_rad.shape, range_m, dtype=np.float64)

    return source


def per_angle(fn: Callable[[float], float | None]) -> RangeSource:
    """Adapt a per-beam callable (angle rad -> range m, or None for no return)."""

    def source(angles_rad: FloatArray) -> FloatArray:
        out = np.empty(angles_rad.shape, dtype=np.float64)
        for i, a in enumerate(angles_rad.tolist()):
            r = fn(a)
            out[i] = math.nan if r is None else r
        return out

    return source


def _to_mm(ranges_m: FloatArray, max_range_m: float) -> FloatArray:
    """Metres to the wire's integer millimetres; no return (and beyond max range) is 0."""
    r = np.asarray(ranges_m, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0.0) & (r <= max_range_m)
    return np.where(ok, np.rint(np.where(ok, r, 0.0) * 1000.0), 0.0).clip(0, 65535)


# ---------------------------------------------------------------------------------------------
# encoders (sans-IO)
# ---------------------------------------------------------------------------------------------

_LDS01_STRUCT = struct.Struct("<BBH" + "HHH" * 6)


def encode_lds01_packet(
    index: int,
    rpm: float,
    ranges_mm: Sequence[int],
    intensities: Sequence[int],
    checksum: EmuChecksum = "xv11",
) -> bytes:
    """One 42-byte LDS-01 packet (index 0..59 covers raw angles 6·index .. 6·index + 5)."""
    if not 0 <= index < LDS01_PACKETS:
        raise ValueError(f"LDS-01 packet index must be 0..59, got {index}")
    if len(ranges_mm) != 6 or len(intensities) != 6:
        raise ValueError("an LDS-01 packet carries exactly 6 readings")
    fields: list[int] = [LDS01_SYNC, LDS01_INDEX0 + index, round(rpm * 10) & 0xFFFF]
    for inten, rng in zip(intensities, ranges_mm, strict=True):
        fields += [int(inten) & 0xFFFF, int(rng) & 0xFFFF, 0]
    body = _LDS01_STRUCT.pack(*fields)
    if checksum == "xv11":
        chk = lds01_checksum_xv11(body)
    elif checksum == "sum8":
        chk = lds01_checksum_sum8(body)
    else:
        chk = 0
    return body + struct.pack("<H", chk)


_LDS02_STRUCT = struct.Struct("<BBHH" + "HB" * 12 + "HH")


def encode_lds02_packet(
    speed_dps: int,
    start_cdeg: int,
    end_cdeg: int,
    distances_mm: Sequence[int],
    confidences: Sequence[int],
    timestamp_ms: int,
    ver_len: int = 0x2C,
) -> bytes:
    """One 47-byte LDS-02 packet with its CRC-8."""
    if len(distances_mm) != LDS02_POINTS or len(confidences) != LDS02_POINTS:
        raise ValueError("an LDS-02 packet carries exactly 12 points")
    fields: list[int] = [LDS02_HEADER, ver_len, speed_dps & 0xFFFF, start_cdeg % 36000]
    for d, c in zip(distances_mm, confidences, strict=True):
        fields += [int(d) & 0xFFFF, int(c) & 0xFF]
    fields += [end_cdeg % 36000, timestamp_ms & 0xFFFF]
    body = _LDS02_STRUCT.pack(*fields)
    return body + bytes([crc8_lds02(body)])


def ld08_raw_distance_mm(range_mm: FloatArray) -> FloatArray:
    """Invert the LD08 offset geometry: the raw distance d whose corrected range is ``range_mm``.

    Solves (d + 5.9)² + (0.11923·d − 20.14)² = R² for the positive root; 0 where no positive
    root exists (closer than the optics allow) or R is 0.
    """
    r = np.asarray(range_mm, dtype=np.float64)
    a = 1.0 + LD08_SLOPE**2
    b = 2.0 * (LD08_OFFSET_X_MM + LD08_SLOPE * LD08_OFFSET_Y_MM)
    c = LD08_OFFSET_X_MM**2 + LD08_OFFSET_Y_MM**2 - r * r
    disc = b * b - 4.0 * a * c
    root = (-b + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    return np.where((r > 0) & (disc >= 0) & (root > 0), root, 0.0)


# ---------------------------------------------------------------------------------------------
# the pty machinery
# ---------------------------------------------------------------------------------------------


class _PtyEmulator:
    """A pty whose master end streams packets at ``packet_rate_hz`` while ``streaming``.

    Writes wait for the reader (a full pty buffer); bytes that cannot be written within
    ``write_timeout_s`` are dropped and counted in ``dropped_bytes``, as a UART with nobody
    listening loses them.
    """

    tick_s = 0.01
    write_timeout_s = 0.5

    def __init__(
        self,
        *,
        link: str | os.PathLike[str] | None = None,
        now: Callable[[], float] | None = None,
    ) -> None:
        self._link = Path(link) if link is not None else None
        self._now = now if now is not None else time.monotonic
        self._master: int | None = None
        self._slave: int | None = None
        self._path = ""
        self._serve_task: asyncio.Task[None] | None = None
        self._progress = asyncio.Event()
        self.streaming = True
        self.packets_sent = 0
        self.bytes_sent = 0
        self.dropped_bytes = 0
        self.commands: deque[bytes] = deque(maxlen=256)  # bounded: oldest commands fall off
        self._seq = 0

    # -- what a model provides -----------------------------------------------------------------

    @property
    def packet_rate_hz(self) -> float:
        raise NotImplementedError

    def _packet(self, seq: int) -> bytes:
        raise NotImplementedError

    def _on_command(self, data: bytes) -> None:
        """Bytes the driver wrote to the sensor."""

    # -- public --------------------------------------------------------------------------------

    @property
    def port(self) -> str:
        if self._link is not None:
            return f"pty:{self._link}"
        if not self._path:
            raise RuntimeError("emulator is not open")
        return f"pty:{self._path}"

    @property
    def pty_path(self) -> str:
        """The current /dev/pts/N (changes on replug)."""
        return self._path

    @property
    def plugged(self) -> bool:
        return self._master is not None

    async def __aenter__(self) -> Self:
        self._plug()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.unplug()

    async def unplug(self) -> None:
        """The cable is pulled: the pty (and the link) disappear; a driver's read fails."""
        task, self._serve_task = self._serve_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        master, slave = self._master, self._slave
        self._master = self._slave = None
        if master is not None:
            asyncio.get_running_loop().remove_reader(master)
            os.close(master)
        if slave is not None:
            os.close(slave)
        if self._link is not None:
            with contextlib.suppress(FileNotFoundError):
                self._link.unlink()

    async def replug(self) -> None:
        """Plug back in: a fresh pty, the link repointed at it, streaming from where it was."""
        if self.plugged:
            await self.unplug()
        self._plug()

    def inject(self, data: bytes) -> None:
        """Write raw bytes now (garbage, a truncated packet) between the regular packets."""
        if self._master is None:
            raise RuntimeError("emulator is unplugged")
        with contextlib.suppress(BlockingIOError):
            self.bytes_sent += os.write(self._master, data)

    async def wait_sent(self, packets: int, timeout_s: float = 5.0) -> None:
        """Wait until ``packets`` more packets have been written."""
        target = self.packets_sent + packets
        await self.wait_until(lambda: self.packets_sent >= target, timeout_s)

    async def wait_until(self, predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
        """Wait until ``predicate()`` holds, re-checked after every write and command."""
        async with asyncio.timeout(timeout_s):
            while not predicate():
                self._progress.clear()
                await self._progress.wait()

    # -- internals -----------------------------------------------------------------------------

    def _plug(self) -> None:
        master, slave = os.openpty()
        try:
            tty.setraw(slave)  # no echo, no CR/LF translation: binary packets pass unchanged
            os.set_blocking(master, False)
            path = os.ttyname(slave)
            if self._link is not None:
                tmp = self._link.with_name(self._link.name + ".new")
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                tmp.symlink_to(path)
                tmp.replace(self._link)
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        # the emulator keeps the slave open too, so the master never sees EIO between drivers
        self._master, self._slave, self._path = master, slave, path
        asyncio.get_running_loop().add_reader(master, self._readable)
        self._serve_task = asyncio.create_task(self._serve(), name=f"emu:{path}")
        log.debug("%s plugged at %s", type(self).__name__, path)

    def _readable(self) -> None:
        if self._master is None:
            return
        try:
            data = os.read(self._master, 1024)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if data:
            self.commands.append(data)
            self._on_command(data)
            self._progress.set()

    async def _serve(self) -> None:
        t0 = self._now()
        sent = 0
        max_burst = max(1, round(self.packet_rate_hz * 0.1))
        while True:
            await asyncio.sleep(self.tick_s)
            if not self.streaming:
                t0, sent = self._now(), 0
                continue
            due = int((self._now() - t0) * self.packet_rate_hz) - sent
            if due > max_burst:  # the loop stalled: a real sensor's bytes would be lost anyway
                sent += due - max_burst
                self._seq += due - max_burst
                due = max_burst
            if due <= 0:
                continue
            chunk = b"".join(self._packet(self._seq + i) for i in range(due))
            self._seq += due
            sent += due
            await self._write(chunk)
            self.packets_sent += due
            self._progress.set()

    async def _write(self, data: bytes) -> None:
        view = memoryview(data)
        loop = asyncio.get_running_loop()
        while view and self._master is not None:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                ready: asyncio.Future[None] = loop.create_future()
                fd = self._master

                def wake(fut: asyncio.Future[None] = ready) -> None:
                    if not fut.done():
                        fut.set_result(None)

                loop.add_writer(fd, wake)
                try:
                    await asyncio.wait_for(ready, self.write_timeout_s)
                except TimeoutError:
                    self.dropped_bytes += len(view)
                    return
                finally:
                    loop.remove_writer(fd)
                continue
            except OSError:
                self.dropped_bytes += len(view)
                return
            self.bytes_sent += n
            view = view[n:]


class Lds01Emulator(_PtyEmulator):
    """An LDS-01 (HLS-LFCD2): 60 packets of 6 readings per turn at ``rpm``.

    ``b`` starts and ``e`` stops the stream; ``spin_at_power`` models units after Oct 2017,
    which stream without ``b``. ``checksum`` picks the candidate the emulator writes (the
    real one is unconfirmed; the driver's default ignores it). Ranges beyond
    ``max_range_m`` (and no return) are sent as 0.
    """

    def __init__(
        self,
        ranges: RangeSource | None = None,
        *,
        rpm: float = 300.0,
        intensity: int = 1000,
        checksum: EmuChecksum = "xv11",
        spin_at_power: bool = True,
        max_range_m: float = 3.5,
        link: str | os.PathLike[str] | None = None,
        now: Callable[[], float] | None = None,
    ) -> None:
        super().__init__(link=link, now=now)
        if not 0.0 < rpm < 6553.5:
            raise ValueError(f"rpm must be in (0, 6553.5), got {rpm}")
        self.ranges = ranges if ranges is not None else constant_ranges(2.0)
        self.rpm = rpm
        self.intensity = intensity
        self.checksum: EmuChecksum = checksum
        self.max_range_m = max_range_m
        self.streaming = spin_at_power

    @property
    def packet_rate_hz(self) -> float:
        return self.rpm / 60.0 * LDS01_PACKETS

    def _packet(self, seq: int) -> bytes:
        index = seq % LDS01_PACKETS
        raw = 6 * index + np.arange(6)
        angles_rad = np.deg2rad((359 - raw).astype(np.float64))  # ROS angle = 359 − raw index
        mm = _to_mm(self.ranges(angles_rad), self.max_range_m).astype(int).tolist()
        return encode_lds01_packet(index, self.rpm, mm, [self.intensity] * 6, self.checksum)

    def _on_command(self, data: bytes) -> None:
        for byte in data:
            if bytes([byte]) == LDS01_START:
                self.streaming = True
            elif bytes([byte]) == LDS01_STOP:
                self.streaming = False


class Lds02Emulator(_PtyEmulator):
    """An LDS-02 (LD08): 2300 samples/s in packets of 12 at ``speed_dps``, transmit only.

    With ``offset_geometry`` the raw distances and angles are what the LD08 optics would report
    (inverting the vendor's correction), so a driver that corrects recovers the source.
    """

    def __init__(
        self,
        ranges: RangeSource | None = None,
        *,
        speed_dps: float = 2152.0,
        confidence: int = 200,
        offset_geometry: bool = True,
        max_range_m: float = 8.0,
        link: str | os.PathLike[str] | None = None,
        now: Callable[[], float] | None = None,
    ) -> None:
        super().__init__(link=link, now=now)
        if not 0.0 < speed_dps < 65536:
            raise ValueError(f"speed_dps must be in (0, 65536), got {speed_dps}")
        self.ranges = ranges if ranges is not None else constant_ranges(2.0)
        self.speed_dps = speed_dps
        self.confidence = confidence
        self.offset_geometry = offset_geometry
        self.max_range_m = max_range_m

    @property
    def packet_rate_hz(self) -> float:
        return LDS02_SAMPLE_HZ / LDS02_POINTS

    # the LD08 shift spans about -0.45° (160 mm) to 6.8° (far); candidates cover it at 0.1°
    _SHIFT_CANDIDATES_DEG = np.arange(-0.6, 7.0, 0.1)

    def _ld08_observe(self, ccw_deg: FloatArray) -> FloatArray:
        """Raw distances (mm) the LD08 reports at these uncorrected angles.

        The point the beam hits at true angle θ and range R(θ) is reported at the uncorrected
        angle θ − shift(R(θ)); for each reported angle we look for the θ where that holds
        (a sign change of θ − shift − ccw between candidates), taking the nearest surface
        when several qualify and "no return" when none does.
        """
        theta = ccw_deg[:, None] + self._SHIFT_CANDIDATES_DEG[None, :]
        r_mm = _to_mm(
            self.ranges(np.deg2rad(np.mod(theta, 360.0)).ravel()), self.max_range_m
        ).reshape(theta.shape)
        d_mm = ld08_raw_distance_mm(r_mm)
        ok = d_mm > 0
        shift = np.where(ok, ld08_correct(np.where(ok, d_mm, 1.0))[1], np.nan)
        f = theta - shift - ccw_deg[:, None]
        f0, f1 = f[:, :-1], f[:, 1:]
        r0, r1 = r_mm[:, :-1], r_mm[:, 1:]
        with np.errstate(invalid="ignore", divide="ignore"):
            cross = (f0 <= 0.0) & (f1 > 0.0)
            w = np.clip(f0 / (f0 - f1), 0.0, 1.0)
            # across an edge take the sample nearer the crossing, not a blend of two surfaces
            blend = np.where(np.abs(r1 - r0) > 50.0, np.where(w < 0.5, r0, r1), r0 + w * (r1 - r0))
        hit = np.where(cross, blend, np.inf)
        nearest = hit.min(axis=1)
        return np.where(np.isfinite(nearest), ld08_raw_distance_mm(nearest), 0.0)

    def _packet(self, seq: int) -> bytes:
        step_deg = self.speed_dps / LDS02_SAMPLE_HZ
        first = seq * LDS02_POINTS
        raw_deg = np.mod((first + np.arange(LDS02_POINTS)) * step_deg, 360.0)
        start_cdeg = round(raw_deg[0] * 100) % 36000
        end_cdeg = round(raw_deg[-1] * 100) % 36000
        # the driver interpolates start..end, so sample the scene where it will place the points
        span = ((end_cdeg - start_cdeg) % 36000) / 100.0
        raw_deg = np.mod(start_cdeg / 100.0 + span / 11.0 * np.arange(LDS02_POINTS), 360.0)
        ccw_deg = np.mod(360.0 - raw_deg, 360.0)
        if self.offset_geometry:
            mm = np.rint(self._ld08_observe(ccw_deg))
        else:
            mm = _to_mm(self.ranges(np.deg2rad(ccw_deg)), self.max_range_m)
        t_ms = round(first / LDS02_SAMPLE_HZ * 1000.0) % LDS02_TIMESTAMP_WRAP_MS
        return encode_lds02_packet(
            round(self.speed_dps),
            start_cdeg,
            end_cdeg,
            mm.astype(int).tolist(),
            [self.confidence] * LDS02_POINTS,
            t_ms,
        )
