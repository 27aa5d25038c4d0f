"""Pozyx Creator UWB radio over its USB-serial ASCII protocol (hardware.md §1).

Layers, bottom up:

- encoders ``encode_read`` / ``encode_write`` / ``encode_function`` for the ``R,``/``W,``/``F,``
  command lines, byte for byte as pypozyx writes them (§1.2);
- ``PozyxReplyParser``: sans-IO ``feed(bytes) -> list[PozyxReply]`` for the ``D,<hex>`` reply
  lines (no awaits, no clock), and ``PozyxCommandParser``, its mirror on the device side, used
  by the emulator and to check pypozyx's command strings;
- ``SerialLink``: one serial port that pumps bytes into a parser and reconnects with capped,
  jittered backoff after a hot-unplug (shared with ``teamd.io.opencr``);
- ``Pozyx``: the ``RangingRadio`` driver. ``await radio.range(peer_id, samples=10)`` is the
  paper's UWBRange (Algorithm 1 line 6): ``samples`` two-way ranges at the rate the radio allows,
  averaged by ``RangingRadio.range``; a peer that does not answer is "no reading" (None).

Registers are little-endian (Pozyx datasheet register overview). INT_STATUS (0x05) is read to
clear it, as pypozyx's ``clearInterruptStatus`` does [inferred, §1.3].
"""

from __future__ import annotations

import asyncio
import collections
import logging
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from teamd.errors import ConfigError, DeviceDisconnected, DeviceError, DeviceTimeout
from teamd.io.base import DeviceCounters, RangeReading, RangingRadio, UwbSettings
from teamd.io.serial_port import LinkSettings, SerialLink, close_port, open_port

log = logging.getLogger(__name__)

__all__ = [
    "ALL_UWB_CHANNELS",
    "DEFAULT_UWB",
    "ERROR_MESSAGES",
    "POZYX_USB_VID",
    "UWB_PLEN_CODES",
    "LinkSettings",
    "Pozyx",
    "PozyxCommand",
    "PozyxCommandParser",
    "PozyxReply",
    "PozyxReplyParser",
    "PozyxSettings",
    "RangeInfo",
    "SerialLink",
    "UwbConfig",
    "decode_range_info",
    "decode_uwb_settings",
    "describe_error",
    "encode_function",
    "encode_range_info",
    "encode_read",
    "encode_uwb_settings",
    "encode_write",
    "find_pozyx_port",
    "pozyx_port_candidates",
]

# Registers and functions (hardware.md §1.4).
REG_WHO_AM_I = 0x00
REG_FIRMWARE_VER = 0x01
REG_HARDWARE_VER = 0x02
REG_ERRORCODE = 0x04
REG_INT_STATUS = 0x05
REG_NETWORK_ID = 0x1A
REG_UWB_CHANNEL = 0x1C
REG_UWB_GAIN = 0x1F
REG_RX_NETWORK_ID = 0x82
FN_TX_DATA = 0xB2
FN_TX_SEND = 0xB3
FN_RX_DATA = 0xB4
FN_DO_RANGING = 0xB5
FN_GET_RANGE_INFO = 0xC7

WHO_AM_I = 0x43
INT_ERR = 0x01
INT_RX_DATA = 0x08
INT_FUNC = 0x10
STATUS_SUCCESS = 0x01
TX_REMOTE_READ = 0x02
TX_REMOTE_FUNCTION = 0x08

MAX_SERIAL_SIZE = 28  # bytes per R/W line, as pypozyx chunks them (§1.2)
MAX_TX_BUFFER = 100  # bytes in the UWB message buffer (pypozyx MAX_BUF_SIZE)
POZYX_USB_VID = 0x0483  # STMicroelectronics (§1.1)

ALL_UWB_CHANNELS = (1, 2, 3, 4, 5, 7)
UWB_PLEN_CODES = (0x04, 0x14, 0x24, 0x34, 0x08, 0x18, 0x28, 0x0C)

RANGE_INFO = struct.Struct("<IIh")  # DeviceRange: timestamp ms, distance mm, RSS dBm (§1.5)

