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

from teamd.errors import DeviceDisconnected, DeviceError

log = logging.getLogger(__name__)

__all__ = ["PortStreams", "close_port", "normalise_port", "open_port"]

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
