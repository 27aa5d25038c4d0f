"""Hardware in the loop: one simulated robot's devices as byte-level emulators on ptys.

:class:`HilRobot` serves a robot of a :class:`~teamd.sim.simulation.Simulation` through the
three emulators (Pozyx, LDS-01/LDS-02, OpenCR), so the agent of that robot runs the real
drivers (:mod:`teamd.io.pozyx`, :mod:`teamd.io.lds`, :mod:`teamd.io.opencr`) over real ptys::

    async with HilRobot(sim, 0, speedup=10.0) as hil:
        devices = await hil.open_devices(stack, clock)   # Pozyx, LDS01, OpenCR on hil.ports

What each emulator is fed:

- Pozyx: ranging to peer ``p`` answers ``sim.uwb_sample(robot_id, p)`` at the moment the
  emulated exchange completes (None, as the sim's line-of-sight model says, is a ranging error).
- LDS: the sim's scans of that robot (sensor frame, counter-clockwise) streamed as a rotating
  sensor would send them. A sim scan is an instantaneous snapshot, a revolution takes 1/5 s: each
  packet carries the latest snapshot re-projected to where the sensor is when the packet is sent
  (:class:`ScanReprojector`), so the driver's "stamp = middle of the revolution" is as right as
  it is on hardware. A standing robot gets the sim's scan unchanged (to the millimetre).
- OpenCR: velocity commands go to ``sim.set_command``; wheel ticks and IMU yaw are the sim's
  noisy, drifting odometry of that robot, encoded so that the driver's dead reckoning
  (:class:`~teamd.io.opencr.WheelOdometry`) reproduces it (:class:`OdometryWheels`).

Time. The simulation runs on a scaled clock (``speedup`` simulated seconds per real second);
the drivers run in real time and stamp readings with ``now=clock.now``. Rates that carry sensor
data are simulated-time rates and scale: ranging 20 Hz -> 20·speedup Hz real, LiDAR packets are
paced by simulated time, the OpenCR control table is refreshed every 20 ms of simulated time and
its ``millis`` counts simulated milliseconds (the driver derives the twist from it); the drivers
poll at their sim-time rates (:func:`driver_settings`). The link-safety timers stay in real time:
the driver's 100 ms heartbeat and the firmware's 500 ms watchdog guard the USB link and the
event loop, which run in real time; scaled by 10 the watchdog would be 50 ms and trip at the
first garbage-collection pause, and it would not protect anything more.

Ports: ``link_dir/{pozyx,lidar,opencr}`` are symlinks that survive ``unplug()``/``replug()`` of
the emulators (``.pozyx``, ``.lidar``, ``.opencr``), as udev names do on the robot.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from contextlib import AsyncExitStack
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Literal, Self

import numpy as np
import numpy.typing as npt

from teamd.agent import AgentDevices
from teamd.errors import ConfigError
from teamd.io.base import FloatArray, Lidar, Scan
from teamd.io.lds import LDS01, LDS02
from teamd.io.opencr import (
    BURGER_WHEEL_RADIUS_M,
    BURGER_WHEEL_SEPARATION_M,
    OpenCR,
    OpenCRSettings,
)
from teamd.io.pozyx import Pozyx, PozyxSettings
from teamd.sim.emu_lds import Lds01Emulator, Lds02Emulator
from teamd.sim.emu_opencr import OpenCREmulator, WheelState
from teamd.sim.emu_pozyx import PozyxEmulator
from teamd.sim.simulation import Simulation
from teamd.tdma_clock import Clock

log = logging.getLogger(__name__)

__all__ = [
    "DriverSettings",
    "HilRobot",
    "LidarModel",
    "OdometryWheels",
    "ScanReprojector",
    "driver_settings",
]

LidarModel = Literal["lds01", "lds02"]
Pose = tuple[float, float, float]

# Real seconds between two LiDAR writes: small enough that one write holds a few packets
# (the driver dates packets by arrival), large enough not to flood the loop with wake-ups.
_LIDAR_TICK_S = 0.002
# The firmware's control step (hardware.md §3.1), in simulated seconds.
_CONTROL_STEP_SIM_S = 0.02
# Neighbouring beams closer in range than this belong to one surface: interpolate between them.
_SURFACE_STEP_M = 0.2


def _wrap(angle_rad: FloatArray | float) -> FloatArray:
    return np.asarray((np.asarray(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi)


# ---------------------------------------------------------------------------------------------
# LiDAR: a snapshot scan seen from a moving sensor (pure numerics)


class ScanReprojector:
    """The latest snapshot scan, as the sensor would see it from a (slightly) different pose.

    ``update(scan, pose)`` stores a scan taken at ``pose = (x_m, y_m, theta_rad)`` (world frame);
    ``ranges_from(pose)`` returns ranges (n,) on the scan's own beam angles
    ``i · 2π/n`` (sensor frame, counter-clockwise) seen from ``pose``: each return is moved
    into the new sensor frame, q = R(-Δθ)(p - t), and the new beams are filled by walking the
    old returns in angle order. Between two neighbouring returns on one surface (ranges within
    0.2 m) the range is interpolated linearly in bearing; across a depth step the gap gets the
    farther surface (what the disoccluded background most likely shows); a return at the end
    of a surface also lands in its nearest beam; the nearest candidate wins (z-buffer). Beams
    with no return before stay without one, so a returnless gap never becomes a phantom wall.
    From the scan's own pose the result equals the scan's ranges (to ~1e-12 m).
    """

    def __init__(self) -> None:
        self._p_xy: FloatArray | None = None  # (n, 2) returns in the scan's sensor frame
        self._angles: FloatArray = np.zeros(0)
        self._ok: npt.NDArray[np.bool_] = np.zeros(0, dtype=np.bool_)
        self._ranges: FloatArray = np.zeros(0)
        self.scan_pose: Pose | None = None
        self.stamp_s = -math.inf
        self.max_range_m = math.inf
        self.min_range_m = 0.0
        self._cache: tuple[Pose, FloatArray] | None = None
        self.updates = 0

    @property
    def ready(self) -> bool:
        return self.scan_pose is not None

    @property
    def n_beams(self) -> int:
        return int(self._angles.shape[0])

    def update(self, scan: Scan, pose: Pose) -> None:
        n = scan.angles_rad.shape[0]
        if n < 4:
            raise ValueError(f"a scan needs at least 4 beams to re-project, got {n}")
        if not all(math.isfinite(c) for c in pose):
            raise ValueError(f"scan pose must be finite, got {pose!r}")
        step = 2.0 * math.pi / n
        expected = np.arange(n) * step
        if not np.allclose(scan.angles_rad, expected, atol=1e-9):
            raise ValueError("ScanReprojector needs evenly spaced beams i·2π/n from 0")
        r = np.asarray(scan.ranges_m, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(r) & (r >= scan.min_range_m) & (r <= scan.max_range_m)
        self._angles = expected
        self._ok = ok
        self._ranges = np.where(ok, r, np.inf)
        rr = np.where(ok, r, 0.0)
        self._p_xy = np.column_stack((rr * np.cos(expected), rr * np.sin(expected)))
        self.scan_pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        self.stamp_s = scan.stamp_s
        self.max_range_m = scan.max_range_m
        self.min_range_m = scan.min_range_m
        self._cache = None
        self.updates += 1

    def ranges_from(self, pose: Pose) -> FloatArray:
        """Ranges (n,) on the scan's beams seen from ``pose``; ``inf`` = no return."""
        if self._p_xy is None or self.scan_pose is None:
            raise RuntimeError("ScanReprojector has no scan yet")
        if self._cache is not None and self._cache[0] == pose:
            return self._cache[1]
        out = self._ranges.copy() if pose == self.scan_pose else self._project(pose)
        self._cache = (pose, out)
        return out

    def _project(self, pose: Pose) -> FloatArray:
        assert self._p_xy is not None
        assert self.scan_pose is not None
        x0, y0, th0 = self.scan_pose
        c0, s0 = math.cos(th0), math.sin(th0)
        # The new sensor pose in the old sensor frame: t (2,), dth.
        dxw, dyw = pose[0] - x0, pose[1] - y0
        tx, ty = c0 * dxw + s0 * dyw, -s0 * dxw + c0 * dyw
        dth = math.atan2(math.sin(pose[2] - th0), math.cos(pose[2] - th0))
        c, s = math.cos(dth), math.sin(dth)
        n = self.n_beams
        step = 2.0 * math.pi / n
        ok = self._ok
        qx = c * (self._p_xy[:, 0] - tx) + s * (self._p_xy[:, 1] - ty)
        qy = -s * (self._p_xy[:, 0] - tx) + c * (self._p_xy[:, 1] - ty)
        r = np.hypot(qx, qy)
        # Bearings unwrapped next to the old beam angles, so neighbours stay neighbours.
        b = self._angles + _wrap(np.arctan2(qy, qx) - self._angles)
        ok = ok & (r >= self.min_range_m) & (r <= self.max_range_m)
        out = np.full(n, np.inf)

        j = np.roll(np.arange(n), -1)
        pair = ok & ok[j]
        surface = pair & (np.abs(r[j] - r) <= _SURFACE_STEP_M)  # i and i+1 on one surface
        # A return without a same-surface neighbour on both sides (an edge, a thin object)
        # also lands in its nearest beam, so edges keep their extent; interior returns are
        # covered by interpolation, which has no half-beam bearing error.
        lone = ok & ~(surface & np.roll(surface, 1))
        idx = np.flatnonzero(lone)
        near = np.rint(b[idx] / step).astype(np.int64) % n
        np.minimum.at(out, near, r[idx])

        i0 = np.flatnonzero(pair)
        if i0.size:
            i1 = j[i0]
            b0 = b[i0]
            b1 = b0 + _wrap(b[i1] - b0)
            r0, r1 = r[i0], r[i1]
            lo, hi = np.minimum(b0, b1), np.maximum(b0, b1)
            first = np.ceil(lo / step - 1e-9).astype(np.int64)
            count = np.floor(hi / step + 1e-9).astype(np.int64) - first + 1
            has = count > 0
            if has.any():
                first, count = first[has], count[has]
                b0, b1, r0, r1 = b0[has], b1[has], r0[has], r1[has]
                rep = np.repeat(np.arange(first.size), count)
                k = first[rep] + (np.arange(rep.size) - np.repeat(np.cumsum(count) - count, count))
                span = b1[rep] - b0[rep]
                with np.errstate(invalid="ignore", divide="ignore"):
                    w = np.where(np.abs(span) > 1e-15, (k * step - b0[rep]) / span, 0.0)
                w = np.clip(w, 0.0, 1.0)
                value = np.where(
                    surface[i0][has][rep],
                    r0[rep] + w * (r1[rep] - r0[rep]),
                    np.maximum(r0, r1)[rep],
                )
                np.minimum.at(out, k % n, value)
        return out


