"""A byte-level Pozyx Creator on a real pseudo-terminal.

``PozyxEmulator`` answers the ASCII serial protocol (hardware.md §1.2, §1.6, §1.7) on the master
side of an ``os.openpty`` pair, so ``teamd.io.pozyx.Pozyx`` (or pypozyx) runs unchanged against
``emu.port``. Ranges come from a pluggable ``range_to(peer_id) -> float | None`` (None: no line
of sight, the radio reports a ranging error); remote-to-remote ranging uses
``range_between(a, b)``. Ranging completes at ``ranging_hz`` (paper: 20 Hz).

``PtyEndpoint`` is the pty plumbing shared with the other emulators: ``port`` names the current
slave (``pty:/dev/pts/N``), ``stable_port`` a symlink that follows it across ``unplug()`` /
``replug()`` (a udev-style name: the kernel may hand out another N after a replug).

Behaviour the sources leave open, chosen here: a malformed command gets no reply (the host
times out); an unreachable remote gives no FUNC flag; ``replug()`` is a power cycle and restores
the registers given at construction.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import os
import shutil
import struct
import tempfile
import tty
from collections.abc import Callable
from types import TracebackType
from typing import Self

from teamd.io.base import DeviceCounters, UwbSettings
from teamd.io.pozyx import (
    DEFAULT_UWB,
    FN_DO_RANGING,
    FN_GET_RANGE_INFO,
    FN_RX_DATA,
    FN_TX_DATA,
    FN_TX_SEND,
    INT_ERR,
    INT_FUNC,
    INT_RX_DATA,
    MAX_TX_BUFFER,
    REG_ERRORCODE,
    REG_INT_STATUS,
    REG_NETWORK_ID,
    REG_RX_NETWORK_ID,
    REG_UWB_CHANNEL,
    REG_UWB_GAIN,
    STATUS_SUCCESS,
    TX_REMOTE_FUNCTION,
    TX_REMOTE_READ,
    WHO_AM_I,
    PozyxCommand,
    PozyxCommandParser,
    RangeInfo,
    encode_range_info,
    encode_uwb_settings,
)

log = logging.getLogger(__name__)

__all__ = ["PairRangeSource", "PozyxEmulator", "PtyEndpoint", "RangeSource"]

RangeSource = Callable[[int], float | None]
PairRangeSource = Callable[[int, int], float | None]

TX_REMOTE_WRITE = 0x04
ERR_FUNC_PARAM = 0x0D
ERR_RTIMEOUT1 = 0x12
WRITABLE = range(0x10, 0x30)  # configuration registers (§1.4)
DEFAULT_GAIN2 = 23  # stand-in for the per-channel default gain a channel change restores


class PtyEndpoint:
    """The master side of a pty, with hot-unplug. Bytes written by the port's user go to
    ``on_bytes``; ``write`` sends bytes to it. Open with ``await open()``, end with ``close()``.
    """

    def __init__(self, name: str, on_bytes: Callable[[bytes], None]) -> None:
        self.name = name
        self._on_bytes = on_bytes
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_path = ""
        self._dir: str | None = None
        self._out = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.bytes_dropped = 0  # written while unplugged
        self._changed = asyncio.Event()

    @property
    def port(self) -> str:
        return f"pty:{self._slave_path}"

    @property
    def stable_port(self) -> str:
        assert self._dir is not None, "endpoint not open"
        return f"pty:{os.path.join(self._dir, self.name)}"

    @property
    def plugged(self) -> bool:
        return self._master is not None

    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._dir = tempfile.mkdtemp(prefix="teamd-emu-")
        self._plug()

    def close(self) -> None:
        if self.plugged:
            self.unplug()
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def _plug(self) -> None:
        assert self._loop is not None
        assert self._dir is not None
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no CR/LF translation before the driver configures it
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_path = os.ttyname(slave)
        link = os.path.join(self._dir, self.name)
        tmp = link + ".new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self._slave_path, tmp)
        os.replace(tmp, link)
        self._loop.add_reader(master, self._readable)
        log.debug("%s plugged in at %s", self.name, self._slave_path)

    def unplug(self) -> None:
        """Close the pty as a USB unplug would: the port's user sees its port fail."""
        assert self._loop is not None
        if self._master is None:
            return
        self._loop.remove_reader(self._master)
        self._loop.remove_writer(self._master)
        os.close(self._master)
        if self._slave is not None:
            os.close(self._slave)
        self._master = self._slave = None
        self._out.clear()
        # Like udev removing the name: the freed /dev/pts/N may go to another process.
        if self._dir is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(os.path.join(self._dir, self.name))
        log.debug("%s unplugged", self.name)

    def replug(self) -> None:
        if self._master is None:
            self._plug()

    def notify(self) -> None:
        """Wake ``wait_until`` callers: the device state moved."""
        self._changed.set()
        self._changed = asyncio.Event()

    async def wait_until(self, predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
        """Wait until ``predicate()`` holds, re-checked whenever the device state moves."""
        async with asyncio.timeout(timeout_s):
            while not predicate():
                await self._changed.wait()

    def write(self, data: bytes) -> None:
        if self._master is None:
            self.bytes_dropped += len(data)
            return
        self._out += data
        self._flush()

    def _flush(self) -> None:
        assert self._loop is not None
        if self._master is None:
            return
        try:
            while self._out:
                n = os.write(self._master, self._out)
                del self._out[:n]
        except BlockingIOError:
            self._loop.add_writer(self._master, self._flush)
            return
        except OSError as exc:  # the other side vanished mid-write
            log.debug("%s: write failed: %s", self.name, exc)
            self._out.clear()
        self._loop.remove_writer(self._master)

    def _readable(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            log.debug("%s: read failed: %s", self.name, exc)
            return
        if data:
            self._on_bytes(data)


class PozyxEmulator:
    """A Pozyx Creator that serves the ASCII protocol on a pty.

    ``async with PozyxEmulator(network_id=0x6001, range_to=world.range) as emu:`` then
    ``Pozyx(emu.port)``. Set ``mute = True`` to make it stop answering (a hung radio), call
    ``inject(bytes)`` to put noise on the line, ``unplug()``/``replug()`` for hot-unplug.
    ``commands`` keeps the last 512 commands served (oldest dropped).
    """

    def __init__(
        self,
        *,
        network_id: int = 0x6001,
        range_to: RangeSource | None = None,
        range_between: PairRangeSource | None = None,
        ranging_hz: float = 20.0,
        airtime_s: float = 0.005,
        remote_delay_s: float = 0.005,
        uwb: UwbSettings = DEFAULT_UWB,
        rss_dbm: int = -79,
        firmware_version: int = 0x13,
        hardware_version: int = 0x03,
        name: str = "pozyx",
    ) -> None:
        if ranging_hz <= 0.0:
            raise ValueError(f"ranging_hz must be > 0, got {ranging_hz}")
        self.network_id = network_id
        self.range_to: RangeSource = range_to if range_to is not None else (lambda _peer: None)
        self.range_between = range_between
        self.period_s = 1.0 / ranging_hz
        self.airtime_s = airtime_s
        self.remote_delay_s = remote_delay_s
        self.uwb = uwb
        self.rss_dbm = rss_dbm
        self.mute = False
        self.counters = DeviceCounters()
        self.rangings = 0
        self.commands: collections.deque[PozyxCommand] = collections.deque(maxlen=512)
        self._versions = (firmware_version, hardware_version)
        self._parser = PozyxCommandParser(self.counters)
        self._pty = PtyEndpoint(name, self._on_bytes)
        self._handles: list[asyncio.TimerHandle] = []
        self._last_done_t = -1e9
        self.registers = bytearray(256)
        self.peers: dict[int, bytearray] = {}
        self._range_info: dict[tuple[int, int], RangeInfo] = {}
        self._tx = bytearray(MAX_TX_BUFFER)
        self._tx_len = 0
        self._rx = b""
        self._power_on()

    # -- lifetime -------------------------------------------------------------------------------

    @property
    def port(self) -> str:
        return self._pty.port

    @property
    def stable_port(self) -> str:
        return self._pty.stable_port

    async def __aenter__(self) -> Self:
        await self._pty.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._cancel_pending()
        self._pty.close()

    def unplug(self) -> None:
        self._cancel_pending()
        self._pty.unplug()

    def replug(self) -> None:
        self._power_on()
        self._pty.replug()

    def inject(self, data: bytes) -> None:
        """Send raw bytes to the host (noise, truncated replies)."""
        self._pty.write(data)

    async def wait_until(self, predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
        """Wait until ``predicate()`` holds, re-checked after every command and ranging."""
        await self._pty.wait_until(predicate, timeout_s)

    def _cancel_pending(self) -> None:
        for handle in self._handles:
            handle.cancel()
        self._handles.clear()

    def _later(self, delay_s: float, callback: Callable[[], None]) -> None:
        loop = asyncio.get_running_loop()
        self._handles = [h for h in self._handles if not h.cancelled()]
        self._handles.append(loop.call_later(max(delay_s, 0.0), callback))

    def _power_on(self) -> None:
        self.registers = self._bank(self.network_id)
        self._range_info.clear()
        self._rx = b""
        self._tx_len = 0

    def _bank(self, network_id: int) -> bytearray:
        bank = bytearray(256)
        bank[0:4] = bytes((WHO_AM_I, *self._versions, 0x3F))
        bank[REG_NETWORK_ID : REG_NETWORK_ID + 2] = struct.pack("<H", network_id)
        bank[REG_UWB_CHANNEL : REG_UWB_CHANNEL + 4] = encode_uwb_settings(self.uwb)
        return bank

    def _now_ms(self) -> int:
        return int(asyncio.get_running_loop().time() * 1000.0) & 0xFFFFFFFF

    # -- protocol -------------------------------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        for command in self._parser.feed(data):
            if self.mute:
                continue
            self.commands.append(command)
            if command.kind == "R":
                self._read(command)
            elif command.kind == "W":
                self._write(command.address, command.data)
            else:
                self._function(command)
        self._pty.notify()

    def _reply(self, payload: bytes) -> None:
        self._pty.write(b"D," + payload.hex().encode() + b"\r\n")

    def _read(self, command: PozyxCommand) -> None:
        end = command.address + command.count
        if command.count < 1 or end > len(self.registers):
            return
        self._reply(bytes(self.registers[command.address : end]))
        if command.address <= REG_INT_STATUS < end:
            self.registers[REG_INT_STATUS] = 0  # read-to-clear

    def _write(self, address: int, data: bytes) -> None:
        for i, value in enumerate(data):
            reg = address + i
            if reg not in WRITABLE:
                continue
            if reg == REG_UWB_CHANNEL:
                self.registers[REG_UWB_GAIN] = DEFAULT_GAIN2
            self.registers[reg] = value
        (self.network_id,) = struct.unpack_from("<H", self.registers, REG_NETWORK_ID)

    def _raise_flag(self, flag: int, error_code: int = 0) -> None:
        self.registers[REG_INT_STATUS] |= flag
        if error_code:
            self.registers[REG_ERRORCODE] = error_code
        self._pty.notify()

    def _function(self, command: PozyxCommand) -> None:
        if command.count < 1:
            return
        status, data = self._run_function(command.address, command.data)
        reply = (bytes((status,)) + data).ljust(command.count, b"\x00")[: command.count]
        self._reply(reply)

    def _run_function(self, function: int, params: bytes) -> tuple[int, bytes]:
        if function == FN_DO_RANGING and len(params) == 2:
            (peer,) = struct.unpack("<H", params)
            if peer == self.network_id:
                self.registers[REG_ERRORCODE] = ERR_FUNC_PARAM
                return 0, b""
            self._start_ranging(peer)
            return STATUS_SUCCESS, b""
        if function == FN_GET_RANGE_INFO and len(params) == 2:
            (peer,) = struct.unpack("<H", params)
            info = self._range_info.get((self.network_id, peer))
            return (STATUS_SUCCESS, encode_range_info(info)) if info else (0, b"")
        if function == FN_TX_DATA and params:
            offset, payload = params[0], params[1:]
            if offset + len(payload) > MAX_TX_BUFFER:
                return 0, b""
            self._tx[offset : offset + len(payload)] = payload
            self._tx_len = offset + len(payload)
            return STATUS_SUCCESS, b""
        if function == FN_TX_SEND and len(params) == 3:
            dest, operation = struct.unpack("<HB", params)
            message = bytes(self._tx[: self._tx_len])
            self._later(self.remote_delay_s, lambda: self._remote(dest, operation, message))
            return STATUS_SUCCESS, b""
        if function == FN_RX_DATA and len(params) == 2:
            offset, length = params
            return STATUS_SUCCESS, self._rx[offset : offset + length]
        self.registers[REG_ERRORCODE] = ERR_FUNC_PARAM
        return 0, b""

    def _measure(self, a: int, b: int) -> RangeInfo | None:
        if a == self.network_id:
            range_m = self.range_to(b)
        elif self.range_between is not None:
            range_m = self.range_between(a, b)
        else:
            range_m = None
        if range_m is None or not range_m >= 0.0 or range_m > 1e6:
            return None
        return RangeInfo(self._now_ms(), round(range_m * 1000.0), self.rss_dbm)

    def _start_ranging(self, peer: int) -> None:
        now = asyncio.get_running_loop().time()
        done_t = max(now + self.airtime_s, self._last_done_t + self.period_s)
        self._last_done_t = done_t

        def finish() -> None:
            self.rangings += 1
            info = self._measure(self.network_id, peer)
            if info is None:
                self._raise_flag(INT_ERR, ERR_RTIMEOUT1)
            else:
                self._range_info[(self.network_id, peer)] = info
                self._raise_flag(INT_FUNC)

        self._later(done_t - now, finish)

    def _remote(self, dest: int, operation: int, message: bytes) -> None:
        """Carry out a UWB message to ``dest`` and deliver its answer to the RX buffer."""
        if self.range_to(dest) is None:
            return  # out of reach: no answer, no flag
        bank = self.peers.setdefault(dest, self._bank(dest))
        if operation == TX_REMOTE_READ and len(message) == 2:
            addr, length = message
            answer = bytes(bank[addr : addr + length])
        elif operation == TX_REMOTE_WRITE and message:
            bank[message[0] : message[0] + len(message) - 1] = message[1:]
            answer = b""
        elif operation == TX_REMOTE_FUNCTION and message:
            answer = self._remote_function(dest, message[0], message[1:])
        else:
            return
        self._rx = answer
        self.registers[REG_RX_NETWORK_ID : REG_RX_NETWORK_ID + 3] = struct.pack(
            "<HB", dest, len(answer)
        )
        self._raise_flag(INT_FUNC)

    def _remote_function(self, dest: int, function: int, params: bytes) -> bytes:
        if function == FN_DO_RANGING and len(params) == 2:
            (to,) = struct.unpack("<H", params)

            def finish() -> None:
                self.rangings += 1
                info = self._measure(dest, to)
                if info is not None:
                    self._range_info[(dest, to)] = info
                    self._raise_flag(INT_RX_DATA)  # the remote sends its result home

            self._later(self.period_s, finish)
            return bytes((STATUS_SUCCESS,))
        if function == FN_GET_RANGE_INFO and len(params) == 2:
            (to,) = struct.unpack("<H", params)
            info = self._range_info.get((dest, to))
            if info is None:
                return bytes(11)
            return bytes((STATUS_SUCCESS,)) + encode_range_info(info)
        return b"\x00"
