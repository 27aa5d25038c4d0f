"""OpenCR 1.0 with the TurtleBot3 firmware, as a DYNAMIXEL Protocol 2.0 slave (hardware.md §3).

Layers, bottom up:

- ``crc16``, ``stuff``/``destuff`` and ``encode_packet`` (§3.2: header ``FF FF FD 00``, byte
  stuffing, CRC-16 polynomial 0x8005), byte for byte as ROBOTIS's dynamixel_sdk;
- ``DxlParser``: sans-IO ``feed(bytes) -> list[DxlPacket]`` for instruction and status packets
  (no awaits, no clock); garbage, truncated packets and bad CRCs are counted and skipped;
- ``decode_state``: the 172-byte control-table block at address 10 (§3.3) as ``OpenCRState``;
- ``WheelOdometry``: dead reckoning from wheel ticks with IMU yaw, as turtlebot3_node (§3.6);
- ``OpenCR``: the ``MotorBase`` driver. PING, READ and WRITE only (all the firmware has); a
  heartbeat task writes address 19 every 100 ms with priority over every other transaction, so
  callers can never starve it (the firmware stops the robot after 500 ms without one, §3.4); a
  poller reads the block at 20 Hz. Leaving the context, even on error, commands zero velocity
  and disables torque.

Defaults where sources disagree (§3.7): address 14..16 follow the firmware (debug_mode,
connect_ros2, connect_manip; ``addr14_layout="node"`` reads micros instead); the velocity limits
are the firmware's clamp for the Burger (0.2108 m/s, 2.635 rad/s), not the 0.22/2.84 of the spec
sheet, which the firmware would cut anyway.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from teamd.errors import DeviceDisconnected, DeviceError, DeviceTimeout
from teamd.io.base import Battery, DeviceCounters, MotorBase, Odometry
from teamd.io.serial_port import LinkSettings, SerialLink

log = logging.getLogger(__name__)

__all__ = [
    "BURGER_MAX_V_MPS",
    "BURGER_MAX_W_RADPS",
    "DxlPacket",
    "DxlParser",
    "OpenCR",
    "OpenCRSettings",
    "OpenCRState",
    "WheelOdometry",
    "crc16",
    "decode_state",
    "describe_dxl_error",
    "destuff",
    "encode_packet",
    "encode_ping",
    "encode_read",
    "encode_status",
    "encode_write",
    "quaternion_yaw",
    "stuff",
]

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_STATUS = 0x55
ERRBIT_ALERT = 0x80

OPENCR_ID = 200
MODEL_NUMBER = 0x5000

# Control table (hardware.md §3.3).
ADDR_DEVICE_STATUS = 18
ADDR_HEARTBEAT = 19
ADDR_TORQUE_ENABLE = 149
ADDR_CMD_VELOCITY = 150  # linear x, y, z, angular x, y, z: int32 each
BLOCK_ADDR = 10
BLOCK_LEN = 172  # 10..181, what turtlebot3_node polls

TICKS_PER_REV = 4096
BURGER_WHEEL_RADIUS_M = 0.033
BURGER_WHEEL_SEPARATION_M = 0.160
BURGER_MAX_V_MPS = BURGER_WHEEL_RADIUS_M * 2.0 * math.pi * 61.0 / 60.0  # firmware: 61 rpm
BURGER_MAX_W_RADPS = BURGER_MAX_V_MPS / 0.080  # firmware: over the turning radius

DXL_ERRORS = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}


def describe_dxl_error(error: int) -> str:
    """Words for a status packet's error byte (bit 7 alert, bits 6..0 the number)."""
    parts = []
    number = error & 0x7F
    if number:
        parts.append(DXL_ERRORS.get(number, f"error number {number}"))
    if error & ERRBIT_ALERT:
        parts.append("hardware alert")
    return ", ".join(parts) or "no error"