# ---------------------------------------------------------------------------------------------
# OpenCR: the sim's odometry as wheel ticks and IMU yaw (pure numerics)


class OdometryWheels:
    """Cumulative wheel angles and IMU yaw that reproduce a given odometry trajectory.

    The driver integrates Δs = r(Δφ_R + Δφ_L)/2 and Δθ (IMU yaw, or r(Δφ_R − Δφ_L)/sep) as
    x += Δs·cos(θ + Δθ/2) (hardware.md §3.6). Fed the odometry poses one by one, this class
    inverts that step: Δθ = wrap(θ₁ − θ₀), Δs = (Δx, Δy)·(cos, sin)(θ₀ + Δθ/2), accumulated into
    a path length s and an unwrapped yaw ψ, and φ_L,R = (s ∓ ψ·sep/2)/r. Cumulative values, so
    sampling fewer states than were made (a slow poller) loses nothing but curvature within the
    skipped interval, and tick rounding never accumulates.
    """

    def __init__(
        self,
        wheel_radius_m: float = BURGER_WHEEL_RADIUS_M,
        wheel_separation_m: float = BURGER_WHEEL_SEPARATION_M,
    ) -> None:
        if not (wheel_radius_m > 0.0 and wheel_separation_m > 0.0):
            raise ValueError("wheel radius and separation must be > 0")
        self.wheel_radius_m = wheel_radius_m
        self.wheel_separation_m = wheel_separation_m
        self.path_m = 0.0
        self.yaw_rad = 0.0
        self._last: Pose | None = None
        self._state = WheelState(0.0, 0.0, 0.0)

    @property
    def state(self) -> WheelState:
        return self._state

    def update(self, pose: Pose, v_mps: float, w_radps: float) -> WheelState:
        """Advance to odometry ``pose = (x_m, y_m, theta_rad)`` with twist ``(v, w)``."""
        if not (all(math.isfinite(c) for c in pose) and math.isfinite(v_mps + w_radps)):
            return self._state  # keep the last good state: never put NaN on the wire
        last = self._last
        self._last = pose
        if last is None:
            self.yaw_rad = pose[2]
        else:
            dth = math.atan2(math.sin(pose[2] - last[2]), math.cos(pose[2] - last[2]))
            mid = last[2] + 0.5 * dth
            dx, dy = pose[0] - last[0], pose[1] - last[1]
            self.path_m += dx * math.cos(mid) + dy * math.sin(mid)
            self.yaw_rad += dth
        r, half = self.wheel_radius_m, 0.5 * self.wheel_separation_m
        self._state = WheelState(
            left_rad=(self.path_m - self.yaw_rad * half) / r,
            right_rad=(self.path_m + self.yaw_rad * half) / r,
            yaw_rad=self.yaw_rad,
            left_radps=(v_mps - w_radps * half) / r,
            right_radps=(v_mps + w_radps * half) / r,
            yaw_rate_radps=w_radps,
        )
        return self._state


