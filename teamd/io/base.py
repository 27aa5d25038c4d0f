"""One small interface per device kind: ranging radio, LiDAR, motor base.

Hardware drivers (``teamd.io.pozyx``, ``teamd.io.lds``, ``teamd.io.opencr``) and the simulated
devices (``teamd.sim.devices``) fill the private hooks; the agent only calls the public methods,
so it never knows which it is talking to. Public methods own deadlines, validation and counters
(the python-can ``BusABC.recv`` over ``_recv_internal`` pattern).

Every device is an async context manager: ``async with Driver(port) as dev: ...``. Leaving, even
on error, calls ``_close`` (a motor base commands zero velocity there).

Units: metres, radians, seconds; angles counter-clockwise; poses in the device's own odometry
frame unless a name says otherwise.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import numpy as np
import numpy.typing as npt

from teamd.errors import DeviceError, DeviceTimeout

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass
class DeviceCounters:
    """What a device saw; drivers increment, status reports read."""

    frames: int = 0
    bad_frames: int = 0
    resyncs: int = 0
    timeouts: int = 0
    disconnects: int = 0
    reconnects: int = 0
    dropped: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass(frozen=True, slots=True)
class RangeReading:
    """One averaged UWB two-way-ranging result to a peer (paper: UWBRange, 10 samples)."""

    peer_id: int
    mean_m: float
    spread_m: float
    n_samples: int
    stamp_s: float
    # the mean instant of the samples averaged: a moving robot's mean range is its range then
    # (the end of the burst is 0.5 s later, the middle of the call a period early)
    mid_s: float


@dataclass(frozen=True, slots=True)
class Scan:
    """One 360° LiDAR revolution.

    ``angles_rad`` (n,) counter-clockwise in the sensor frame, ``ranges_m`` (n,) with NaN or inf
    where there is no return, ``intensities`` (n,), ``stamp_s`` the time of the scan's middle.
    """

    angles_rad: FloatArray
    ranges_m: FloatArray
    intensities: FloatArray
    stamp_s: float
    max_range_m: float = 3.5
    min_range_m: float = 0.12


@dataclass(frozen=True, slots=True)
class Odometry:
    """Wheel odometry pose and twist in the base's own odometry frame."""

    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    w_radps: float
    stamp_s: float


@dataclass(frozen=True, slots=True)
class Battery:
    voltage_v: float
    percent: float


@dataclass(frozen=True, slots=True)
class UwbSettings:
    """The radio settings that must match across a team (Pozyx register 0x1C..)."""

    channel: int
    bitrate: int
    prf: int
    plen: int
    gain_db: float

    def describe(self) -> str:
        return (
            f"channel={self.channel} bitrate={self.bitrate} prf={self.prf} "
            f"plen=0x{self.plen:02x} gain={self.gain_db:.1f}dB"
        )


class Device(abc.ABC):  # noqa: B024 - a base for the device kinds below
    """Base of every device: async context manager lifetime, counters and a time source.

    ``now`` returns the time that stamps readings; the agent passes its clock's ``now`` so that
    scans, ranges and odometry share one time base (the paper's 100 ms synchronisation test
    compares them). It defaults to ``time.monotonic``.
    """

    def __init__(self, *, now: Callable[[], float] | None = None) -> None:
        self.counters = DeviceCounters()
        self._opened = False
        self._now: Callable[[], float] = now if now is not None else time.monotonic

    def now_s(self) -> float:
        return self._now()

    async def __aenter__(self) -> Self:
        await self._open()
        self._opened = True
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._opened = False
        if exc is not None:
            log.info("closing %s after %s: %s", type(self).__name__, type(exc).__name__, exc)
        await self._close()

    @property
    def is_open(self) -> bool:
        return self._opened

    async def _open(self) -> None:  # noqa: B027 - optional hook
        """Open the port and check the device; raise DeviceError on failure."""

    async def _close(self) -> None:  # noqa: B027 - optional hook
        """Make the device safe and release the port. Must not raise."""

    def _count_timeout(self, what: str, timeout_s: float) -> DeviceTimeout:
        self.counters.timeouts += 1
        return DeviceTimeout(f"{type(self).__name__}: {what} timed out after {timeout_s:.3f} s")


