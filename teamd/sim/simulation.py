"""The simulation loop: N robots in a world, their devices, and the sensor log.

:class:`Simulation` owns the fleet's physics (:mod:`teamd.sim.robot`) and makes the sensor data
(:mod:`teamd.sim.devices`). :meth:`Simulation.step` is deterministic: the same world, params and
seed give the same poses, scans, odometry and ranges, bit for bit, whatever the agents do
between steps with the same commands. :meth:`Simulation.run` only calls ``step`` to keep up with
a :class:`~teamd.tdma_clock.Clock` (a scaled clock runs a 25-minute mission in a fraction of
that).

Randomness: one numpy Generator per robot per sensor (odometry, LiDAR, UWB, systematic errors),
each seeded by ``SeedSequence(seed, spawn_key=(robot_id, sensor))`` -- the key that
``SeedSequence.spawn`` would give, here tied to the robot's id rather than its position, so one
robot's readings depend neither on the order in which agents call devices nor on the team size.

LiDAR scans are made only at ``lidar_rate_hz`` per robot, all robots due at a step in one batched
raycast (``lidar_stagger=True`` spreads the robots' revolutions over the period instead). A
scan's noiseless ranges are reused when neither the scanner nor any robot within LiDAR reach
has moved since its last scan, and walls are recast only when the scanner itself moved
(standing robots: most of a TDMA mission); only the noise is new.

:func:`run_standalone` is the simulator alone: robots driven by :func:`teamd.drive.drive_commands`
under the TDMA schedule, no agents, no localisation (benchmarks and tests).
"""

from __future__ import annotations

import asyncio
import heapq
import logging
import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
import numpy.typing as npt

from teamd.errors import ConfigError
from teamd.io.base import Odometry, Scan
from teamd.sim.devices import SimBase, SimLidar, SimRadio, disc_hits, uwb_sample
from teamd.sim.logs import SensorLog, SensorRecorder
from teamd.sim.robot import FleetState, SimParams, draw_per_robot
from teamd.sim.world import RobotStart, World

if TYPE_CHECKING:
    from teamd.drive import DriveParams
    from teamd.tdma_clock import Clock

__all__ = ["SimParams", "Simulation", "drive_standalone", "run_standalone"]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

_EPS_S = 1e-9
# Sensor numbers in the seed key (robot_id, sensor); fixed forever so logs stay reproducible.
_ODOM, _LIDAR, _UWB, _SYSTEMATIC = 0, 1, 2, 3
# Catching up with the clock, yield to the agents at least this often (wall seconds).
_YIELD_EVERY_S = 0.02
_LOS_CACHE_MAX = 4096
# Scans' worth of LiDAR noise drawn per generator call.
_NOISE_BLOCK = 32


def _rng(seed: int, robot_id: int, sensor: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(robot_id, sensor)))


