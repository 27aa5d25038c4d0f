"""Simulated Pozyx radio, LDS LiDAR and OpenCR base behind the ``teamd.io.base`` interfaces.

The agent cannot tell these from the hardware drivers: same public methods, same deadlines and
counters (those live in the base classes); only the private hooks differ. The devices hold no
physics: they ask the :class:`~teamd.sim.simulation.Simulation` that made them (through the
small :class:`SimBackend` protocol), and every reading is stamped with simulated time.

Sensor models (pure functions, tested on their own):

- :func:`uwb_sample`: the paper's eq. (1), ``d = d_true + N(0, σ)`` with line of sight and no
  reading otherwise; optionally (``uwb_nlos``) a reading through walls with a positive bias
  ``U(lo, hi)``, as real UWB shows (baselines.md §6); no reading beyond ``uwb_max_range_m``.
- :func:`disc_hits`: ranges along rays to round robot bodies, so other robots appear in scans.
"""

from __future__ import annotations

import asyncio
import math
from typing import Protocol

import numpy as np
import numpy.typing as npt

from teamd.io.base import Battery, Lidar, MotorBase, Odometry, RangingRadio, Scan, UwbSettings
from teamd.sim.robot import SimParams

__all__ = [
    "LatestScan",
    "SimBackend",
    "SimBase",
    "SimLidar",
    "SimRadio",
    "disc_hits",
    "uwb_sample",
]

FloatArray = npt.NDArray[np.float64]

# Pozyx defaults (hardware.md §1.9): channel 5, 110 kbit/s, PRF 64 MHz, plen 1024, 11.5 dB.
SIM_UWB_SETTINGS = UwbSettings(channel=5, bitrate=0, prf=2, plen=0x08, gain_db=11.5)


class SimBackend(Protocol):
    """What the simulated devices need from the simulation."""

    @property
    def t_s(self) -> float: ...

    async def wait_until(self, t_s: float) -> None: ...

    def uwb_sample(self, robot_id: int, peer_id: int) -> float | None: ...

    def has_robot(self, robot_id: int) -> bool: ...

    def set_command(self, robot_id: int, v_mps: float, w_radps: float) -> None: ...

    def odometry(self, robot_id: int) -> Odometry: ...


def uwb_sample(
    d_true_m: float, line_of_sight: bool, params: SimParams, rng: np.random.Generator
) -> float | None:
    """One raw two-way range in metres, or None for no reading (paper eq. (1) + NLOS option)."""
    if not math.isfinite(d_true_m) or d_true_m > params.uwb_max_range_m:
        return None
    if line_of_sight:
        return d_true_m + params.uwb_los_bias_m + params.uwb_sigma_m * float(rng.standard_normal())
    if not params.uwb_nlos:
        return None
    lo, hi = params.uwb_nlos_bias_m
    bias = float(rng.uniform(lo, hi))
    return (
        d_true_m + params.uwb_los_bias_m + bias + params.uwb_sigma_m * float(rng.standard_normal())
    )


def disc_hits(
    poses: FloatArray,
    pair_scanner: npt.NDArray[np.intp],
    pair_centres_xy: FloatArray,
    radius_m: float,
    n_beams: int,
) -> FloatArray:
    """Ranges (m, n_beams) from LiDARs at ``poses`` (m, 3) to round bodies; ``inf`` = no hit.

    The LiDAR's beams are ``i · 2π/n_beams`` in the robot frame (as :class:`Simulation` makes
    them). Pair ``k`` says that scanner ``pair_scanner[k]`` can see a disc of ``radius_m`` at
    ``pair_centres_xy[k]``. Only the beams inside the angle the disc subtends,
    ``±asin(R/d)`` around its bearing, are intersected, so the cost grows with the number of
    pairs, not with pairs × beams. A disc that contains the scanner is ignored. Ray
    ``o + t·u`` meets ``|x − c| = R`` at ``t = p − sqrt(R² − (|c − o|² − p²))``,
    ``p = (c − o)·u``.
    """
    m = poses.shape[0]
    out = np.full((m, n_beams), np.inf)
    if pair_scanner.size == 0:
        return out
    step = 2.0 * math.pi / n_beams
    o = poses[pair_scanner]
    rel = pair_centres_xy - o[:, :2]
    d2 = rel[:, 0] ** 2 + rel[:, 1] ** 2
    outside = d2 > radius_m * radius_m
    rel, d2, o, scanner = rel[outside], d2[outside], o[outside], pair_scanner[outside]
    if scanner.size == 0:
        return out
    bearing = np.arctan2(rel[:, 1], rel[:, 0]) - o[:, 2]  # robot frame, unwrapped
    half = np.arcsin(np.minimum(radius_m / np.sqrt(d2), 1.0))
    first = np.ceil((bearing - half) / step).astype(np.intp)
    count = np.floor((bearing + half) / step).astype(np.intp) - first + 1
    # Near discs span many beams, far ones few: padding every pair to the widest would waste
    # most of the work, so pairs go in groups of similar width.
    lo = 0
    for hi in (8, 24, n_beams + 2):
        sel = np.flatnonzero((count > lo) & (count <= hi))
        lo = hi
        if sel.size == 0:
            continue
        width = int(count[sel].max())
        beam = first[sel, None] + np.arange(width)[None, :]  # unwrapped beam numbers
        # p = d·cos(bearing − beam angle); with δ0 = bearing − first·step that is
        # d·(cos δ0 cos jΔ + sin δ0 sin jΔ), so no trigonometry on the (pairs, width) grid.
        delta0 = bearing[sel] - first[sel] * step
        d = np.sqrt(d2[sel])
        j_step = np.arange(width) * step
        p = (d * np.cos(delta0))[:, None] * np.cos(j_step)[None, :] + (d * np.sin(delta0))[
            :, None
        ] * np.sin(j_step)[None, :]
        disc = radius_m * radius_m - (d2[sel, None] - p * p)
        ok = (np.arange(width)[None, :] < count[sel, None]) & (disc >= 0.0)
        t = p - np.sqrt(np.where(ok, disc, 0.0))
        ok &= t > 0.0
        flat = scanner[sel, None] * n_beams + beam % n_beams
        np.minimum.at(out.reshape(-1), flat[ok], t[ok])
    return out


