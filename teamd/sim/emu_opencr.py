"""A byte-level OpenCR (TurtleBot3 firmware) on a real pseudo-terminal.

``OpenCREmulator`` is a DYNAMIXEL Protocol 2.0 slave at id 200 implementing PING, READ and WRITE
on the TurtleBot3 control table (hardware.md §3.1, §3.3). Every 20 ms control step it:

- updates ``millis``;
- runs the heartbeat watchdog: the link counts as lost when address 19 has not changed for
  500 ms, which zeroes the commanded velocity (§3.4);
- clamps the commanded velocity as the firmware does (Burger: 0.2108 m/s, 2.635 rad/s) and hands
  it to a pluggable ``MotionSource``, which returns wheel angles and IMU yaw; those become wheel
  ticks (4096 per revolution), wheel velocities (0.229 rpm units) and the IMU quaternion.

``IdealDiffDrive`` is the default motion source; the simulator can plug in its own (slip,
collisions) through the same ``advance(v_mps, w_radps, dt_s) -> WheelState``.

Choices where the sources are silent: a WRITE touching a read-only byte, or a READ beyond the
table, gets status error 7 (access) and changes nothing; an instruction other than
PING/READ/WRITE gets error 2; a packet with a bad CRC gets no reply. Unplugging the USB leaves
the emulated firmware running (it is battery powered), so its watchdog then stops the robot.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, Self

from teamd.io.base import DeviceCounters
from teamd.io.opencr import (
    ADDR_CMD_VELOCITY,
    ADDR_DEVICE_STATUS,
    ADDR_HEARTBEAT,
    ADDR_TORQUE_ENABLE,
    BROADCAST_ID,
    BURGER_MAX_V_MPS,
    BURGER_MAX_W_RADPS,
    BURGER_WHEEL_RADIUS_M,
    BURGER_WHEEL_SEPARATION_M,
    INST_PING,
    INST_READ,
    INST_STATUS,
    INST_WRITE,
    MODEL_NUMBER,
    OPENCR_ID,
    TICKS_PER_REV,
    DxlParser,
    encode_status,
)
from teamd.sim.emu_pozyx import PtyEndpoint

log = logging.getLogger(__name__)

__all__ = ["IdealDiffDrive", "MotionSource", "OpenCREmulator", "WheelState"]

TABLE_SIZE = 256
ERR_INSTRUCTION = 2
ERR_ACCESS = 7
FIRMWARE_VERSION = 5
RPM_PER_UNIT = 0.229
WRITABLE = frozenset([ADDR_HEARTBEAT, 20, 21, 22, 23, 50, 59, ADDR_TORQUE_ENABLE])
WRITABLE |= frozenset(range(ADDR_CMD_VELOCITY, 182))  # cmd_velocity_*, profile_acceleration_*


@dataclass(frozen=True, slots=True)
class WheelState:
    """Cumulative wheel angles and IMU yaw, and their rates."""

    left_rad: float
    right_rad: float
    yaw_rad: float
    left_radps: float = 0.0
    right_radps: float = 0.0
    yaw_rate_radps: float = 0.0


class MotionSource(Protocol):
    def advance(self, v_mps: float, w_radps: float, dt_s: float) -> WheelState:
        """Apply a twist for ``dt_s`` seconds and return the wheels' and IMU's new state."""
        ...


class IdealDiffDrive:
    """Wheels that do exactly what they are told: v_L,R = v ∓ ω·sep/2 (hardware.md §3.5)."""

    def __init__(
        self,
        wheel_radius_m: float = BURGER_WHEEL_RADIUS_M,
        wheel_separation_m: float = BURGER_WHEEL_SEPARATION_M,
        yaw0_rad: float = 0.0,
    ) -> None:
        self.wheel_radius_m = wheel_radius_m
        self.wheel_separation_m = wheel_separation_m
        self.pose = (0.0, 0.0, 0.0)  # ground truth (x_m, y_m, theta_rad), for tests
        self._state = WheelState(0.0, 0.0, yaw0_rad)

    def advance(self, v_mps: float, w_radps: float, dt_s: float) -> WheelState:
        half = w_radps * self.wheel_separation_m / 2.0
        left_radps = (v_mps - half) / self.wheel_radius_m
        right_radps = (v_mps + half) / self.wheel_radius_m
        s = self._state
        self._state = WheelState(
            s.left_rad + left_radps * dt_s,
            s.right_rad + right_radps * dt_s,
            s.yaw_rad + w_radps * dt_s,
            left_radps,
            right_radps,
            w_radps,
        )
        x_m, y_m, theta_rad = self.pose
        heading = theta_rad + w_radps * dt_s / 2.0  # exact for constant twist to 2nd order
        self.pose = (
            x_m + v_mps * dt_s * math.cos(heading),
            y_m + v_mps * dt_s * math.sin(heading),
            theta_rad + w_radps * dt_s,
        )
        return self._state


def _int32(value: float) -> int:
    return (round(value) + (1 << 31)) % (1 << 32) - (1 << 31)


class OpenCREmulator:
    """``async with OpenCREmulator() as emu:`` then ``OpenCR(emu.port)``.

    Watchdog figures for tests: ``watchdog_trips`` (link-lost events after the first
    heartbeat), ``max_heartbeat_gap_s`` (longest time between two heartbeat changes) and
    ``ros2_connected``. ``mute = True`` stops all replies; ``inject`` sends raw bytes.
    """

    def __init__(
        self,
        *,
        motion: MotionSource | None = None,
        dxl_id: int = OPENCR_ID,
        battery_v: float = 12.0,
        control_period_s: float = 0.02,
        heartbeat_timeout_s: float = 0.5,
        max_v_mps: float = BURGER_MAX_V_MPS,
        max_w_radps: float = BURGER_MAX_W_RADPS,
        motors_connected: bool = True,
        name: str = "opencr",
    ) -> None:
        self.motion: MotionSource = motion if motion is not None else IdealDiffDrive()
        self.dxl_id = dxl_id
        self.battery_v = battery_v
        self.control_period_s = control_period_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.max_v_mps = max_v_mps
        self.max_w_radps = max_w_radps
        self.motors_connected = motors_connected
        self.mute = False
        self.counters = DeviceCounters()
        self.table = bytearray(TABLE_SIZE)
        self.ros2_connected = False
        self.torque_enabled = False
        self.watchdog_trips = 0
        self.heartbeat_changes = 0
        self.max_heartbeat_gap_s = 0.0
        self.commanded = (0.0, 0.0)  # (v_mps, w_radps) after the firmware clamp
        self.applied = (0.0, 0.0)  # what the wheels got in the last control step
        self.writes: dict[int, int] = {}  # WRITE count by start address
        self.millis = 0
        self._cmd = (0, 0)  # raw 0.01 units at 150 and 170
        self._last_hb_t: float | None = None
        self._parser = DxlParser(self.counters)
        self._pty = PtyEndpoint(name, self._on_bytes)
        self._task: asyncio.Task[None] | None = None
        self._init_table()

    @property
    def port(self) -> str:
        return self._pty.port

    @property
    def stable_port(self) -> str:
        return self._pty.stable_port

    async def __aenter__(self) -> Self:
        await self._pty.open()
        self._task = asyncio.create_task(self._control_loop(), name="opencr-emu-control")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        self._pty.close()

    def unplug(self) -> None:
        self._pty.unplug()

    def replug(self) -> None:
        self._pty.replug()

    def inject(self, data: bytes) -> None:
        self._pty.write(data)

    async def wait_until(self, predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
        """Wait until ``predicate()`` holds, re-checked after every packet and control step."""
        await self._pty.wait_until(predicate, timeout_s)

    # -- control table ------------------------------------------------------------------------

    def _init_table(self) -> None:
        t = self.table
        struct.pack_into("<HIBBxB", t, 0, MODEL_NUMBER, 1, FIRMWARE_VERSION, self.dxl_id, 2)
        t[148] = int(self.motors_connected)
        t[ADDR_DEVICE_STATUS] = 0 if self.motors_connected else 0xFF  # int8 -1
        self._publish(self.motion.advance(0.0, 0.0, 0.0), 0)

    def _publish(self, wheels: WheelState, millis: int) -> None:
        t = self.table
        struct.pack_into("<I", t, 10, millis & 0xFFFFFFFF)
        t[15] = int(self.ros2_connected)  # firmware layout: debug_mode 14, connect_ros2 15
        struct.pack_into("<II", t, 42, round(self.battery_v * 100), self._battery_percent_x100())
        struct.pack_into("<fff", t, 60, 0.0, 0.0, wheels.yaw_rate_radps)
        struct.pack_into("<fff", t, 72, 0.0, 0.0, 9.80665)
        half = wheels.yaw_rad / 2.0
        struct.pack_into("<ffff", t, 96, math.cos(half), 0.0, 0.0, math.sin(half))
        to_units = 60.0 / (2.0 * math.pi) / RPM_PER_UNIT
        struct.pack_into(
            "<ii",
            t,
            128,
            _int32(wheels.left_radps * to_units),
            _int32(wheels.right_radps * to_units),
        )
        to_ticks = TICKS_PER_REV / (2.0 * math.pi)
        struct.pack_into(
            "<ii", t, 136, _int32(wheels.left_rad * to_ticks), _int32(wheels.right_rad * to_ticks)
        )
        t[ADDR_TORQUE_ENABLE] = int(self.torque_enabled)

    def _battery_percent_x100(self) -> int:
        # Firmware: 3 cells, 3.5 V/cell -> 0 % to 4.1 V/cell -> 100 %.
        fraction = (self.battery_v - 10.5) / (12.3 - 10.5)
        return round(100.0 * 100.0 * min(max(fraction, 0.0), 1.0))

    # -- protocol -----------------------------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        for packet in self._parser.feed(data):
            if self.mute or packet.instruction == INST_STATUS:
                continue
            if packet.dxl_id not in (self.dxl_id, BROADCAST_ID):
                continue
            if packet.dxl_id == BROADCAST_ID and packet.instruction != INST_PING:
                continue  # the slave supports no broadcast READ/WRITE, and no reply to them
            self._serve(packet.instruction, packet.params)
        self._pty.notify()

    def _reply(self, error: int, params: bytes = b"") -> None:
        self._pty.write(encode_status(self.dxl_id, error, params))

    def _serve(self, instruction: int, params: bytes) -> None:
        if instruction == INST_PING and not params:
            self._reply(0, struct.pack("<HB", MODEL_NUMBER, FIRMWARE_VERSION))
        elif instruction == INST_READ and len(params) == 4:
            address, length = struct.unpack("<HH", params)
            if length == 0 or address + length > TABLE_SIZE:
                self._reply(ERR_ACCESS)
            else:
                self._reply(0, bytes(self.table[address : address + length]))
        elif instruction == INST_WRITE and len(params) >= 3:
            (address,) = struct.unpack_from("<H", params)
            self._reply(self._write(address, params[2:]))
        else:
            self._reply(ERR_INSTRUCTION)

    def _write(self, address: int, data: bytes) -> int:
        span = range(address, address + len(data))
        if not all(a in WRITABLE for a in span):
            return ERR_ACCESS
        self.writes[address] = self.writes.get(address, 0) + 1
        old_hb = self.table[ADDR_HEARTBEAT]
        self.table[address : address + len(data)] = data
        if ADDR_HEARTBEAT in span and self.table[ADDR_HEARTBEAT] != old_hb:
            self._heartbeat_changed()
        if ADDR_TORQUE_ENABLE in span:
            self.torque_enabled = bool(self.table[ADDR_TORQUE_ENABLE])
        # The firmware acts on an item only if the write covers it entirely (D2A isAddrInRange).
        lin, ang = self._cmd
        if address <= ADDR_CMD_VELOCITY and span.stop >= ADDR_CMD_VELOCITY + 4:
            (lin,) = struct.unpack_from("<i", self.table, ADDR_CMD_VELOCITY)
        if address <= 170 and span.stop >= 174:
            (ang,) = struct.unpack_from("<i", self.table, 170)
        self._cmd = (lin, ang)
        self.commanded = (
            min(max(0.01 * lin, -self.max_v_mps), self.max_v_mps),
            min(max(0.01 * ang, -self.max_w_radps), self.max_w_radps),
        )
        return 0

    def _heartbeat_changed(self) -> None:
        now = asyncio.get_running_loop().time()
        if self._last_hb_t is not None:
            self.max_heartbeat_gap_s = max(self.max_heartbeat_gap_s, now - self._last_hb_t)
        self._last_hb_t = now
        self.heartbeat_changes += 1
        self.ros2_connected = True

    # -- firmware loop ------------------------------------------------------------------------

    async def _control_loop(self) -> None:
        loop = asyncio.get_running_loop()
        t0 = next_t = last_t = loop.time()
        while True:
            next_t += self.control_period_s
            await asyncio.sleep(max(next_t - loop.time(), 0.0))
            now = loop.time()
            dt_s, last_t = now - last_t, now
            if (
                self.ros2_connected
                and self._last_hb_t is not None
                and now - self._last_hb_t > self.heartbeat_timeout_s
            ):
                self.ros2_connected = False
                self.watchdog_trips += 1
                # The firmware zeroes goal_velocity_from_cmd; only a new command moves it again.
                self.commanded, self._cmd = (0.0, 0.0), (0, 0)
                log.info("OpenCR emulator: heartbeat lost, stopping the robot")
            moving = self.ros2_connected and self.torque_enabled and self.motors_connected
            self.applied = self.commanded if moving else (0.0, 0.0)
            wheels = self.motion.advance(self.applied[0], self.applied[1], dt_s)
            self._publish(wheels, int((now - t0) * 1000.0))
            self.millis = int((now - t0) * 1000.0)
            self._pty.notify()