class Simulation:
    """Robots of ``world.scenario`` (the first ``n_robots``) with simulated devices.

    Attributes:
        t_s: simulated time (starts at 0).
        robot_ids: ids of the simulated robots, in scenario order.
        params: the :class:`SimParams` in force.
        log: the :class:`SensorLog` recorded so far (empty streams with ``record=False``).
    """

    def __init__(
        self,
        world: World,
        params: SimParams | None = None,
        *,
        seed: int = 0,
        n_robots: int | None = None,
        record: bool = True,
        lidar_stagger: bool = False,
    ) -> None:
        p = params if params is not None else SimParams()
        if seed < 0:
            raise ConfigError(f"Simulation: seed must be >= 0, got {seed}")
        starts: Sequence[RobotStart] = world.scenario.robots
        if n_robots is not None:
            if n_robots < 1:
                raise ConfigError(f"Simulation: n_robots must be >= 1, got {n_robots}")
            if n_robots > len(starts):
                raise ConfigError(
                    f"Simulation: world {world.name!r} has {len(starts)} robot starts, asked for "
                    f"{n_robots}; load it with load_world(..., n_robots={n_robots})"
                )
            starts = starts[:n_robots]
        if not starts:
            raise ConfigError(f"Simulation: world {world.name!r} has no robots")
        self.world = world
        self.params = p
        self.seed = seed
        self.starts: tuple[RobotStart, ...] = tuple(starts)
        self.robot_ids: list[int] = [r.robot_id for r in starts]
        self._index = {rid: k for k, rid in enumerate(self.robot_ids)}
        if len(self._index) != len(self.robot_ids):
            raise ConfigError(f"Simulation: duplicate robot ids in {self.robot_ids}")
        self.t_s = 0.0
        self.steps = 0
        self.busy_s = 0.0  # wall seconds spent in step(): the simulator's own cost
        # Time is base + k·dt rather than a running sum, so 50 steps of 0.02 s end at exactly
        # 1.0 s and the clock's wake-ups line up with the steps.
        self._t_base_s = 0.0
        self._k_since_base = 0
        self._dt_base_s = p.physics_dt_s
        n = len(self.robot_ids)

        start_poses = np.array([(r.x_m, r.y_m, r.theta_rad) for r in starts], dtype=np.float64)
        sys_rngs = [_rng(seed, rid, _SYSTEMATIC) for rid in self.robot_ids]
        wheel_scale = draw_per_robot(
            self.robot_ids,
            p.wheel_scale_error,
            p.wheel_scale_error_sigma,
            p.wheel_scale_error_per_robot,
            sys_rngs,
        )
        gyro_bias = draw_per_robot(
            self.robot_ids,
            p.gyro_bias_radps,
            p.gyro_bias_sigma_radps,
            p.gyro_bias_per_robot,
            sys_rngs,
        )
        self.fleet = FleetState(
            p,
            self.robot_ids,
            start_poses,
            world,
            [_rng(seed, rid, _ODOM) for rid in self.robot_ids],
            wheel_scale,
            gyro_bias,
        )
        self._lidar_rngs = [_rng(seed, rid, _LIDAR) for rid in self.robot_ids]
        self._uwb_rngs = [_rng(seed, rid, _UWB) for rid in self.robot_ids]

        # The same expression the log reader uses, so beam angles round-trip bit for bit.
        beams = np.arange(p.lidar_beams, dtype=np.float64) * (2.0 * math.pi / p.lidar_beams)
        beams.setflags(write=False)
        self.beam_angles_rad = beams
        self._scan_period_s = 1.0 / p.lidar_rate_hz
        phase = np.arange(n) / n if lidar_stagger else np.zeros(n)
        # The first revolution completes one period in (LDS-01: 5 Hz, so at 0.2 s).
        self._next_scan_s = (phase + 1.0) * self._scan_period_s
        self._wall_cache = np.full((n, p.lidar_beams), np.inf)
        self._true_cache = np.full((n, p.lidar_beams), np.inf)
        self._noise_block = [np.empty((0, p.lidar_beams)) for _ in range(n)]
        self._noise_at = [_NOISE_BLOCK] * n
        self._seen_poses = np.full((n, n, 3), np.nan)
        self.latest_scans: list[Scan | None] = [None] * n
        self.scans_made = 0
        self.rays_cast = 0

        self._odom_period_s = 1.0 / p.log_odom_rate_hz
        self._next_odom_log_s = 0.0
        self._record = record
        self.recorder = SensorRecorder(
            self.robot_ids,
            start_poses,
            beams,
            {
                "world": world.name,
                "world_seed": world.seed,
                "seed": seed,
                "params": p.model_dump(mode="json"),
                "lidar_min_m": p.lidar_min_m,
                "lidar_max_m": p.lidar_max_m,
                "wheel_scale_error": {
                    str(r): float(v) for r, v in zip(self.robot_ids, wheel_scale, strict=True)
                },
                "gyro_bias_radps": {
                    str(r): float(v) for r, v in zip(self.robot_ids, gyro_bias, strict=True)
                },
            },
        )

        self._waiters: list[tuple[float, int, asyncio.Future[None]]] = []
        self._waiter_seq = 0
        self._los_cache: dict[tuple[float, float, float, float], bool] = {}
        self.lag_warnings = 0

        self._radios = {rid: SimRadio(self, rid, p) for rid in self.robot_ids}
        self._lidars = {rid: SimLidar(self, rid) for rid in self.robot_ids}
        self._bases = {rid: SimBase(self, rid, p) for rid in self.robot_ids}
        if record:
            self._log_odometry()

    # --- devices ------------------------------------------------------------------------------

    def _known(self, robot_id: int) -> int:
        try:
            return self._index[robot_id]
        except KeyError:
            raise ConfigError(
                f"no robot {robot_id} in this simulation (robots: {self.robot_ids})"
            ) from None

    def radio(self, robot_id: int) -> SimRadio:
        """The robot's UWB radio (one device per robot; use it as ``async with``)."""
        self._known(robot_id)
        return self._radios[robot_id]

    def lidar(self, robot_id: int) -> SimLidar:
        """The robot's LiDAR: scans made by :meth:`step`, latest wins while it is open."""
        self._known(robot_id)
        return self._lidars[robot_id]

    def base(self, robot_id: int) -> SimBase:
        """The robot's motor base: commands to the physics, noisy drifting odometry back."""
        self._known(robot_id)
        return self._bases[robot_id]

    # --- the SimBackend the devices use ---------------------------------------------------------

    def has_robot(self, robot_id: int) -> bool:
        return robot_id in self._index

    def set_command(self, robot_id: int, v_mps: float, w_radps: float) -> None:
        if not (math.isfinite(v_mps) and math.isfinite(w_radps)):
            raise ValueError(f"velocity must be finite, got v={v_mps} w={w_radps}")
        self.fleet.set_command(self._known(robot_id), v_mps, w_radps)

    def odometry(self, robot_id: int) -> Odometry:
        k = self._known(robot_id)
        f = self.fleet
        x, y, th = f.odom[k]
        return Odometry(
            float(x), float(y), float(th), float(f.odom_v[k]), float(f.odom_w[k]), self.t_s
        )

    def true_pose(self, robot_id: int) -> tuple[float, float, float]:
        """The robot's true pose ``(x_m, y_m, theta_rad)`` in the world frame."""
        x, y, th = self.fleet.pose[self._known(robot_id)]
        return float(x), float(y), float(th)

    def true_poses(self) -> FloatArray:
        """All true poses (n, 3), in ``robot_ids`` order (a copy)."""
        return self.fleet.pose.copy()

    def latest_scan(self, robot_id: int) -> Scan | None:
        return self.latest_scans[self._known(robot_id)]

    def uwb_sample(self, robot_id: int, peer_id: int) -> float | None:
        """One raw range from ``robot_id`` to ``peer_id`` now, recorded in the log."""
        i, j = self._known(robot_id), self._known(peer_id)
        p = self.fleet.pose
        px, py, qx, qy = float(p[i, 0]), float(p[i, 1]), float(p[j, 0]), float(p[j, 1])
        d_m = math.hypot(qx - px, qy - py)
        los = False if d_m > self.params.uwb_max_range_m else self._line_of_sight(px, py, qx, qy)
        r = uwb_sample(d_m, los, self.params, self._uwb_rngs[i])
        if self._record:
            self.recorder.add_range(self.t_s, robot_id, peer_id, r, d_m, los)
        return r

    def _line_of_sight(self, px: float, py: float, qx: float, qy: float) -> bool:
        # Anchors stand still, so most queries repeat exactly; the cast costs far more.
        key = (px, py, qx, qy) if (px, py) <= (qx, qy) else (qx, qy, px, py)
        hit = self._los_cache.get(key)
        if hit is None:
            if len(self._los_cache) >= _LOS_CACHE_MAX:
                self._los_cache.clear()
            hit = self.world.line_of_sight((px, py), (qx, qy))
            self._los_cache[key] = hit
        return hit

    async def wait_until(self, t_s: float) -> None:
        """Return once simulated time has reached ``t_s`` (a device waiting on the physics)."""
        if self.t_s >= t_s - _EPS_S:
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._waiters, (t_s, self._waiter_seq, fut))
        self._waiter_seq += 1
        await fut

    # --- stepping -------------------------------------------------------------------------------

    def step(self, dt_s: float | None = None) -> None:
        """Advance physics by ``dt_s`` (default ``physics_dt_s``) and make the sensor data due."""
        dt = self.params.physics_dt_s if dt_s is None else dt_s
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"step: dt_s must be finite and > 0, got {dt_s}")
        wall0 = time.perf_counter()
        self.fleet.step(dt)
        self.steps += 1
        if dt != self._dt_base_s:
            self._t_base_s, self._k_since_base, self._dt_base_s = self.t_s, 0, dt
        self._k_since_base += 1
        self.t_s = self._t_base_s + self._k_since_base * dt
        if self._record:
            self.recorder.collisions = self.fleet.collisions
            if self.t_s >= self._next_odom_log_s - _EPS_S:
                self._log_odometry()
        due = np.flatnonzero(self._next_scan_s <= self.t_s + _EPS_S)
        if due.size:
            self._make_scans(due)
        while self._waiters and self._waiters[0][0] <= self.t_s + _EPS_S:
            _, _, fut = heapq.heappop(self._waiters)
            if not fut.done():
                fut.set_result(None)
        self.busy_s += time.perf_counter() - wall0

    def _log_odometry(self) -> None:
        f = self.fleet
        self.recorder.add_odometry(self.t_s, f.odom, np.column_stack((f.odom_v, f.odom_w)), f.pose)
        self._next_odom_log_s += self._odom_period_s
        if self._next_odom_log_s <= self.t_s:
            self._next_odom_log_s = self.t_s + self._odom_period_s

    def _make_scans(self, idx: npt.NDArray[np.intp]) -> None:
        p = self.params
        f = self.fleet
        poses = f.pose[idx]
        true_m = self._true_ranges(idx, poses)
        noise = self._lidar_noise(idx)
        measured = true_m + p.lidar_sigma_m * noise
        no_return = ~np.isfinite(true_m) | (measured > p.lidar_max_m) | (measured < p.lidar_min_m)
        measured[no_return] = np.inf
        t = self.t_s
        for row, k in enumerate(idx):
            ranges = measured[row]
            scan = Scan(
                angles_rad=self.beam_angles_rad,
                ranges_m=ranges,
                intensities=np.where(no_return[row], 0.0, 1.0),
                stamp_s=t,
                max_range_m=p.lidar_max_m,
                min_range_m=p.lidar_min_m,
            )
            self.latest_scans[k] = scan
            self._lidars[self.robot_ids[k]].deliver(scan)
        self.scans_made += idx.size
        if self._record:
            self.recorder.add_scans(t, idx, measured.astype(np.float32), f.odom[idx], poses)
        self._next_scan_s[idx] += self._scan_period_s
        late = self._next_scan_s[idx] <= t + _EPS_S
        if late.any():
            self._next_scan_s[idx[late]] = t + self._scan_period_s

    def _lidar_noise(self, idx: npt.NDArray[np.intp]) -> FloatArray:
        """Standard-normal noise (m, n) for the scanners ``idx``, each from its own stream.

        Drawn in blocks of scans per robot: one generator call per scan costs more than the
        scan's arithmetic.
        """
        n = self.params.lidar_beams
        out = np.empty((idx.size, n))
        for row, k in enumerate(idx):
            at = self._noise_at[k]
            if at >= _NOISE_BLOCK:
                self._noise_block[k] = self._lidar_rngs[k].standard_normal((_NOISE_BLOCK, n))
                at = 0
            out[row] = self._noise_block[k][at]
            self._noise_at[k] = at + 1
        return out

    def _true_ranges(self, idx: npt.NDArray[np.intp], poses: FloatArray) -> FloatArray:
        """Noiseless ranges (m, n) of the scanners ``idx``: walls and the other robots' bodies.

        Reused from the scanner's previous scan when neither it nor any robot within LiDAR
        reach (then or now) has moved; walls are recast only when the scanner itself moved.
        """
        p = self.params
        everyone = self.fleet.pose
        reach = p.lidar_max_m + p.robot_radius_m
        rows = np.arange(idx.size)
        seen = self._seen_poses[idx]  # (m, n, 3): everyone's poses at the cached scan
        moved = np.any(seen != everyone[None, :, :], axis=2)  # NaN (never) counts as moved
        d_now = np.hypot(
            everyone[None, :, 0] - poses[:, None, 0], everyone[None, :, 1] - poses[:, None, 1]
        )
        d_then = np.hypot(
            seen[:, :, 0] - seen[rows, idx, 0][:, None], seen[:, :, 1] - seen[rows, idx, 1][:, None]
        )
        near = (d_now < reach) | (d_then < reach)
        near[rows, idx] = True
        stale = (moved & near).any(axis=1)
        if stale.any():
            own = moved[rows, idx] & stale
            if own.any():
                who = idx[own]
                angles = poses[own, 2:3] + self.beam_angles_rad[None, :]
                walls = self.world.raycast_many(poses[own, 0], poses[own, 1], angles, p.lidar_max_m)
                self._wall_cache[who] = walls
                self.rays_cast += walls.size
            who = idx[stale]
            true_m = self._wall_cache[who]
            if self.fleet.n > 1:
                d = d_now[stale]
                d[np.arange(who.size), who] = np.inf  # not itself
                scanner, other = np.nonzero(d < reach)
                bodies = disc_hits(
                    poses[stale], scanner, everyone[other, :2], p.robot_radius_m, p.lidar_beams
                )
                true_m = np.minimum(true_m, bodies)
            self._true_cache[who] = true_m
            self._seen_poses[who] = everyone[None, :, :]
        out: FloatArray = self._true_cache[idx]
        return out

    # --- real time ------------------------------------------------------------------------------

    async def run(self, clock: Clock, stop: asyncio.Event | None = None) -> None:
        """Step to keep up with ``clock.now()`` until ``stop`` is set (or the task is cancelled).

        Checks ``stop`` once per physics step of simulated time. When the machine cannot keep
        up, steps run back to back (yielding to the agents every few milliseconds) and a
        warning says how far behind the simulation is.
        """
        dt = self.params.physics_dt_s
        while stop is None or not stop.is_set():
            target = clock.now()
            burst_end = time.monotonic() + _YIELD_EVERY_S
            while self._next_t_s(dt) <= target + _EPS_S:
                self.step()
                if time.monotonic() > burst_end:
                    await asyncio.sleep(0)
                    burst_end = time.monotonic() + _YIELD_EVERY_S
                    if stop is not None and stop.is_set():
                        return
            behind_s = clock.now() - self.t_s
            if behind_s > 1.0:
                self.lag_warnings += 1
                if self.lag_warnings == 1 or self.lag_warnings % 100 == 0:
                    log.warning(
                        "simulation is %.1f s of simulated time behind the clock (%d times); "
                        "lower the speed-up",
                        behind_s,
                        self.lag_warnings,
                    )
            await clock.sleep_until(self._next_t_s(dt))

    def _next_t_s(self, dt_s: float) -> float:
        """The time one more step of ``dt_s`` reaches (the same arithmetic as :meth:`step`)."""
        if dt_s != self._dt_base_s:
            return self.t_s + dt_s
        return self._t_base_s + (self._k_since_base + 1) * dt_s

    @property
    def log(self) -> SensorLog:
        """The recorded streams so far (a snapshot; cheap to take again when nothing changed)."""
        return self.recorder.snapshot(self.t_s)


