"""Serial ports named by one string, opened as asyncio streams.

A port string is one of:
- a device path: ``/dev/ttyUSB0``, ``/dev/pozyx`` (a udev name), or a pty ``/dev/pts/7``;
- ``pty:/dev/pts/7``: the same, spelled explicitly (the emulators print this form);
- any pyserial URL: ``loop://``, ``socket://127.0.0.1:5000``, ``rfc2217://host:port``.

Fakes come in through the same door as real ports (bumble's transport naming).
"""

from __future__ import annotations

import asyncio
import logging
import random
from collections.abc import Awaitable, Callable

from pydantic import BaseModel, ConfigDict, Field

from teamd.errors import DeviceDisconnected, DeviceError
from teamd.io.base import DeviceCounters

log = logging.getLogger(__name__)

__all__ = [
    "LinkSettings",
    "PortStreams",
    "SerialLink",
    "close_port",
    "normalise_port",
    "open_port",
]

PortStreams = tuple[asyncio.StreamReader, asyncio.StreamWriter]


def normalise_port(port: str) -> str:
    """The pyserial URL or path for a teamd port string."""
    if not isinstance(port, str) or not port.strip():
        raise DeviceError(f"serial port must be a non-empty string, got {port!r}")
    port = port.strip()
    if port.startswith("pty:"):
        return port[len("pty:") :]
    return port


async def open_port(port: str, baudrate: int, *, limit: int = 1 << 16) -> PortStreams:
    """Open ``port`` at ``baudrate`` as a (reader, writer) pair.

    Raises DeviceDisconnected when the port does not exist (unplugged) and DeviceError for other
    failures, with the port named in the message.
    """
    import serial
    import serial_asyncio

    url = normalise_port(port)
    try:
        reader, writer = await serial_asyncio.open_serial_connection(
            url=url, baudrate=baudrate, limit=limit
        )
    except FileNotFoundError as exc:
        raise DeviceDisconnected(f"serial port {port} does not exist") from exc
    except serial.SerialException as exc:
        if "No such file" in str(exc) or "could not open port" in str(exc):
            raise DeviceDisconnected(f"serial port {port} cannot be opened: {exc}") from exc
        raise DeviceError(f"serial port {port}: {exc}") from exc
    except OSError as exc:
        raise DeviceError(f"serial port {port}: {exc}") from exc
    log.debug("opened %s at %d baud", port, baudrate)
    return reader, writer


async def close_port(writer: asyncio.StreamWriter) -> None:
    """Close a port's writer, tolerating a port that already went away."""
    try:
        writer.close()
        await asyncio.wait_for(writer.wait_closed(), timeout=1.0)
    except (OSError, TimeoutError, RuntimeError) as exc:  # unplugged or loop closing
        log.debug("closing port: %s", exc)