class _SimMotion:
    """The OpenCR emulator's motion source backed by one simulated robot."""

    def __init__(self, sim: Simulation, robot_id: int) -> None:
        self._sim = sim
        self._id = robot_id
        p = sim.params
        self.wheels = OdometryWheels(p.wheel_radius_m, p.wheel_separation_m)
        self.last_command = (0.0, 0.0)

    def advance(self, v_mps: float, w_radps: float, dt_s: float) -> WheelState:
        # dt is the emulator's; the sim integrates on its own clock.
        if (v_mps, w_radps) != self.last_command:
            self._sim.set_command(self._id, v_mps, w_radps)
            self.last_command = (v_mps, w_radps)
        odom = self._sim.odometry(self._id)
        return self.wheels.update((odom.x_m, odom.y_m, odom.theta_rad), odom.v_mps, odom.w_radps)


class _HilOpenCR(OpenCREmulator):
    """The OpenCR emulator with the firmware's state in simulated time (see the module doc).

    The control step (table refresh, ``millis``) follows simulated time; the heartbeat watchdog
    keeps the firmware's 500 ms of real time.
    """

    def __init__(self, sim: Simulation, robot_id: int, speedup: float) -> None:
        self._motion = _SimMotion(sim, robot_id)
        super().__init__(
            motion=self._motion,
            control_period_s=max(_CONTROL_STEP_SIM_S / speedup, 0.001),
            name="opencr",
        )
        self._sim = sim

    async def _control_loop(self) -> None:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            next_t += self.control_period_s
            delay_s = next_t - loop.time()
            if delay_s < 0.0:
                next_t = loop.time()  # late: catch up in one step, the sim integrated anyway
            await asyncio.sleep(max(delay_s, 0.0))
            now = loop.time()
            if (
                self.ros2_connected
                and self._last_hb_t is not None
                and now - self._last_hb_t > self.heartbeat_timeout_s
            ):
                self.ros2_connected = False
                self.watchdog_trips += 1
                self.commanded, self._cmd = (0.0, 0.0), (0, 0)
                log.info("HIL OpenCR: heartbeat lost, stopping the robot")
            moving = self.ros2_connected and self.torque_enabled and self.motors_connected
            self.applied = self.commanded if moving else (0.0, 0.0)
            wheels = self.motion.advance(self.applied[0], self.applied[1], self.control_period_s)
            self.millis = int(self._sim.t_s * 1000.0)
            self._publish(wheels, self.millis)
            self._pty.notify()