def _odom_in_world(start: RobotStart, odom: FloatArray) -> tuple[float, float, float]:
    """Pose estimate in the world frame from the start pose and the odometry pose."""
    c, s = math.cos(start.theta_rad), math.sin(start.theta_rad)
    x = start.x_m + c * float(odom[0]) - s * float(odom[1])
    y = start.y_m + s * float(odom[0]) + c * float(odom[1])
    return x, y, start.theta_rad + float(odom[2])


def run_standalone(
    world: World,
    params: SimParams | None = None,
    seed: int = 0,
    duration_s: float | None = None,
    mode: Literal["tdma", "concurrent"] = "tdma",
    *,
    n_robots: int | None = None,
    window_s: float = 5.0,
    buffer_s: float = 0.3,
    drive: DriveParams | None = None,
    control_rate_hz: float = 5.0,
    pose_source: Literal["odometry", "truth"] = "odometry",
    waypoint_radius_m: float = 1.0,
    record: bool = True,
) -> SensorLog:
    """Run the simulator alone for ``duration_s`` (default: the scenario's) and return its log.

    Each robot follows its scenario route (waypoints, then ``target_heading_rad``) with the
    simple drive control, in its TDMA window only (``mode="tdma"``, the paper's testbed) or all
    at once (``"concurrent"``, the paper's simulations). It steers by ``pose_source``: its own
    odometry from the known start pose (default; systematic drift then bends its path, as on
    the testbed) or the true pose. Commands are recomputed at ``control_rate_hz`` from the
    latest scan. Deterministic for a seed.
    """
    sim = Simulation(world, params, seed=seed, n_robots=n_robots, record=record)
    drive_standalone(
        sim,
        world.scenario.duration_s if duration_s is None else duration_s,
        mode,
        window_s=window_s,
        buffer_s=buffer_s,
        drive=drive,
        control_rate_hz=control_rate_hz,
        pose_source=pose_source,
        waypoint_radius_m=waypoint_radius_m,
    )
    return sim.log