# ERRORCODE register 0x04 (hardware.md §1.8); the wording is ours.
ERROR_MESSAGES: dict[int, str] = {
    0x00: "no error",
    0x01: "I2C write failed",
    0x02: "I2C command queue full",
    0x03: "anchor could not be added",
    0x04: "communication queue full",
    0x05: "I2C read failed",
    0x06: "UWB configuration could not be applied",
    0x07: "operation queue full",
    0x08: "bus fault at start-up",
    0x09: "flash is invalid",
    0x0A: "not enough anchors",
    0x0B: "discovery failed",
    0x0C: "calibration failed",
    0x0D: "invalid function parameters",
    0x0E: "anchor not found",
    0x0F: "flash access failed",
    0x10: "out of memory",
    0x11: "ranging failed",
    0x12: "ranging timed out waiting for the first reply (RTIMEOUT1)",
    0x13: "ranging timed out waiting for the final reply (RTIMEOUT2)",
    0x14: "UWB transmission too late",
    0x15: "UWB radio busy",
    0x16: "positioning algorithm failed",
    0x17: "no acknowledgement from the remote device",
    0xA0: "TDMA error",
    0xE0: "sniffer buffer overflow",
    0xF0: "no PPS signal",
    0xF1: "new task could not be started",
    0xFE: "unrecognised device",
    0xFF: "general error",
}


def describe_error(code: int) -> str:
    """``"0x12 (ranging timed out ...)"`` for an ERRORCODE value."""
    return f"0x{code:02x} ({ERROR_MESSAGES.get(code, 'unknown error code')})"


# ---------------------------------------------------------------------------------------------
# Command encoders (host -> device), byte for byte as pypozyx (§1.2)


def _check_address(address: int) -> None:
    if not 0 <= address <= 0xFF:
        raise ValueError(f"Pozyx register address must be 0..0xff, got {address}")


def encode_read(address: int, n_bytes: int) -> bytes:
    """``R,<addr hex>,<n decimal>\\r``: read ``n_bytes`` registers from ``address``."""
    _check_address(address)
    if not 1 <= n_bytes <= MAX_SERIAL_SIZE:
        raise ValueError(f"read size must be 1..{MAX_SERIAL_SIZE} bytes, got {n_bytes}")
    return b"R,%02x,%d\r" % (address, n_bytes)


def encode_write(address: int, data: bytes) -> bytes:
    """``W,<addr hex>,<data hex>\\r``; the device sends no reply [inferred, §1.2]."""
    _check_address(address)
    if not 1 <= len(data) <= MAX_SERIAL_SIZE:
        raise ValueError(f"write size must be 1..{MAX_SERIAL_SIZE} bytes, got {len(data)}")
    return b"W,%02x,%s\r" % (address, data.hex().encode())


def encode_function(function: int, params: bytes, n_return: int) -> bytes:
    """``F,<func hex>,<params hex>,<n_return + 1>\\r``: the count includes the status byte."""
    _check_address(function)
    if not 0 <= n_return < MAX_SERIAL_SIZE:
        raise ValueError(f"function return size must be 0..{MAX_SERIAL_SIZE - 1}, got {n_return}")
    if len(params) > MAX_SERIAL_SIZE:
        raise ValueError(f"function params must be <= {MAX_SERIAL_SIZE} bytes, got {len(params)}")
    return b"F,%02x,%s,%d\r" % (function, params.hex().encode(), n_return + 1)


# ---------------------------------------------------------------------------------------------
# Reply parser (device -> host)


@dataclass(frozen=True, slots=True)
class PozyxReply:
    """One ``D,<hex>`` line: the bytes it carries (a function's first byte is its status)."""

    payload: bytes


_HEX_DIGITS = frozenset(b"0123456789abcdefABCDEF")


def _hex_bytes(text: bytes) -> bytes | None:
    if not text or len(text) % 2 or not _HEX_DIGITS.issuperset(text):
        return None
    return bytes.fromhex(text.decode("ascii"))


class PozyxReplyParser:
    """Sans-IO parser of reply lines: ``feed(bytes) -> list[PozyxReply]``.

    A line ends with ``\\n`` (the device sends CR LF; pypozyx drops two characters). Garbage is
    skipped by parsing from the *last* ``D,`` in a line, so a valid reply after noise with no
    line break still parses. Lines that hold no valid reply count as bad frames; skipped bytes
    and overlong lines count as resyncs. Never raises.
    """

    MAX_LINE = 2 + 2 * MAX_SERIAL_SIZE + 8

    def __init__(self, counters: DeviceCounters | None = None) -> None:
        self.counters = counters if counters is not None else DeviceCounters()
        self._buf = bytearray()

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[PozyxReply]:
        out: list[PozyxReply] = []
        self._buf += data
        while True:
            end = self._buf.find(b"\n")
            if end < 0:
                break
            line = bytes(self._buf[:end])
            del self._buf[: end + 1]
            reply = self._parse_line(line)
            if reply is not None:
                out.append(reply)
        if len(self._buf) > self.MAX_LINE:
            # No line end in sight: keep only a possible reply start, drop the rest.
            start = self._buf.rfind(b"D,")
            keep = (
                self._buf[start:] if start >= 0 and len(self._buf) - start <= self.MAX_LINE else b""
            )
            self._buf = bytearray(keep)
            self.counters.resyncs += 1
        return out

    def _parse_line(self, line: bytes) -> PozyxReply | None:
        line = line.rstrip(b"\r \t")
        if not line:
            return None  # a bare line break is not a frame
        start = line.rfind(b"D,")
        payload = _hex_bytes(line[start + 2 :]) if start >= 0 else None
        if payload is None:
            self.counters.bad_frames += 1
            return None
        if start > 0:
            self.counters.resyncs += 1
        self.counters.frames += 1
        return PozyxReply(payload)