# ---------------------------------------------------------------------------------------------
# LDS: packets paced by simulated time


class _SimPaced:
    """Pacing for the LDS emulators: packets due by simulated time, never silently dropped.

    Replaces the emulator's real-time streaming loop. A write every ``_LIDAR_TICK_S`` real
    seconds carries the packets due since the last; a stall of more than one revolution skips
    whole revolutions (counted in ``packets_skipped``) so the stream stays current rather than
    replaying the past. The stream starts once the first simulated scan exists (spin-up).
    """

    _robot: _HilScene

    packets_skipped = 0

    async def _serve(self) -> None:
        emu = self._emulator()
        rate = emu.packet_rate_hz
        per_rev = self._packets_per_rev()
        t0: float | None = None
        sent = 0
        while True:
            await asyncio.sleep(_LIDAR_TICK_S)
            scene = self._robot
            if not emu.streaming or not scene.projector.ready:
                t0 = None
                continue
            now = scene.sim.t_s
            if t0 is None:
                t0, sent = now, 0
                continue
            due = int((now - t0) * rate) - sent
            if due > per_rev:
                skip = due - per_rev
                sent += skip
                emu._seq += skip
                self.packets_skipped += skip
                due = per_rev
            if due <= 0:
                continue
            scene.look_from_now()
            chunk = b"".join(emu._packet(emu._seq + i) for i in range(due))
            emu._seq += due
            sent += due
            await emu._write(chunk)
            emu.packets_sent += due
            emu._progress.set()

    def _emulator(self) -> Lds01Emulator | Lds02Emulator:
        raise NotImplementedError

    def _packets_per_rev(self) -> int:
        raise NotImplementedError