def drive_standalone(
    sim: Simulation,
    duration_s: float,
    mode: Literal["tdma", "concurrent"] = "tdma",
    *,
    window_s: float = 5.0,
    buffer_s: float = 0.3,
    drive: DriveParams | None = None,
    control_rate_hz: float = 5.0,
    pose_source: Literal["odometry", "truth"] = "odometry",
    waypoint_radius_m: float = 1.0,
) -> None:
    """Step ``sim`` for ``duration_s`` more seconds, robots driven as in :func:`run_standalone`.

    The TDMA schedule starts at the simulation's current time.
    """
    from teamd.drive import DriveParams, drive_commands
    from teamd.tdma_clock import TdmaSchedule

    p = sim.params
    dp = (
        drive
        if drive is not None
        else DriveParams(max_v_mps=p.max_v_mps, max_w_radps=p.max_w_radps)
    )
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise ConfigError(f"drive_standalone: duration_s must be finite and >= 0, got {duration_s}")
    if not control_rate_hz > 0:
        raise ConfigError(f"drive_standalone: control_rate_hz must be > 0, got {control_rate_hz}")
    schedule = TdmaSchedule(
        sim.robot_ids, window_s=window_s, buffer_s=buffer_s, t0_s=sim.t_s, mode=mode
    )
    control_period_s = 1.0 / control_rate_hz
    next_control = np.zeros(len(sim.robot_ids))
    was_moving = np.zeros(len(sim.robot_ids), dtype=np.bool_)
    waypoint = [0] * len(sim.robot_ids)
    steps = math.ceil(duration_s / p.physics_dt_s - 1e-9)
    concurrent = mode == "concurrent"
    for _ in range(steps):
        t = sim.t_s
        # One slot lookup per step (what is_moving does per robot, without the per-call cost).
        slot = schedule.slot_at(t)
        driving = t < slot.buffer_start_s
        due: list[int] = []
        scans: list[FloatArray] = []
        errors: list[float] = []
        for k, rid in enumerate(sim.robot_ids):
            moving = driving and (concurrent or slot.owner == rid)
            if not moving:
                if was_moving[k]:
                    sim.set_command(rid, 0.0, 0.0)
                    was_moving[k] = False
                continue
            if was_moving[k] and t < next_control[k] - _EPS_S:
                continue
            was_moving[k] = True
            next_control[k] = t + control_period_s
            scan = sim.latest_scans[k]
            if scan is None:
                continue
            start = sim.starts[k]
            if pose_source == "truth":
                x, y, th = sim.true_pose(rid)
            else:
                x, y, th = _odom_in_world(start, sim.fleet.odom[k])
            heading = start.target_heading_rad
            wps = start.waypoints
            while waypoint[k] < len(wps):
                wx, wy = wps[waypoint[k]]
                if math.hypot(wx - x, wy - y) > waypoint_radius_m:
                    heading = math.atan2(wy - y, wx - x)
                    break
                waypoint[k] += 1
            due.append(k)
            scans.append(scan.ranges_m)
            errors.append(heading - th)
        if due:
            # All robots deciding this step in one batch; same twists as one at a time.
            vs, ws = drive_commands(np.stack(scans), sim.beam_angles_rad, errors, dp)
            for k, v, w in zip(due, vs, ws, strict=True):
                sim.set_command(sim.robot_ids[k], float(v), float(w))
        sim.step()