# ---------------------------------------------------------------------------------------------
# Command parser (device side: the emulator, and checks of pypozyx's strings)


@dataclass(frozen=True, slots=True)
class PozyxCommand:
    """One command line. ``count`` is the read size (R) or reply size incl. status (F)."""

    kind: Literal["R", "W", "F"]
    address: int
    data: bytes = b""
    count: int = 0


def _parse_command(line: bytes) -> PozyxCommand | None:
    fields = line.split(b",")
    try:
        kind = fields[0].decode("ascii")
        if len(fields[1]) != 2:
            return None
        address = int(fields[1], 16)
        if kind == "R" and len(fields) == 3 and fields[2].isdigit():
            return PozyxCommand("R", address, b"", int(fields[2]))
        if kind == "W" and len(fields) == 3:
            data = _hex_bytes(fields[2])
            return None if data is None else PozyxCommand("W", address, data, 0)
        if kind == "F" and len(fields) == 4 and fields[3].isdigit():
            params = _hex_bytes(fields[2]) if fields[2] else b""
            return None if params is None else PozyxCommand("F", address, params, int(fields[3]))
    except (IndexError, ValueError, UnicodeDecodeError):
        return None
    return None


class PozyxCommandParser:
    """Sans-IO parser of ``R,``/``W,``/``F,`` lines ended by ``\\r`` (or ``\\n``). Never raises."""

    MAX_LINE = 4 + 2 * MAX_SERIAL_SIZE + 8

    def __init__(self, counters: DeviceCounters | None = None) -> None:
        self.counters = counters if counters is not None else DeviceCounters()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[PozyxCommand]:
        out: list[PozyxCommand] = []
        self._buf += data
        while True:
            ends = [i for i in (self._buf.find(b"\r"), self._buf.find(b"\n")) if i >= 0]
            if not ends:
                break
            end = min(ends)
            line = bytes(self._buf[:end])
            del self._buf[: end + 1]
            if line:
                command = self._parse_line(line)
                if command is not None:
                    out.append(command)
        if len(self._buf) > self.MAX_LINE:
            self._buf.clear()
            self.counters.resyncs += 1
        return out

    def _parse_line(self, line: bytes) -> PozyxCommand | None:
        # Try each position where a command could start, so noise before a command is skipped.
        for start in range(len(line) - 1):
            if line[start] in b"RWF" and line[start + 1] == ord(","):
                command = _parse_command(line[start:])
                if command is not None:
                    if start:
                        self.counters.resyncs += 1
                    self.counters.frames += 1
                    return command
        self.counters.bad_frames += 1
        return None


# ---------------------------------------------------------------------------------------------
# Register codecs


@dataclass(frozen=True, slots=True)
class RangeInfo:
    """DEVICE_GETRANGEINFO result (§1.5)."""

    timestamp_ms: int
    distance_mm: int
    rss_dbm: int


def decode_range_info(raw: bytes) -> RangeInfo:
    if len(raw) != RANGE_INFO.size:
        raise DeviceError(f"range info must be {RANGE_INFO.size} bytes, got {len(raw)}")
    timestamp_ms, distance_mm, rss_dbm = RANGE_INFO.unpack(raw)
    return RangeInfo(timestamp_ms, distance_mm, rss_dbm)


def encode_range_info(info: RangeInfo) -> bytes:
    return RANGE_INFO.pack(info.timestamp_ms, info.distance_mm, info.rss_dbm)