class LinkSettings(BaseModel):
    """Reconnect behaviour of a serial link."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backoff_initial_s: float = Field(default=0.05, gt=0.0)
    backoff_max_s: float = Field(default=2.0, gt=0.0)
    backoff_jitter: float = Field(default=0.25, ge=0.0, lt=1.0)  # +- fraction of each delay
    handshake_timeout_s: float = Field(default=2.0, gt=0.0)


# ---------------------------------------------------------------------------------------------
# The reconnecting serial link


class SerialLink:
    """One serial port: pumps received bytes to ``on_bytes`` and survives hot-unplug.

    ``start`` opens the port and runs ``on_connect`` (the driver's handshake, which may use
    ``write``; replies arrive through ``on_bytes`` meanwhile) and raises if either fails. After
    that, when the port fails, ``on_disconnect`` is called, the failure is counted, and the link
    reopens the port with capped exponential backoff and jitter, repeating the handshake, until
    it succeeds or ``aclose`` is called.
    """

    def __init__(
        self,
        *,
        name: str,
        resolve_port: Callable[[], Awaitable[str]],
        baudrate: int,
        on_bytes: Callable[[bytes], None],
        on_connect: Callable[[], Awaitable[None]],
        on_disconnect: Callable[[DeviceError], None],
        counters: DeviceCounters,
        settings: LinkSettings,
    ) -> None:
        self._name = name
        self._resolve_port = resolve_port
        self._baudrate = baudrate
        self._on_bytes = on_bytes
        self._on_connect = on_connect
        self._on_disconnect = on_disconnect
        self._counters = counters
        self._settings = settings
        self._writer: asyncio.StreamWriter | None = None
        self._pump_task: asyncio.Task[DeviceError] | None = None
        self._supervisor: asyncio.Task[None] | None = None
        self._up = asyncio.Event()
        self._down = asyncio.Event()
        self._rng = random.Random()
        self.port: str | None = None

    @property
    def is_up(self) -> bool:
        return self._up.is_set()

    async def wait_up(self) -> None:
        await self._up.wait()

    async def wait_down(self) -> None:
        await self._down.wait()

    async def start(self) -> None:
        await self._start_session()
        self._supervisor = asyncio.create_task(self._supervise(), name=f"{self._name}-link")

    async def aclose(self) -> None:
        if self._supervisor is not None:
            self._supervisor.cancel()
            await asyncio.gather(self._supervisor, return_exceptions=True)
            self._supervisor = None
        await self._end_session()

    async def write(self, data: bytes) -> None:
        """Write and drain; a failed port raises DeviceDisconnected."""
        writer = self._writer
        if writer is None or writer.is_closing():
            raise DeviceDisconnected(f"{self._name}: port {self.port} is not connected")
        try:
            writer.write(data)
            await writer.drain()
        except (OSError, RuntimeError) as exc:
            raise DeviceDisconnected(f"{self._name}: write to {self.port} failed: {exc}") from exc

    async def _start_session(self) -> None:
        self.port = await self._resolve_port()
        reader, self._writer = await open_port(self.port, self._baudrate)
        self._pump_task = asyncio.create_task(self._pump(reader), name=f"{self._name}-pump")
        try:
            async with asyncio.timeout(self._settings.handshake_timeout_s):
                await self._on_connect()
        except BaseException:
            await self._end_session()
            raise
        self._down.clear()
        self._up.set()

    async def _end_session(self) -> None:
        self._up.clear()
        self._down.set()
        if self._pump_task is not None:
            self._pump_task.cancel()
            await asyncio.gather(self._pump_task, return_exceptions=True)
            self._pump_task = None
        if self._writer is not None:
            await close_port(self._writer)
            self._writer = None

    async def _pump(self, reader: asyncio.StreamReader) -> DeviceError:
        """Move bytes from the port into the parser until the port fails."""
        import serial

        try:
            while True:
                chunk = await reader.read(4096)
                if not chunk:
                    return DeviceDisconnected(f"{self._name}: {self.port} closed (end of stream)")
                self._on_bytes(chunk)
        except (serial.SerialException, OSError) as exc:
            # A closed pty master reports "readiness to read but returned no data".
            return DeviceDisconnected(f"{self._name}: {self.port} went away: {exc}")

    async def _supervise(self) -> None:
        while True:
            assert self._pump_task is not None
            reason = await asyncio.shield(self._pump_task)
            self._counters.disconnects += 1
            log.warning("%s disconnected: %s; reconnecting", self._name, reason)
            await self._end_session()
            self._on_disconnect(reason)
            await self._reconnect()
            self._counters.reconnects += 1
            log.info("%s reconnected on %s", self._name, self.port)

    async def _reconnect(self) -> None:
        s = self._settings
        delay_s = s.backoff_initial_s
        while True:
            await asyncio.sleep(
                delay_s * self._rng.uniform(1.0 - s.backoff_jitter, 1.0 + s.backoff_jitter)
            )
            try:
                await self._start_session()
            except (DeviceError, TimeoutError) as exc:
                log.debug("%s: reconnect failed: %s", self._name, exc)
                delay_s = min(2.0 * delay_s, s.backoff_max_s)
            else:
                return