class _HilLds01(_SimPaced, Lds01Emulator):
    def __init__(self, scene: _HilScene, link: Path) -> None:
        rate_hz = scene.sim.params.lidar_rate_hz
        # One revolution per simulated scan; the rpm field is what the driver dates by.
        rpm = min(max(60.0 * rate_hz, 1.0), 6000.0)
        Lds01Emulator.__init__(
            self,
            scene.ranges,
            rpm=rpm,
            max_range_m=scene.sim.params.lidar_max_m,
            link=link,
        )
        self._robot = scene

    def _emulator(self) -> Lds01Emulator:
        return self

    def _packets_per_rev(self) -> int:
        return 60


class _HilLds02(_SimPaced, Lds02Emulator):
    def __init__(self, scene: _HilScene, link: Path) -> None:
        Lds02Emulator.__init__(self, scene.ranges, link=link)
        self._robot = scene

    def _emulator(self) -> Lds02Emulator:
        return self

    def _packets_per_rev(self) -> int:
        return max(1, math.ceil(self.packet_rate_hz / (self.speed_dps / 360.0)))


class _HilScene:
    """What the HIL LiDAR sees: the robot's latest sim scan re-projected to its pose now."""

    def __init__(self, sim: Simulation, robot_id: int) -> None:
        self.sim = sim
        self.robot_id = robot_id
        self.projector = ScanReprojector()
        self.late_poses = 0  # scans whose pose was read after the sim had stepped on
        self._view = np.full(sim.params.lidar_beams, np.inf)
        self._step = 2.0 * math.pi / sim.params.lidar_beams

    def take(self, scan: Scan) -> None:
        """A new sim scan; called in the step that made it (the fleet is at the scan's pose)."""
        if abs(self.sim.t_s - scan.stamp_s) > 1e-9:
            self.late_poses += 1  # taken after the sim moved on: the pose is approximate
        self.projector.update(scan, self.sim.true_pose(self.robot_id))

    def look_from_now(self) -> None:
        self._view = self.projector.ranges_from(self.sim.true_pose(self.robot_id))

    def ranges(self, angles_rad: FloatArray) -> FloatArray:
        """RangeSource of the LDS emulators: sensor-frame angles -> ranges (inf: none)."""
        n = self._view.shape[0]
        k = np.rint(np.mod(angles_rad, 2.0 * math.pi) / self._step).astype(np.int64) % n
        out: FloatArray = self._view[k]
        return out


# ---------------------------------------------------------------------------------------------
# Driver settings at a speed-up


@dataclass(frozen=True)
class DriverSettings:
    """Driver settings for devices whose data runs ``speedup`` times faster than real time."""

    pozyx: PozyxSettings
    opencr: OpenCRSettings


def driver_settings(speedup: float) -> DriverSettings:
    """Poll intervals at their simulated-time rates; real-time link timeouts unchanged.

    Pozyx: INT_STATUS polled every 2 ms / speedup (a ranging takes 50 ms / speedup). OpenCR:
    the control block read at 20 Hz of simulated time and a sample counts as fresh for 100 ms of
    simulated time, so the odometry the agent reads is as dense in simulated time as on the
    robot; the heartbeat stays at 100 ms real (the watchdog is real-time, module doc). At
    ``speedup = 1`` these are the drivers' defaults.
    """
    if not (math.isfinite(speedup) and speedup > 0.0):
        raise ConfigError(f"speedup must be a positive finite number, got {speedup!r}")
    return DriverSettings(
        pozyx=PozyxSettings(poll_interval_s=0.002 / speedup),
        opencr=OpenCRSettings(poll_period_s=0.05 / speedup, max_sample_age_s=0.1 / speedup),
    )