def decode_uwb_settings(raw: bytes) -> UwbSettings:
    """Registers 0x1C..0x1F: channel, bitrate | prf << 6, plen, 2 x gain_dB (§1.9)."""
    if len(raw) != 4:
        raise DeviceError(f"UWB settings are 4 bytes, got {len(raw)}")
    channel, rates, plen, gain2 = raw
    settings = UwbSettings(channel, rates & 0x3F, rates >> 6, plen, gain2 / 2.0)
    if channel not in ALL_UWB_CHANNELS or plen not in UWB_PLEN_CODES or settings.bitrate > 2:
        raise DeviceError(f"Pozyx reports invalid UWB settings {raw.hex()}: {settings.describe()}")
    return settings


def encode_uwb_settings(settings: UwbSettings) -> bytes:
    """The 4 register bytes for ``settings``; invalid values raise ConfigError naming them."""
    problems = []
    if settings.channel not in ALL_UWB_CHANNELS:
        problems.append(f"channel {settings.channel} not in {ALL_UWB_CHANNELS}")
    if settings.bitrate not in (0, 1, 2):
        problems.append(f"bitrate code {settings.bitrate} not in (0, 1, 2)")
    if settings.prf not in (1, 2):
        problems.append(f"prf code {settings.prf} not in (1, 2)")
    if settings.plen not in UWB_PLEN_CODES:
        problems.append(f"plen 0x{settings.plen:02x} is not a preamble-length code")
    if not 0.0 <= settings.gain_db <= 33.5:
        problems.append(f"gain {settings.gain_db} dB outside 0..33.5")
    if problems:
        raise ConfigError("invalid UWB settings: " + "; ".join(problems))
    gain2 = int(2.0 * settings.gain_db + 0.5)  # 0.5 dB steps, rounded as pypozyx setUWBGain
    return bytes((settings.channel, settings.bitrate | settings.prf << 6, settings.plen, gain2))


# ---------------------------------------------------------------------------------------------
# Settings