class RangingRadio(Device):
    """A UWB radio doing two-way ranging to peers identified by integer ids."""

    @property
    @abc.abstractmethod
    def own_id(self) -> int:
        """This radio's network id."""

    @abc.abstractmethod
    async def _range_samples(self, peer_id: int, samples: int) -> list[tuple[float, float]]:
        """Take up to ``samples`` raw two-way ranges to ``peer_id``: (metres, ``now_s()`` when
        the exchange completed).

        Failed individual attempts are simply missing from the list; an unreachable peer gives [].
        """

    async def _read_settings(self) -> UwbSettings:
        raise DeviceError(f"{type(self).__name__} cannot report UWB settings")

    async def settings(self) -> UwbSettings:
        return await self._read_settings()

    async def range(
        self, peer_id: int, samples: int = 10, timeout_s: float | None = 5.0
    ) -> RangeReading | None:
        """Averaged range to ``peer_id`` (trimmed mean and spread), or None for no reading.

        A timeout, a device failure or a peer that never answered is "no reading": the agent
        then has one anchor fewer, never a crash.
        """
        from teamd.localize import average_ranges  # pure numerics; io depends on core

        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        if peer_id == self.own_id:
            raise ValueError(f"cannot range to own id {peer_id}")
        try:
            async with asyncio.timeout(timeout_s):
                raw_m = await self._range_samples(peer_id, samples)
        except TimeoutError:
            self.counters.timeouts += 1
            log.debug("range to %d timed out", peer_id)
            return None
        except DeviceError as exc:
            log.debug("range to %d failed: %s", peer_id, exc)
            return None
        good = [(r, t) for r, t in raw_m if math.isfinite(r) and r >= 0.0 and math.isfinite(t)]
        self.counters.dropped += len(raw_m) - len(good)
        if not good:
            return None
        mean_m, spread_m = average_ranges(np.asarray([r for r, _ in good], dtype=np.float64))
        mid_s = math.fsum(t for _, t in good) / len(good)
        return RangeReading(peer_id, float(mean_m), float(spread_m), len(good), self.now_s(), mid_s)

    async def range_many(
        self, peer_ids: list[int], samples: int = 10, timeout_s: float | None = 5.0
    ) -> dict[int, RangeReading | None]:
        """Range to each peer in turn (one radio, so sequential), as the paper's UWBRange."""
        return {pid: await self.range(pid, samples, timeout_s) for pid in peer_ids}


class Lidar(Device):
    """A 360° scanning LiDAR."""

    @abc.abstractmethod
    async def _read_scan(self) -> Scan:
        """Wait for and return the next complete revolution."""

    async def read_scan(self, timeout_s: float | None = 2.0) -> Scan:
        try:
            async with asyncio.timeout(timeout_s):
                scan = await self._read_scan()
        except TimeoutError as exc:
            raise self._count_timeout("read_scan", timeout_s or 0.0) from exc
        n = scan.angles_rad.shape[0]
        if scan.ranges_m.shape != (n,) or scan.intensities.shape != (n,):
            raise DeviceError(
                f"{type(self).__name__}: scan arrays disagree in shape: angles {n}, "
                f"ranges {scan.ranges_m.shape}, intensities {scan.intensities.shape}"
            )
        return scan


class MotorBase(Device):
    """A differential-drive base with wheel odometry, IMU yaw and a battery."""

    max_v_mps: float = 0.22
    max_w_radps: float = 2.84

    @abc.abstractmethod
    async def _set_velocity(self, v_mps: float, w_radps: float) -> None: ...

    @abc.abstractmethod
    async def _read_odometry(self) -> Odometry: ...

    async def _read_imu_yaw(self) -> float:
        return (await self._read_odometry()).theta_rad

    async def _read_battery(self) -> Battery:
        raise DeviceError(f"{type(self).__name__} has no battery reading")

    async def set_velocity(self, v_mps: float, w_radps: float) -> None:
        """Command a twist, clamped to the base's limits. NaN or inf is rejected."""
        if not (math.isfinite(v_mps) and math.isfinite(w_radps)):
            raise ValueError(f"velocity must be finite, got v={v_mps} w={w_radps}")
        v = min(max(v_mps, -self.max_v_mps), self.max_v_mps)
        w = min(max(w_radps, -self.max_w_radps), self.max_w_radps)
        await self._set_velocity(v, w)

    async def stop(self) -> None:
        await self._set_velocity(0.0, 0.0)

    async def read_odometry(self, timeout_s: float | None = 1.0) -> Odometry:
        try:
            async with asyncio.timeout(timeout_s):
                return await self._read_odometry()
        except TimeoutError as exc:
            raise self._count_timeout("read_odometry", timeout_s or 0.0) from exc

    async def read_imu_yaw(self, timeout_s: float | None = 1.0) -> float:
        try:
            async with asyncio.timeout(timeout_s):
                return await self._read_imu_yaw()
        except TimeoutError as exc:
            raise self._count_timeout("read_imu_yaw", timeout_s or 0.0) from exc

    async def read_battery(self, timeout_s: float | None = 1.0) -> Battery:
        try:
            async with asyncio.timeout(timeout_s):
                return await self._read_battery()
        except TimeoutError as exc:
            raise self._count_timeout("read_battery", timeout_s or 0.0) from exc