# ---------------------------------------------------------------------------------------------
# The robot


class HilRobot:
    """The three emulators of one simulated robot, fed by the simulation (module doc).

    ``async with HilRobot(sim, rid, speedup=10.0) as hil:`` starts them; ``hil.ports`` names
    the ptys (``{"pozyx": ..., "lidar": ..., "opencr": ...}``, ``pty:<link_dir>/<name>``);
    ``await hil.open_devices(stack, clock)`` opens the real drivers on them. ``link_dir``
    defaults to a fresh temporary directory, removed on exit. ``speedup`` is the simulation
    clock's (simulated seconds per real second).
    """

    def __init__(
        self,
        sim: Simulation,
        robot_id: int,
        *,
        speedup: float,
        lidar_model: LidarModel = "lds01",
        link_dir: Path | None = None,
    ) -> None:
        if not sim.has_robot(robot_id):
            raise ConfigError(f"HilRobot: no robot {robot_id} in the simulation {sim.robot_ids}")
        if not (math.isfinite(speedup) and speedup > 0.0):
            raise ConfigError(f"HilRobot: speedup must be positive and finite, got {speedup!r}")
        if lidar_model not in ("lds01", "lds02"):
            raise ConfigError(f"HilRobot: lidar_model must be lds01 or lds02, got {lidar_model!r}")
        if not 0 <= robot_id <= 0xFFFF:
            raise ConfigError(f"HilRobot: robot id {robot_id} is not a Pozyx network id")
        self.sim = sim
        self.robot_id = robot_id
        self.speedup = float(speedup)
        self.lidar_model: LidarModel = lidar_model
        self._given_dir = link_dir
        self.link_dir: Path | None = None
        self.scene = _HilScene(sim, robot_id)
        p = sim.params
        self.pozyx = PozyxEmulator(
            network_id=robot_id,
            range_to=self._range_to,
            range_between=self._range_between,
            ranging_hz=p.uwb_rate_hz * self.speedup,
            airtime_s=0.005 / self.speedup,
            remote_delay_s=0.005 / self.speedup,
        )
        self.opencr: OpenCREmulator = _HilOpenCR(sim, robot_id, self.speedup)
        self.lidar: Lds01Emulator | Lds02Emulator | None = None
        self._stack: AsyncExitStack | None = None
        self._untap: Callable[[], None] = lambda: None
        self._made_dir = False
        self.ports: dict[str, str] = {}

    # -- sources ------------------------------------------------------------------------------

    def _range_to(self, peer_id: int) -> float | None:
        if not self.sim.has_robot(peer_id):
            return None  # nobody answers on that id
        return self.sim.uwb_sample(self.robot_id, peer_id)

    def _range_between(self, a: int, b: int) -> float | None:
        if not (self.sim.has_robot(a) and self.sim.has_robot(b)) or a == b:
            return None
        return self.sim.uwb_sample(a, b)

    def _tap_scans(self) -> None:
        """Take each of the robot's sim scans in the step that makes it, at its true pose.

        The simulation hands a new scan to the robot's SimLidar inside the physics step, while
        the fleet still stands where the scan was taken; wrapping that device's ``deliver``
        (nobody else reads this robot's SimLidar: its agent uses the real drivers) gives the
        exact pose, where a task woken afterwards may find the sim already a step further.
        """
        lidar = self.sim.lidar(self.robot_id)
        original = lidar.deliver

        def deliver(scan: Scan) -> None:
            self.scene.take(scan)
            original(scan)

        lidar.deliver = deliver  # type: ignore[method-assign]
        self._untap = lambda: setattr(lidar, "deliver", original)

    # -- lifetime -----------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        stack = AsyncExitStack()
        try:
            if self._given_dir is None:
                self.link_dir = Path(tempfile.mkdtemp(prefix=f"teamd-hil{self.robot_id}-"))
                self._made_dir = True
            else:
                self.link_dir = Path(self._given_dir)
                self.link_dir.mkdir(parents=True, exist_ok=True)
            link_dir = self.link_dir
            await stack.enter_async_context(self.pozyx)
            await stack.enter_async_context(self.opencr)
            lidar_link = link_dir / "lidar"
            self.lidar = (
                _HilLds01(self.scene, lidar_link)
                if self.lidar_model == "lds01"
                else _HilLds02(self.scene, lidar_link)
            )
            await stack.enter_async_context(self.lidar)
            for name, emu in (("pozyx", self.pozyx), ("opencr", self.opencr)):
                target = emu.stable_port.removeprefix("pty:")
                _symlink(link_dir / name, target)
                stack.callback(_unlink, link_dir / name)
            self.ports = {
                "pozyx": f"pty:{link_dir / 'pozyx'}",
                "lidar": f"pty:{lidar_link}",
                "opencr": f"pty:{link_dir / 'opencr'}",
            }
            self._tap_scans()
            stack.callback(self._untap)
        except BaseException:
            await stack.aclose()
            self._cleanup_dir()
            raise
        self._stack = stack
        log.info("HIL robot %d serving %s", self.robot_id, self.ports)
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        stack, self._stack = self._stack, None
        try:
            if stack is not None:
                await stack.aclose()
        finally:
            self.sim.set_command(self.robot_id, 0.0, 0.0)  # whatever the emulators last had
            self._cleanup_dir()

    def _cleanup_dir(self) -> None:
        if self._made_dir and self.link_dir is not None:
            shutil.rmtree(self.link_dir, ignore_errors=True)
            self._made_dir = False

    # -- the agent's side ---------------------------------------------------------------------

    def driver_settings(self) -> DriverSettings:
        return driver_settings(self.speedup)

    async def open_devices(self, stack: AsyncExitStack, clock: Clock) -> AgentDevices:
        """Open the real drivers (Pozyx, LDS01/LDS02, OpenCR) on ``ports``, stamped on ``clock``.

        They are entered into ``stack``, so they close (the base stopped, torque off) with it.
        """
        if not self.ports:
            raise RuntimeError("HilRobot is not running: use it as `async with` first")
        s = self.driver_settings()
        radio = await stack.enter_async_context(Pozyx(self.ports["pozyx"], s.pozyx, now=clock.now))
        lidar: Lidar = (
            LDS01(self.ports["lidar"], now=clock.now)
            if self.lidar_model == "lds01"
            else LDS02(self.ports["lidar"], now=clock.now)
        )
        lidar = await stack.enter_async_context(lidar)
        base = await stack.enter_async_context(
            OpenCR(self.ports["opencr"], s.opencr, now=clock.now)
        )
        return AgentDevices(radio, lidar, base)

    # -- figures ------------------------------------------------------------------------------

    def status(self) -> dict[str, object]:
        """What the emulators saw: JSON-able, for tests and the server's status file."""
        o = self.opencr
        lidar = self.lidar
        return {
            "robot": self.robot_id,
            "t_s": self.sim.t_s,
            "true_pose": list(self.sim.true_pose(self.robot_id)),
            "pozyx": {
                "rangings": self.pozyx.rangings,
                "commands": self.pozyx.counters.frames,
                "bad_frames": self.pozyx.counters.bad_frames,
            },
            "lidar": {
                "model": self.lidar_model,
                "packets_sent": 0 if lidar is None else lidar.packets_sent,
                "bytes_sent": 0 if lidar is None else lidar.bytes_sent,
                "dropped_bytes": 0 if lidar is None else lidar.dropped_bytes,
                "packets_skipped": 0 if lidar is None else getattr(lidar, "packets_skipped", 0),
                "scans_in": self.scene.projector.updates,
                "late_poses": self.scene.late_poses,
            },
            "opencr": {
                "commanded": list(o.commanded),
                "applied": list(o.applied),
                "torque_enabled": o.torque_enabled,
                "ros2_connected": o.ros2_connected,
                "watchdog_trips": o.watchdog_trips,
                "heartbeat_changes": o.heartbeat_changes,
                "max_heartbeat_gap_s": o.max_heartbeat_gap_s,
                "velocity_writes": o.writes.get(150, 0),
                "millis": o.millis,
            },
            "wall_mono_s": time.monotonic(),
        }


def _symlink(link: Path, target: str) -> None:
    """Point ``link`` at ``target`` atomically (a stale link from an earlier run is replaced)."""
    tmp = link.with_name(link.name + ".new")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, link)


def _unlink(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