class UwbConfig(BaseModel):
    """The team's UWB settings; every radio of a team must match (POZYX-ARD Pozyx.h)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    channel: Literal[1, 2, 3, 4, 5, 7] = 5
    bitrate: Literal[0, 1, 2] = 0  # 110 kbit/s, 850 kbit/s, 6.81 Mbit/s
    prf: Literal[1, 2] = 2  # 16 MHz, 64 MHz
    plen: Literal[0x04, 0x14, 0x24, 0x34, 0x08, 0x18, 0x28, 0x0C] = 0x08  # 1024 symbols
    gain_db: float = Field(default=11.5, ge=0.0, le=33.5)

    def to_settings(self) -> UwbSettings:
        return UwbSettings(self.channel, self.bitrate, self.prf, self.plen, self.gain_db)


DEFAULT_UWB = UwbConfig().to_settings()  # the defaults in hardware.md §1.9


class PozyxSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    baudrate: int = 115200  # pypozyx default; USB CDC may ignore it
    reply_timeout_s: float = Field(default=0.1, gt=0.0)  # pypozyx serial timeout
    ranging_timeout_s: float = Field(default=0.1, gt=0.0)  # DELAY_INTERRUPT
    remote_timeout_s: float = Field(default=1.0, gt=0.0)  # remoteRegFunction's FUNC wait
    poll_interval_s: float = Field(default=0.002, ge=0.0)
    max_consecutive_failures: int = Field(default=3, ge=1)  # then the peer counts as gone
    max_rate_hz: float | None = Field(default=None, gt=0.0)  # None: as fast as the radio
    open_attempts: int = Field(default=5, ge=1)  # WHO_AM_I tries at open (pypozyx waits 0.25 s)
    uwb: UwbConfig | None = None  # the team's settings, checked or written at every connect
    uwb_policy: Literal["check", "write"] = "check"
    link: LinkSettings = LinkSettings()


# ---------------------------------------------------------------------------------------------
# Port discovery


class _PortInfo(Protocol):
    device: str
    vid: int | None
    manufacturer: str | None
    product: str | None


def pozyx_port_candidates(ports: Iterable[_PortInfo]) -> list[str]:
    """Device paths that may be a Pozyx: labelled ones first, then other STM32 VCP ports.

    The OpenCR is an STM32 virtual COM port too (VID 0483), so an unlabelled 0483 port is
    only a candidate; ``find_pozyx_port`` probes WHO_AM_I to tell them apart.
    """
    labelled: list[str] = []
    others: list[str] = []
    for port in ports:
        text = f"{port.manufacturer or ''} {port.product or ''}"
        if "Pozyx" in text:
            labelled.append(port.device)
        elif port.vid == POZYX_USB_VID:
            others.append(port.device)
    return labelled + others


async def _probe_who_am_i(port: str, baudrate: int, timeout_s: float) -> bool:
    try:
        reader, writer = await open_port(port, baudrate)
    except DeviceError:
        return False
    parser = PozyxReplyParser()
    try:
        writer.write(encode_read(REG_WHO_AM_I, 1))
        async with asyncio.timeout(timeout_s):
            while True:
                chunk = await reader.read(256)
                if not chunk:
                    return False
                if any(r.payload == bytes((WHO_AM_I,)) for r in parser.feed(chunk)):
                    return True
    except (TimeoutError, OSError):
        return False
    finally:
        await close_port(writer)


async def find_pozyx_port(baudrate: int = 115200, timeout_s: float = 0.3) -> str:
    """The first serial port whose device answers WHO_AM_I with 0x43."""
    from serial.tools import list_ports

    candidates = pozyx_port_candidates(list_ports.comports())
    if len(candidates) == 1:
        return candidates[0]
    for port in candidates:
        if await _probe_who_am_i(port, baudrate, timeout_s):
            return port
    raise DeviceDisconnected(
        f"no Pozyx found: {len(candidates)} USB serial port(s) with vendor id "
        f"{POZYX_USB_VID:04x} ({', '.join(candidates) or 'none'}) answered WHO_AM_I"
    )


# ---------------------------------------------------------------------------------------------
# The driver


class Pozyx(RangingRadio):
    """A Pozyx Creator tag or anchor on a USB serial port.

    ``port`` is a device path, ``pty:/dev/pts/N`` or a pyserial URL; None finds the radio by
    its USB vendor id (0483) and WHO_AM_I. At every (re)connect the driver checks WHO_AM_I,
    reads the network id and, if ``settings.uwb`` is set, checks or writes the team's UWB
    settings (``uwb_policy``).
    """

    def __init__(
        self,
        port: str | None = None,
        settings: PozyxSettings | None = None,
        *,
        now: Callable[[], float] | None = None,
    ) -> None:
        super().__init__(now=now)
        self.config = settings if settings is not None else PozyxSettings()
        self._port = port
        self._parser = PozyxReplyParser(self.counters)
        self._pending: tuple[asyncio.Future[bytes], int] | None = None
        self._lock = asyncio.Lock()  # one operation at a time: INT_STATUS is read-to-clear
        self._own_id: int | None = None
        self._last_range_t: float | None = None
        self.firmware_version = 0
        self.hardware_version = 0
        self.error_codes: collections.Counter[int] = collections.Counter()
        self._link = SerialLink(
            name=f"Pozyx({port or 'auto'})",
            resolve_port=self._resolve_port,
            baudrate=self.config.baudrate,
            on_bytes=self._on_bytes,
            on_connect=self._handshake,
            on_disconnect=self._on_disconnect,
            counters=self.counters,
            settings=self.config.link,
        )

    # -- lifetime -------------------------------------------------------------------------------

    @property
    def own_id(self) -> int:
        if self._own_id is None:
            raise DeviceError("Pozyx network id is not known before the radio is opened")
        return self._own_id

    @property
    def port(self) -> str | None:
        return self._link.port

    @property
    def connected(self) -> bool:
        return self._link.is_up

    async def wait_connected(self, timeout_s: float | None = None) -> None:
        async with asyncio.timeout(timeout_s):
            await self._link.wait_up()

    async def wait_disconnected(self, timeout_s: float | None = None) -> None:
        async with asyncio.timeout(timeout_s):
            await self._link.wait_down()

    async def _open(self) -> None:
        await self._link.start()

    async def _close(self) -> None:
        await self._link.aclose()

    async def _resolve_port(self) -> str:
        if self._port is not None:
            return self._port
        return await find_pozyx_port(self.config.baudrate)

    async def _handshake(self) -> None:
        # Under the lock: an operation queued before an unplug must not interleave with it.
        async with self._lock:
            await self._handshake_locked()

    async def _handshake_locked(self) -> None:
        self._parser.reset()
        who = b""
        for attempt in range(self.config.open_attempts):
            try:
                who = await self._read(REG_WHO_AM_I, 3)
                break
            except DeviceTimeout:
                log.debug("Pozyx WHO_AM_I attempt %d timed out", attempt + 1)
        else:
            raise DeviceTimeout(f"no answer to WHO_AM_I on {self._link.port}")
        if who[0] != WHO_AM_I:
            raise DeviceError(
                f"{self._link.port}: WHO_AM_I is 0x{who[0]:02x}, not 0x43: not a Pozyx"
            )
        self.firmware_version, self.hardware_version = who[1], who[2]
        (self._own_id,) = struct.unpack("<H", await self._read(REG_NETWORK_ID, 2))
        log.info(
            "Pozyx 0x%04x on %s: firmware %d.%d, hardware 0x%02x",
            self._own_id, self._link.port, who[1] >> 4, who[1] & 0x0F, who[2],
        )  # fmt: skip
        if self.config.uwb is not None:
            wanted = self.config.uwb.to_settings()
            if self.config.uwb_policy == "write":
                await self._write_settings(wanted)
            else:
                self._compare_settings(await self._read_uwb(), wanted)

    # -- byte plumbing --------------------------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        for reply in self._parser.feed(data):
            pending = self._pending
            if pending is not None and not pending[0].done() and len(reply.payload) == pending[1]:
                pending[0].set_result(reply.payload)
            else:
                # A late reply to a request that already timed out, or noise shaped like one.
                self.counters.dropped += 1
                log.debug("Pozyx: dropped unexpected reply %s", reply.payload.hex())

    def _on_disconnect(self, reason: DeviceError) -> None:
        pending = self._pending
        if pending is not None and not pending[0].done():
            pending[0].set_exception(reason)

    async def _exchange(
        self, command: bytes, n_bytes: int, timeout_s: float | None = None
    ) -> bytes:
        """Send a command and return the payload of its ``n_bytes``-long reply."""
        timeout_s = timeout_s if timeout_s is not None else self.config.reply_timeout_s
        fut: asyncio.Future[bytes] = asyncio.get_running_loop().create_future()
        self._pending = (fut, n_bytes)
        try:
            await self._link.write(command)
            async with asyncio.timeout(timeout_s):
                return await fut
        except TimeoutError as exc:
            raise self._count_timeout(f"reply to {command.strip().decode()}", timeout_s) from exc
        finally:
            self._pending = None

    def _check_up(self) -> None:
        if not self._link.is_up:
            raise DeviceDisconnected(f"Pozyx on {self._link.port} is disconnected")

    async def _read(self, address: int, n_bytes: int) -> bytes:
        out = bytearray()
        for offset in range(0, n_bytes, MAX_SERIAL_SIZE):
            size = min(MAX_SERIAL_SIZE, n_bytes - offset)
            out += await self._exchange(encode_read(address + offset, size), size)
        return bytes(out)

    async def _write(self, address: int, data: bytes) -> None:
        for offset in range(0, len(data), MAX_SERIAL_SIZE):
            await self._link.write(
                encode_write(address + offset, data[offset : offset + MAX_SERIAL_SIZE])
            )

    async def _call(self, function: int, params: bytes, n_return: int) -> bytes:
        """Run a function; a failure status raises DeviceError with the decoded error code."""
        reply = await self._exchange(encode_function(function, params, n_return), n_return + 1)
        if reply[0] != STATUS_SUCCESS:
            raise DeviceError(
                f"Pozyx function 0x{function:02x} failed: {await self._error_message()}"
            )
        return reply[1:]

    async def _error_message(self) -> str:
        try:
            code = (await self._read(REG_ERRORCODE, 1))[0]
        except (DeviceTimeout, DeviceError) as exc:
            return f"error code unreadable ({exc})"
        self.error_codes[code] += 1
        return describe_error(code)

    async def _wait_flag(self, flag: int, timeout_s: float) -> int:
        """Poll INT_STATUS until ``flag`` or ERR is set; returns the status byte."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            status = (await self._read(REG_INT_STATUS, 1))[0]
            if status & (flag | INT_ERR):
                return status
            if loop.time() >= deadline:
                raise self._count_timeout(f"interrupt flag 0x{flag:02x}", timeout_s)
            await asyncio.sleep(self.config.poll_interval_s)

    # -- public register access -----------------------------------------------------------------

    async def read_register(self, address: int, n_bytes: int) -> bytes:
        """Read ``n_bytes`` registers from ``address`` (chunked as pypozyx does)."""
        async with self._lock:
            self._check_up()
            return await self._read(address, n_bytes)

    async def write_register(self, address: int, data: bytes) -> None:
        async with self._lock:
            self._check_up()
            await self._write(address, data)

    async def error_code(self) -> int:
        """The ERRORCODE register; ``describe_error`` turns it into words."""
        return (await self.read_register(REG_ERRORCODE, 1))[0]

    async def set_network_id(self, network_id: int) -> None:
        """Change this radio's network id (not saved to flash) and verify it."""
        if not 0 <= network_id <= 0xFFFF:
            raise ValueError(f"network id must be 0..0xffff, got {network_id}")
        async with self._lock:
            self._check_up()
            await self._write(REG_NETWORK_ID, struct.pack("<H", network_id))
            (read_back,) = struct.unpack("<H", await self._read(REG_NETWORK_ID, 2))
        if read_back != network_id:
            raise DeviceError(
                f"network id write failed: wrote 0x{network_id:04x}, read 0x{read_back:04x}"
            )
        self._own_id = network_id

    # -- UWB settings ---------------------------------------------------------------------------

    async def _read_uwb(self) -> UwbSettings:
        return decode_uwb_settings(await self._read(REG_UWB_CHANNEL, 4))

    async def _read_settings(self) -> UwbSettings:
        async with self._lock:
            self._check_up()
            return await self._read_uwb()

    async def _write_settings(self, wanted: UwbSettings) -> None:
        raw = encode_uwb_settings(wanted)
        # Channel, rates, plen first and the gain after: a channel change resets the gain.
        await self._write(REG_UWB_CHANNEL, raw[:3])
        await self._write(REG_UWB_GAIN, raw[3:])
        self._compare_settings(await self._read_uwb(), wanted, what="after writing")

    async def write_settings(self, wanted: UwbSettings) -> None:
        """Write UWB settings (not saved to flash) and verify them by reading back."""
        async with self._lock:
            self._check_up()
            await self._write_settings(wanted)

    async def check_settings(self, wanted: UwbSettings) -> UwbSettings:
        """Raise ConfigError naming both settings unless the radio's match ``wanted``."""
        actual = await self.settings()
        self._compare_settings(actual, wanted)
        return actual

    def _compare_settings(self, actual: UwbSettings, wanted: UwbSettings, what: str = "") -> None:
        if encode_uwb_settings(actual) != encode_uwb_settings(wanted):
            raise ConfigError(
                f"Pozyx 0x{self._own_id or 0:04x} on {self._link.port} has UWB settings "
                f"{actual.describe()} {what + ' ' if what else ''}but the team uses "
                f"{wanted.describe()}; all radios of a team must match"
            )

    # -- ranging ------------------------------------------------------------------------------

    async def _pace(self) -> None:
        if self.config.max_rate_hz is None:
            return
        now = asyncio.get_running_loop().time()
        if self._last_range_t is not None:
            wait_s = self._last_range_t + 1.0 / self.config.max_rate_hz - now
            if wait_s > 0.0:
                await asyncio.sleep(wait_s)
        self._last_range_t = asyncio.get_running_loop().time()

    async def _range_once(self, peer_id: int) -> tuple[float, float]:
        """One two-way range (hardware.md §1.6): clear, DO_RANGING, wait, GETRANGEINFO; the
        range in metres and ``now_s()`` when the exchange completed (before the readout)."""
        peer = struct.pack("<H", peer_id)
        await self._read(REG_INT_STATUS, 1)  # read-to-clear
        await self._call(FN_DO_RANGING, peer, 0)
        status = await self._wait_flag(INT_FUNC, self.config.ranging_timeout_s)
        done_s = self.now_s()
        if status & INT_ERR:
            raise DeviceError(f"ranging to 0x{peer_id:04x} failed: {await self._error_message()}")
        info = decode_range_info(await self._call(FN_GET_RANGE_INFO, peer, RANGE_INFO.size))
        return info.distance_mm / 1000.0, done_s

    async def range_once(self, peer_id: int) -> float:
        """One raw two-way range to ``peer_id`` in metres; raises DeviceError/DeviceTimeout."""
        async with self._lock:
            self._check_up()
            await self._pace()
            return (await self._range_once(peer_id))[0]

    async def _range_samples(self, peer_id: int, samples: int) -> list[tuple[float, float]]:
        if not 0 <= peer_id <= 0xFFFF:
            raise ValueError(f"peer id must be 0..0xffff, got {peer_id}")
        ranges_m: list[tuple[float, float]] = []
        failures = 0
        async with self._lock:
            self._check_up()
            for _ in range(samples):
                await self._pace()
                try:
                    ranges_m.append(await self._range_once(peer_id))
                    failures = 0
                except DeviceDisconnected:
                    break
                except (DeviceTimeout, DeviceError) as exc:
                    failures += 1
                    log.debug("range sample to 0x%04x failed: %s", peer_id, exc)
                    if failures >= self.config.max_consecutive_failures:
                        break  # the peer is out of reach; keep the TDMA window for the others
        return ranges_m

    # -- remote operations (hardware.md §1.7) ------------------------------------------------

    async def _remote(self, dest: int, operation: int, payload: bytes, n_reply: int) -> bytes:
        """Send ``payload`` as a remote read/function to ``dest`` and read its ``n_reply`` bytes."""
        await self._call(FN_TX_DATA, b"\x00" + payload, 0)
        await self._read(REG_INT_STATUS, 1)
        await self._call(FN_TX_SEND, struct.pack("<HB", dest, operation), 0)
        status = await self._wait_flag(INT_FUNC, self.config.remote_timeout_s)
        if status & INT_ERR:
            raise DeviceError(
                f"remote operation on 0x{dest:04x} failed: {await self._error_message()}"
            )
        sender, length = struct.unpack("<HB", await self._read(REG_RX_NETWORK_ID, 3))
        if sender != dest or length != n_reply:
            raise DeviceError(
                f"remote reply from 0x{sender:04x} with {length} bytes, expected 0x{dest:04x} "
                f"with {n_reply}"
            )
        return await self._call(FN_RX_DATA, bytes((0, n_reply)), n_reply)

    async def _remote_function(
        self, dest: int, function: int, params: bytes, n_return: int
    ) -> bytes:
        reply = await self._remote(
            dest, TX_REMOTE_FUNCTION, bytes((function,)) + params, n_return + 1
        )
        if reply[0] != STATUS_SUCCESS:
            raise DeviceError(f"remote function 0x{function:02x} on 0x{dest:04x} returned failure")
        return reply[1:]

    async def remote_settings(self, peer_id: int) -> UwbSettings:
        """A remote radio's UWB settings (reachable only if they match ours)."""
        async with self._lock:
            self._check_up()
            raw = await self._remote(peer_id, TX_REMOTE_READ, bytes((REG_UWB_CHANNEL, 4)), 4)
        return decode_uwb_settings(raw)

    async def _remote_range_once(self, from_id: int, to_id: int) -> tuple[float, float]:
        to = struct.pack("<H", to_id)
        await self._read(REG_INT_STATUS, 1)
        await self._remote_function(from_id, FN_DO_RANGING, to, 0)
        # The remote device sends its result back when done (POZYX-ARD doRemoteRanging).
        status = await self._wait_flag(INT_RX_DATA, self.config.ranging_timeout_s)
        done_s = self.now_s()
        if status & INT_ERR:
            reason = await self._error_message()
            raise DeviceError(f"remote ranging 0x{from_id:04x}->0x{to_id:04x} failed: {reason}")
        raw = await self._remote_function(from_id, FN_GET_RANGE_INFO, to, RANGE_INFO.size)
        return decode_range_info(raw).distance_mm / 1000.0, done_s

    async def remote_range(
        self, from_id: int, to_id: int, samples: int = 10, timeout_s: float | None = 10.0
    ) -> RangeReading | None:
        """Averaged range measured by remote radio ``from_id`` to ``to_id``, or None."""
        import numpy as np

        from teamd.localize import average_ranges  # pure numerics; io depends on core

        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        if from_id == to_id:
            raise ValueError(f"cannot range from 0x{from_id:04x} to itself")
        ranges_m: list[float] = []
        stamps_s: list[float] = []
        failures = 0
        try:
            async with asyncio.timeout(timeout_s), self._lock:
                self._check_up()
                while len(ranges_m) < samples and failures < self.config.max_consecutive_failures:
                    try:
                        r_m, done_s = await self._remote_range_once(from_id, to_id)
                        ranges_m.append(r_m)
                        stamps_s.append(done_s)
                        failures = 0
                    except DeviceDisconnected:
                        raise
                    except (DeviceTimeout, DeviceError) as exc:
                        failures += 1
                        log.debug("remote range 0x%04x->0x%04x failed: %s", from_id, to_id, exc)
        except TimeoutError:
            self.counters.timeouts += 1
        except DeviceError as exc:
            log.debug("remote range 0x%04x->0x%04x: %s", from_id, to_id, exc)
        if not ranges_m:
            return None
        mean_m, spread_m = average_ranges(np.asarray(ranges_m, dtype=np.float64))
        return RangeReading(to_id, float(mean_m), float(spread_m), len(ranges_m), self.now_s(),
                            sum(stamps_s) / len(stamps_s))  # fmt: skip