# ---------------------------------------------------------------------------------------------
# Framing: CRC-16 (poly 0x8005, init 0, no reflection), stuffing, packets


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/UMTS over ``data`` (§3.2); ``crc16(b"123456789") == 0xFEE8``."""
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) ^ table[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes, prefix: bytes = b"") -> bytes:
    """Insert ``FD`` after every ``FF FF FD`` in ``body`` (instruction through last param).

    As dynamixel_sdk ``addStuffing``, the look-back runs over the unstuffed bytes and may reach
    into ``prefix`` (the id and length fields before the instruction).
    """
    if b"\xff\xff\xfd" not in prefix[-2:] + body:
        return body
    src = prefix[-2:] + body
    out = bytearray()
    for i in range(len(prefix[-2:]), len(src)):
        out.append(src[i])
        if src[i] == 0xFD and i >= 2 and src[i - 1] == 0xFF and src[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def destuff(body: bytes) -> bytes:
    """Drop the ``FD`` that follows each ``FF FF FD`` (the inverse of ``stuff``)."""
    if b"\xff\xff\xfd\xfd" not in body:
        return body
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if out[-3:] == b"\xff\xff\xfd" and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1
        i += 1
    return bytes(out)


def encode_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """``FF FF FD 00 | ID | LEN | INST | PARAMS (stuffed) | CRC``; LEN counts stuffed bytes."""
    if not 0 <= dxl_id <= BROADCAST_ID or dxl_id == 0xFD:
        raise ValueError(f"DYNAMIXEL id must be 0..252 or 254, got {dxl_id}")
    raw_len = struct.pack("<H", len(params) + 3)
    body = stuff(bytes((instruction,)) + params, bytes((dxl_id,)) + raw_len)
    packet = HEADER + bytes((dxl_id,)) + struct.pack("<H", len(body) + 2) + body
    return packet + struct.pack("<H", crc16(packet))


def encode_ping(dxl_id: int) -> bytes:
    return encode_packet(dxl_id, INST_PING)


def encode_read(dxl_id: int, address: int, length: int) -> bytes:
    return encode_packet(dxl_id, INST_READ, struct.pack("<HH", address, length))


def encode_write(dxl_id: int, address: int, data: bytes) -> bytes:
    return encode_packet(dxl_id, INST_WRITE, struct.pack("<H", address) + data)


def encode_status(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    return encode_packet(dxl_id, INST_STATUS, bytes((error,)) + params)


@dataclass(frozen=True, slots=True)
class DxlPacket:
    """One packet, destuffed. ``error`` is set for status packets (instruction 0x55) only."""

    dxl_id: int
    instruction: int
    params: bytes
    error: int | None = None


class DxlParser:
    """Sans-IO Protocol 2.0 parser: ``feed(bytes) -> list[DxlPacket]``. Never raises.

    Bytes before a header are skipped (a resync); a packet whose CRC fails, whose length or id
    is impossible, or that has a later header inside it (which stuffing rules out in a real
    packet) is a bad frame, and the search restarts one byte after its header.
    """

    def __init__(self, counters: DeviceCounters | None = None, max_length: int = 1024) -> None:
        self.counters = counters if counters is not None else DeviceCounters()
        self.max_length = max_length
        self._buf = bytearray()

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[DxlPacket]:
        out: list[DxlPacket] = []
        buf = self._buf
        buf += data
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # Keep a possible partial header at the end.
                keep = next((k for k in (3, 2, 1) if buf.endswith(HEADER[:k])), 0)
                if len(buf) > keep:
                    self.counters.resyncs += 1
                    del buf[: len(buf) - keep]
                break
            if start > 0:
                self.counters.resyncs += 1
                del buf[:start]
            if len(buf) < 7:
                break
            dxl_id = buf[4]
            length = buf[5] | buf[6] << 8
            if length < 3 or length > self.max_length or dxl_id in (0xFD, 0xFF):
                self._bad(buf)
                continue
            total = 7 + length
            later = buf.find(HEADER, 1, min(len(buf), total - 2))
            if 0 < later <= total - 6:
                self._bad(buf)  # a header inside: this was the start of a torn packet
                continue
            if len(buf) < total:
                break
            if crc16(memoryview(buf)[: total - 2]) != buf[total - 2] | buf[total - 1] << 8:
                self._bad(buf)
                continue
            body = destuff(bytes(buf[7 : total - 2]))
            del buf[:total]
            if body[0] == INST_STATUS:
                if len(body) < 2:
                    self.counters.bad_frames += 1
                    continue
                out.append(DxlPacket(dxl_id, INST_STATUS, body[2:], body[1]))
            else:
                out.append(DxlPacket(dxl_id, body[0], body[1:]))
            self.counters.frames += 1
        return out

    def _bad(self, buf: bytearray) -> None:
        self.counters.bad_frames += 1
        del buf[:1]


# ---------------------------------------------------------------------------------------------
# Control-table block and odometry


@dataclass(frozen=True, slots=True)
class OpenCRState:
    """The control-table block at 10..181, decoded (hardware.md §3.3)."""

    millis: int
    micros: int | None  # the node's reading of 14..17
    connect_ros2: bool | None  # the firmware's: True while it sees our heartbeat
    device_status: int  # 0 running, -1 motors not connected
    heartbeat: int
    battery_v: float
    battery_percent: float
    gyro_radps: tuple[float, float, float]
    accel_mps2: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]
    present_velocity_raw: tuple[int, int]  # left, right in 0.229 rpm
    present_position_ticks: tuple[int, int]  # left, right
    motor_connected: bool
    torque_enabled: bool
    cmd_linear_x_cmps: int
    cmd_angular_z_cradps: int

    @property
    def imu_yaw_rad(self) -> float:
        return quaternion_yaw(*self.orientation_wxyz)


def quaternion_yaw(w: float, x: float, y: float, z: float) -> float:
    """Yaw of a unit quaternion, as turtlebot3_node: atan2(xy + wz, 0.5 - y^2 - z^2)."""
    return math.atan2(x * y + w * z, 0.5 - y * y - z * z)


def decode_state(
    raw: bytes, addr14_layout: Literal["firmware", "node"] = "firmware"
) -> OpenCRState:
    if len(raw) != BLOCK_LEN:
        raise DeviceError(f"control block must be {BLOCK_LEN} bytes, got {len(raw)}")

    def at(fmt: str, addr: int) -> tuple[float, ...]:
        return struct.unpack_from("<" + fmt, raw, addr - BLOCK_ADDR)

    millis = int(at("I", 10)[0])
    flags = raw[14 - BLOCK_ADDR : 17 - BLOCK_ADDR]
    node = addr14_layout == "node"
    return OpenCRState(
        millis=millis,
        micros=int(at("I", 14)[0]) if node else None,
        connect_ros2=None if node else bool(flags[1]),
        device_status=int(at("b", 18)[0]),
        heartbeat=raw[ADDR_HEARTBEAT - BLOCK_ADDR],
        battery_v=at("I", 42)[0] / 100.0,
        battery_percent=at("I", 46)[0] / 100.0,
        gyro_radps=(at("f", 60)[0], at("f", 64)[0], at("f", 68)[0]),
        accel_mps2=(at("f", 72)[0], at("f", 76)[0], at("f", 80)[0]),
        orientation_wxyz=(at("f", 96)[0], at("f", 100)[0], at("f", 104)[0], at("f", 108)[0]),
        present_velocity_raw=(int(at("i", 128)[0]), int(at("i", 132)[0])),
        present_position_ticks=(int(at("i", 136)[0]), int(at("i", 140)[0])),
        motor_connected=bool(raw[148 - BLOCK_ADDR]),
        torque_enabled=bool(raw[ADDR_TORQUE_ENABLE - BLOCK_ADDR]),
        cmd_linear_x_cmps=int(at("i", 150)[0]),
        cmd_angular_z_cradps=int(at("i", 170)[0]),
    )


def _wrap_angle(theta_rad: float) -> float:
    return math.atan2(math.sin(theta_rad), math.cos(theta_rad))


def _int32_delta(new: int, old: int) -> int:
    return (new - old + (1 << 31)) % (1 << 32) - (1 << 31)


class WheelOdometry:
    """Dead reckoning from wheel ticks, as turtlebot3_node ``odometry.cpp`` (hardware.md §3.6).

    Per update: Δφ = 2π Δticks / ticks_per_rev, Δs = r (Δφ_R + Δφ_L) / 2, and Δθ the change of
    IMU yaw (``use_imu_yaw``, the Burger default) or r (Δφ_R − Δφ_L) / separation; then
    x += Δs cos(θ + Δθ/2), y += Δs sin(θ + Δθ/2), θ += Δθ. Twist is Δs/Δt, Δθ/Δt with Δt from
    the firmware's millis. An invalid IMU quaternion falls back to the wheels for that step; a
    step implying more than ``max_wheel_speed_mps``, or millis running backwards (a reboot),
    re-baselines instead of integrating.
    """

    def __init__(
        self,
        wheel_radius_m: float = BURGER_WHEEL_RADIUS_M,
        wheel_separation_m: float = BURGER_WHEEL_SEPARATION_M,
        ticks_per_rev: int = TICKS_PER_REV,
        *,
        use_imu_yaw: bool = True,
        max_wheel_speed_mps: float = 2.0,
    ) -> None:
        if wheel_radius_m <= 0.0 or wheel_separation_m <= 0.0 or ticks_per_rev <= 0:
            raise ValueError("wheel radius, separation and ticks per revolution must be > 0")
        self.wheel_radius_m = wheel_radius_m
        self.wheel_separation_m = wheel_separation_m
        self.rad_per_tick = 2.0 * math.pi / ticks_per_rev
        self.use_imu_yaw = use_imu_yaw
        self.max_wheel_speed_mps = max_wheel_speed_mps
        self.pose = (0.0, 0.0, 0.0)  # (x_m, y_m, theta_rad) in the odometry frame
        self.twist = (0.0, 0.0)  # (v_mps, w_radps)
        self.rebaselines = 0
        self._last: tuple[int, int, int, float | None] | None = None

    def reset(self, pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.pose = pose
        self.twist = (0.0, 0.0)
        self._last = None

    def rebaseline(self) -> None:
        """Forget the last ticks (after a reconnect) so the next update does not jump."""
        self._last = None

    def update(
        self,
        left_ticks: int,
        right_ticks: int,
        imu_yaw_rad: float | None,
        millis: int,
        stamp_s: float,
    ) -> Odometry:
        if imu_yaw_rad is not None and not math.isfinite(imu_yaw_rad):
            imu_yaw_rad = None
        last = self._last
        self._last = (left_ticks, right_ticks, millis, imu_yaw_rad)
        if last is None:
            return self._odometry(stamp_s)
        dt_s = ((millis - last[2]) % (1 << 32)) / 1000.0
        if dt_s > 1000.0:  # millis went backwards: the board restarted
            self.rebaselines += 1
            return self._odometry(stamp_s)
        dphi_l = _int32_delta(left_ticks, last[0]) * self.rad_per_tick
        dphi_r = _int32_delta(right_ticks, last[1]) * self.rad_per_tick
        r = self.wheel_radius_m
        if max(abs(dphi_l), abs(dphi_r)) * r > self.max_wheel_speed_mps * max(dt_s, 0.02):
            self.rebaselines += 1
            return self._odometry(stamp_s)
        ds_m = r * (dphi_r + dphi_l) / 2.0
        if self.use_imu_yaw and imu_yaw_rad is not None and last[3] is not None:
            dtheta_rad = _wrap_angle(imu_yaw_rad - last[3])
        else:
            dtheta_rad = r * (dphi_r - dphi_l) / self.wheel_separation_m
        x_m, y_m, theta_rad = self.pose
        heading = theta_rad + dtheta_rad / 2.0
        self.pose = (
            x_m + ds_m * math.cos(heading),
            y_m + ds_m * math.sin(heading),
            _wrap_angle(theta_rad + dtheta_rad),
        )
        if dt_s > 0.0:
            self.twist = (ds_m / dt_s, dtheta_rad / dt_s)
        return self._odometry(stamp_s)

    def _odometry(self, stamp_s: float) -> Odometry:
        x_m, y_m, theta_rad = self.pose
        return Odometry(x_m, y_m, theta_rad, self.twist[0], self.twist[1], stamp_s)


# ---------------------------------------------------------------------------------------------
# Settings and the bus arbiter


class OpenCRSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    dxl_id: int = Field(default=OPENCR_ID, ge=0, le=252)
    baudrate: int = 1_000_000  # nominal: USB CDC
    reply_timeout_s: float = Field(default=0.1, gt=0.0)
    heartbeat_period_s: float | None = Field(default=0.1, gt=0.0)  # None only to test the watchdog
    poll_period_s: float = Field(default=0.05, gt=0.0)  # 20 Hz, as turtlebot3_node
    max_sample_age_s: float = Field(default=0.1, gt=0.0)
    wheel_radius_m: float = Field(default=BURGER_WHEEL_RADIUS_M, gt=0.0)
    wheel_separation_m: float = Field(default=BURGER_WHEEL_SEPARATION_M, gt=0.0)
    ticks_per_rev: int = Field(default=TICKS_PER_REV, gt=0)
    use_imu_yaw: bool = True
    max_v_mps: float = Field(default=BURGER_MAX_V_MPS, gt=0.0)
    max_w_radps: float = Field(default=BURGER_MAX_W_RADPS, gt=0.0)
    addr14_layout: Literal["firmware", "node"] = "firmware"
    enable_torque_on_open: bool = True
    model_number: int | None = MODEL_NUMBER  # None: accept any model at PING
    open_attempts: int = Field(default=3, ge=1)
    link: LinkSettings = LinkSettings()


class _Arbiter:
    """A FIFO lock whose priority waiters go ahead of all normal ones.

    The heartbeat takes it with priority, so however many transactions callers queue, it waits
    for at most the one in flight (bounded by the reply timeout).
    """

    def __init__(self) -> None:
        self._held = False
        self._queues: tuple[deque[asyncio.Future[None]], deque[asyncio.Future[None]]] = (
            deque(),
            deque(),
        )

    @contextlib.asynccontextmanager
    async def hold(self, priority: bool = False) -> AsyncIterator[None]:
        await self._acquire(priority)
        try:
            yield
        finally:
            self._release()

    async def _acquire(self, priority: bool) -> None:
        if not self._held and not any(self._queues):
            self._held = True
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        queue = self._queues[0 if priority else 1]
        queue.append(fut)
        try:
            await fut
        except asyncio.CancelledError:
            if fut.done() and not fut.cancelled():
                self._release()  # granted just before the cancel: pass it on
            else:
                with contextlib.suppress(ValueError):
                    queue.remove(fut)
            raise

    def _release(self) -> None:
        for queue in self._queues:
            while queue:
                fut = queue.popleft()
                if not fut.done():
                    fut.set_result(None)  # ownership passes straight to the waiter
                    return
        self._held = False


@dataclass(frozen=True, slots=True)
class _Sample:
    state: OpenCRState
    odometry: Odometry
    rx_t: float  # loop time when it arrived


# ---------------------------------------------------------------------------------------------
# The driver


class OpenCR(MotorBase):
    """A TurtleBot3 OpenCR board: ``async with OpenCR("/dev/ttyACM0") as base:``.

    ``set_velocity(v_mps, w_radps)`` is one 24-byte WRITE at 150 (0.01 m/s, 0.01 rad/s);
    ``read_odometry()`` returns the latest 20 Hz sample no older than ``max_sample_age_s`` (or
    waits for the next). When the port goes away, public calls raise DeviceDisconnected while
    the link reconnects in the background; after a reconnect the base is stopped and the
    odometry re-baselined (the pose is kept).
    """

    def __init__(
        self,
        port: str,
        settings: OpenCRSettings | None = None,
        *,
        now: Callable[[], float] | None = None,
    ) -> None:
        super().__init__(now=now)
        self.config = settings if settings is not None else OpenCRSettings()
        cfg = self.config
        self.max_v_mps = cfg.max_v_mps
        self.max_w_radps = cfg.max_w_radps
        self.odometry = WheelOdometry(
            cfg.wheel_radius_m,
            cfg.wheel_separation_m,
            cfg.ticks_per_rev,
            use_imu_yaw=cfg.use_imu_yaw,
        )
        self.model_number = 0
        self.firmware_version = 0
        self.heartbeats_sent = 0
        self.heartbeat_failures = 0
        self.poll_failures = 0
        self.alerts = 0
        self._port = port
        self._parser = DxlParser(self.counters)
        self._arbiter = _Arbiter()
        self._pending: tuple[asyncio.Future[DxlPacket], int] | None = None
        self._heartbeat = 0
        self._latest: _Sample | None = None
        self._new_sample = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._link = SerialLink(
            name=f"OpenCR({port})",
            resolve_port=self._resolve_port,
            baudrate=cfg.baudrate,
            on_bytes=self._on_bytes,
            on_connect=self._handshake,
            on_disconnect=self._on_disconnect,
            counters=self.counters,
            settings=cfg.link,
        )

    # -- lifetime -------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._link.is_up

    @property
    def latest_state(self) -> OpenCRState | None:
        return None if self._latest is None else self._latest.state

    async def wait_connected(self, timeout_s: float | None = None) -> None:
        async with asyncio.timeout(timeout_s):
            await self._link.wait_up()

    async def wait_disconnected(self, timeout_s: float | None = None) -> None:
        async with asyncio.timeout(timeout_s):
            await self._link.wait_down()

    async def _resolve_port(self) -> str:
        return self._port

    async def _open(self) -> None:
        await self._link.start()
        if self.config.heartbeat_period_s is not None:
            self._tasks.append(asyncio.create_task(self._heartbeat_loop(), name="opencr-heartbeat"))
        self._tasks.append(asyncio.create_task(self._poll_loop(), name="opencr-poll"))

    async def _close(self) -> None:
        poller = [t for t in self._tasks if t.get_name() == "opencr-poll"]
        await self._cancel(poller)
        if self._link.is_up:
            # Make the robot safe while the heartbeat still runs, then let go.
            for what, addr, data in (
                ("zero velocity", ADDR_CMD_VELOCITY, bytes(24)),
                ("torque off", ADDR_TORQUE_ENABLE, b"\x00"),
            ):
                try:
                    await self._write(addr, data)
                except (DeviceError, DeviceTimeout) as exc:
                    log.warning("OpenCR: %s on close failed: %s", what, exc)
        await self._cancel(self._tasks)
        self._tasks.clear()
        await self._link.aclose()

    @staticmethod
    async def _cancel(tasks: list[asyncio.Task[None]]) -> None:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    async def _handshake(self) -> None:
        self._parser.reset()
        for attempt in range(self.config.open_attempts):
            try:
                await self._ping()
                break
            except DeviceTimeout:
                log.debug("OpenCR PING attempt %d timed out", attempt + 1)
        else:
            raise DeviceTimeout(f"no answer to PING id {self.config.dxl_id} on {self._link.port}")
        wanted = self.config.model_number
        if wanted is not None and self.model_number != wanted:
            raise DeviceError(
                f"{self._link.port}: id {self.config.dxl_id} is model 0x{self.model_number:04x}, "
                f"not the OpenCR's 0x{wanted:04x}"
            )
        # A real READ of device_status: the node's cached value is 0 before its first poll.
        (status,) = struct.unpack("<b", await self._read(ADDR_DEVICE_STATUS, 1))
        if status == -1:
            log.warning("OpenCR on %s reports its wheel motors are not connected", self._link.port)
        await self._write(ADDR_CMD_VELOCITY, bytes(24))
        if self.config.enable_torque_on_open:
            await self._write(ADDR_TORQUE_ENABLE, b"\x01")
        self.odometry.rebaseline()
        log.info(
            "OpenCR id %d on %s: model 0x%04x firmware %d",
            self.config.dxl_id, self._link.port, self.model_number, self.firmware_version,
        )  # fmt: skip

    # -- byte plumbing --------------------------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        for packet in self._parser.feed(data):
            pending = self._pending
            if (
                pending is not None
                and not pending[0].done()
                and packet.error is not None
                and packet.dxl_id == self.config.dxl_id
                and (
                    len(packet.params) == pending[1] or (packet.error & 0x7F and not packet.params)
                )
            ):
                pending[0].set_result(packet)
            else:
                # A late status to a request that timed out, or one not for us.
                self.counters.dropped += 1

    def _on_disconnect(self, reason: DeviceError) -> None:
        pending = self._pending
        if pending is not None and not pending[0].done():
            pending[0].set_exception(reason)
        self._wake_readers()

    def _wake_readers(self) -> None:
        self._new_sample.set()
        self._new_sample = asyncio.Event()

    async def _transact(
        self, instruction: int, params: bytes, n_reply: int, *, priority: bool = False
    ) -> bytes:
        timeout_s = self.config.reply_timeout_s
        async with self._arbiter.hold(priority):
            fut: asyncio.Future[DxlPacket] = asyncio.get_running_loop().create_future()
            self._pending = (fut, n_reply)
            try:
                await self._link.write(encode_packet(self.config.dxl_id, instruction, params))
                async with asyncio.timeout(timeout_s):
                    packet = await fut
            except TimeoutError as exc:
                raise self._count_timeout(
                    f"status to instruction 0x{instruction:02x}", timeout_s
                ) from exc
            finally:
                self._pending = None
        assert packet.error is not None
        if packet.error & ERRBIT_ALERT:
            self.alerts += 1
            log.warning("OpenCR raised a hardware alert; check its device status")
        if packet.error & 0x7F:
            raise DeviceError(
                f"OpenCR rejected instruction 0x{instruction:02x} {params[:4].hex()}: "
                f"{describe_dxl_error(packet.error)}"
            )
        return packet.params

    async def _ping(self) -> None:
        reply = await self._transact(INST_PING, b"", 3)
        self.model_number, self.firmware_version = struct.unpack("<HB", reply)

    async def _read(self, address: int, length: int, *, priority: bool = False) -> bytes:
        return await self._transact(
            INST_READ, struct.pack("<HH", address, length), length, priority=priority
        )

    async def _write(self, address: int, data: bytes, *, priority: bool = False) -> None:
        await self._transact(INST_WRITE, struct.pack("<H", address) + data, 0, priority=priority)

    def _check_up(self) -> None:
        if not self._link.is_up:
            raise DeviceDisconnected(f"OpenCR on {self._link.port} is disconnected")

    # -- background loops -----------------------------------------------------------------------

    async def _heartbeat_loop(self) -> None:
        """Write a changing heartbeat every period; the firmware stops the robot after 500 ms."""
        period_s = self.config.heartbeat_period_s
        assert period_s is not None
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            if not self._link.is_up:
                await self._link.wait_up()
                next_t = loop.time()
            self._heartbeat = (self._heartbeat + 1) & 0xFF
            try:
                await self._write(ADDR_HEARTBEAT, bytes((self._heartbeat,)), priority=True)
                self.heartbeats_sent += 1
            except (DeviceError, DeviceTimeout) as exc:
                self.heartbeat_failures += 1
                log.debug("OpenCR heartbeat failed: %s", exc)
            next_t += period_s
            delay_s = next_t - loop.time()
            if delay_s < 0.0:
                next_t = loop.time()  # late: do not burst to catch up
            await asyncio.sleep(max(delay_s, 0.0))

    async def _poll_loop(self) -> None:
        """Read the control block at 20 Hz and integrate odometry from each sample in order."""
        period_s = self.config.poll_period_s
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            if not self._link.is_up:
                await self._link.wait_up()
                next_t = loop.time()
            try:
                raw = await self._read(BLOCK_ADDR, BLOCK_LEN)
            except (DeviceError, DeviceTimeout) as exc:
                self.poll_failures += 1
                log.debug("OpenCR poll failed: %s", exc)
            else:
                self._ingest(raw)
            next_t += period_s
            delay_s = next_t - loop.time()
            if delay_s < 0.0:
                next_t = loop.time()
            await asyncio.sleep(max(delay_s, 0.0))

    def _ingest(self, raw: bytes) -> None:
        state = decode_state(raw, self.config.addr14_layout)
        w, x, y, z = state.orientation_wxyz
        norm2 = w * w + x * x + y * y + z * z
        yaw = state.imu_yaw_rad if math.isfinite(norm2) and 0.5 < norm2 < 2.0 else None
        left, right = state.present_position_ticks
        odometry = self.odometry.update(left, right, yaw, state.millis, self.now_s())
        self._latest = _Sample(state, odometry, asyncio.get_running_loop().time())
        self._wake_readers()

    async def _fresh_sample(self) -> _Sample:
        self._check_up()
        latest = self._latest
        if latest is not None:
            age_s = asyncio.get_running_loop().time() - latest.rx_t
            if age_s <= self.config.max_sample_age_s:
                return latest
        event = self._new_sample
        await event.wait()
        self._check_up()
        assert self._latest is not None
        return self._latest

    # -- hooks and public calls ---------------------------------------------------------------

    async def _set_velocity(self, v_mps: float, w_radps: float) -> None:
        self._check_up()
        # 0.01 units, rounded but never past the limit the base was clamped to.
        v_lim, w_lim = math.floor(self.max_v_mps * 100.0), math.floor(self.max_w_radps * 100.0)
        v_cmps = min(max(round(v_mps * 100.0), -v_lim), v_lim)
        w_cradps = min(max(round(w_radps * 100.0), -w_lim), w_lim)
        data = struct.pack("<6i", v_cmps, 0, 0, 0, 0, w_cradps)
        try:
            await self._write(ADDR_CMD_VELOCITY, data)
        except (DeviceError, DeviceTimeout):
            if v_mps or w_radps:
                with contextlib.suppress(DeviceError, DeviceTimeout):
                    await self._write(ADDR_CMD_VELOCITY, bytes(24))  # best effort: stop
            raise

    async def _read_odometry(self) -> Odometry:
        return (await self._fresh_sample()).odometry

    async def _read_imu_yaw(self) -> float:
        """The IMU's own yaw (its frame, not the odometry frame)."""
        yaw = (await self._fresh_sample()).state.imu_yaw_rad
        if not math.isfinite(yaw):
            raise DeviceError("OpenCR IMU orientation is not a valid quaternion")
        return yaw

    async def _read_battery(self) -> Battery:
        state = (await self._fresh_sample()).state
        return Battery(state.battery_v, state.battery_percent)

    async def read_state(self, timeout_s: float | None = 1.0) -> OpenCRState:
        """The latest control-table block (fresh, as ``read_odometry``)."""
        try:
            async with asyncio.timeout(timeout_s):
                return (await self._fresh_sample()).state
        except TimeoutError as exc:
            raise self._count_timeout("read_state", timeout_s or 0.0) from exc

    async def next_state(self, timeout_s: float | None = 1.0) -> OpenCRState:
        """The first control-table block that arrives after this call."""
        self._check_up()
        try:
            async with asyncio.timeout(timeout_s):
                await self._new_sample.wait()
        except TimeoutError as exc:
            raise self._count_timeout("next_state", timeout_s or 0.0) from exc
        self._check_up()
        assert self._latest is not None
        return self._latest.state

    async def ping(self) -> tuple[int, int]:
        """(model number, firmware version) by PING."""
        self._check_up()
        await self._ping()
        return self.model_number, self.firmware_version

    async def read_register(self, address: int, length: int) -> bytes:
        if not (0 <= address <= 0xFFFF and 1 <= length <= 0xFFFF):
            raise ValueError(f"bad READ address {address} / length {length}")
        self._check_up()
        return await self._read(address, length)

    async def write_register(self, address: int, data: bytes) -> None:
        if not (0 <= address <= 0xFFFF and data):
            raise ValueError(f"bad WRITE address {address} / {len(data)} bytes")
        self._check_up()
        await self._write(address, data)

    async def set_torque(self, enabled: bool) -> None:
        self._check_up()
        await self._write(ADDR_TORQUE_ENABLE, b"\x01" if enabled else b"\x00")