class LatestScan:
    """A one-slot queue of scans: a new scan replaces one nobody read ("latest wins").

    Readers want the freshest revolution, never a backlog; each replaced scan is counted.
    """

    def __init__(self) -> None:
        self._scan: Scan | None = None
        self._ready = asyncio.Event()
        self.dropped = 0

    def put(self, scan: Scan) -> bool:
        """Store ``scan``; True when it replaced an unread one."""
        replaced = self._scan is not None
        if replaced:
            self.dropped += 1
        self._scan = scan
        self._ready.set()
        return replaced

    async def get(self) -> Scan:
        while self._scan is None:
            self._ready.clear()
            await self._ready.wait()
        scan = self._scan
        self._scan = None
        self._ready.clear()
        return scan


class SimRadio(RangingRadio):
    """A simulated Pozyx: ``samples`` ranges at ``uwb_rate_hz``, taken as simulated time passes."""

    def __init__(self, sim: SimBackend, robot_id: int, params: SimParams) -> None:
        super().__init__(now=lambda: sim.t_s)
        self._sim = sim
        self._id = robot_id
        self._period_s = 1.0 / params.uwb_rate_hz

    @property
    def own_id(self) -> int:
        return self._id

    async def _read_settings(self) -> UwbSettings:
        return SIM_UWB_SETTINGS

    async def _range_samples(self, peer_id: int, samples: int) -> list[tuple[float, float]]:
        if not self._sim.has_robot(peer_id):
            return []  # nobody answers on that id, as with a real radio
        t0 = self._sim.t_s
        out: list[tuple[float, float]] = []
        for k in range(samples):
            # Each exchange takes one ranging period; it sees the poses at its own time.
            await self._sim.wait_until(t0 + (k + 1) * self._period_s)
            r = self._sim.uwb_sample(self._id, peer_id)
            self.counters.frames += 1
            if r is not None:
                out.append((r, self._sim.t_s))
        return out


class SimLidar(Lidar):
    """A simulated LDS-01: scans made by the simulation's physics step, latest wins."""

    def __init__(self, sim: SimBackend, robot_id: int) -> None:
        super().__init__(now=lambda: sim.t_s)
        self.robot_id = robot_id
        self._slot = LatestScan()

    def deliver(self, scan: Scan) -> None:
        """Called by the simulation for each new revolution; unread ones are dropped (counted)."""
        if not self.is_open:
            return
        self.counters.frames += 1
        if self._slot.put(scan):
            self.counters.dropped += 1

    async def _read_scan(self) -> Scan:
        return await self._slot.get()


class SimBase(MotorBase):
    """A simulated OpenCR base: commands go to the physics, odometry comes back from it."""

    def __init__(self, sim: SimBackend, robot_id: int, params: SimParams) -> None:
        super().__init__(now=lambda: sim.t_s)
        self._sim = sim
        self.robot_id = robot_id
        self.max_v_mps = params.max_v_mps
        self.max_w_radps = params.max_w_radps

    async def _set_velocity(self, v_mps: float, w_radps: float) -> None:
        self._sim.set_command(self.robot_id, v_mps, w_radps)

    async def _read_odometry(self) -> Odometry:
        self.counters.frames += 1
        return self._sim.odometry(self.robot_id)

    async def _read_battery(self) -> Battery:
        # The simulation does not drain batteries: a full 3-cell LiPo (hardware.md §3.6).
        return Battery(voltage_v=12.4, percent=100.0)

    async def _close(self) -> None:
        self._sim.set_command(self.robot_id, 0.0, 0.0)
