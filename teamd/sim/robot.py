"""Simulated TurtleBot3 Burgers: parameters, differential-drive physics and wheel odometry.

Everything here is vectorised across the fleet: poses are ``(n, 3)`` arrays of
``(x_m, y_m, theta_rad)`` in the world frame, commands ``(n,)`` arrays. No asyncio, no devices.

Physics (per step of ``physics_dt_s``):

1. The commanded twist is turned into wheel speeds ``v_L = v - w·sep/2``, ``v_R = v + w·sep/2``
   (hardware.md §3.5); a wheel faster than ``max_v_mps`` scales both wheels down together, so
   the path's curvature is kept (the firmware clamps per wheel).
2. The pose follows the exact arc for a constant twist over the step.
3. A robot whose new pose would overlap a wall (clearance below ``robot_radius_m``) or another
   robot (centres nearer than two radii) does not translate: its forward speed is zeroed for the
   step and it only turns in place, which a round robot always can. The wheels then turn only
   for that rotation and the odometry says so: a blocked robot does not slip. Moves that
   increase the distance to what it overlaps are always allowed, so a robot spawned touching a
   wall can drive out.

Odometry (hardware.md §3.6): each wheel's travel ``d`` gets Gaussian noise of variance
``odom_noise_var_m2 · |d|`` (a random walk in distance, so independent of the step size), is
scaled by ``1 + wheel_scale_error`` of that robot (a wrong wheel radius), and
``Δs = (d_R + d_L)/2``, ``Δθ = (d_R − d_L)/sep + gyro_bias·dt``;
``x += Δs·cos(θ + Δθ/2)``, ``y += Δs·sin(θ + Δθ/2)``, ``θ += Δθ``. The odometry frame of each
robot starts at ``(0, 0, 0)`` at its start pose.

The paper's Table II lists "odometry variance 0.01 mm". We read it as 1e-5 m² of wheel-travel
variance per metre travelled (``odom_noise_var_m2 = 1e-5``): over 1 m straight the position
error is about 2 mm and the heading error about 1.6° (σ), i.e. slow drift, as in Gazebo.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy import ndimage

__all__ = [
    "FleetState",
    "Obstacles",
    "SimParams",
    "arc_step",
    "draw_per_robot",
    "wheel_speeds",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

_Pos = Annotated[float, Field(gt=0)]
_NonNeg = Annotated[float, Field(ge=0)]


class SimParams(BaseModel):
    """Every knob of the simulated robots and sensors; defaults are the paper's (Tables II, III).

    Per-robot systematic odometry errors: each robot's value is ``*_per_robot[id]`` if given,
    else the common value plus a draw from N(0, ``*_sigma``) made once per robot from the seed.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    physics_dt_s: Annotated[float, Field(gt=0, le=0.1)] = 0.02
    # TurtleBot3 Burger (hardware.md §3.6).
    max_v_mps: _Pos = 0.22
    max_w_radps: _Pos = 2.84
    wheel_separation_m: _Pos = 0.160
    wheel_radius_m: _Pos = 0.033
    robot_radius_m: _Pos = 0.105
    robots_collide: bool = True
    # Odometry: wheel-travel noise variance per metre of travel (m²/m; paper "0.01 mm").
    odom_noise_var_m2: _NonNeg = 1e-5
    # Odometry distance = (1 + wheel_scale_error) · true distance.
    wheel_scale_error: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0
    wheel_scale_error_sigma: _NonNeg = 0.0
    wheel_scale_error_per_robot: dict[int, float] = Field(default_factory=dict)
    gyro_bias_radps: float = 0.0
    # Where odometry's heading comes from. "imu": the TurtleBot3 node's default (use_imu: true,
    # hardware.md §3.6), the true turn plus the gyro bias and an angle random walk of
    # gyro_noise_radps_rt_hz (the MPU-9250's rate noise density, 0.01 °/s/√Hz). "wheels": the
    # wheel-speed difference (plus the gyro bias), 1.6 °/√m at the default wheel noise.
    odom_heading: Literal["wheels", "imu"] = "imu"
    gyro_noise_radps_rt_hz: _NonNeg = 1.7e-4
    gyro_bias_sigma_radps: _NonNeg = 0.0
    gyro_bias_per_robot: dict[int, float] = Field(default_factory=dict)
    # LiDAR: LDS-01 (hardware.md §2.1); the paper throttles the rate to 0.1 Hz in one study.
    lidar_rate_hz: _Pos = 5.0
    lidar_sigma_m: _NonNeg = 0.01
    lidar_min_m: _NonNeg = 0.12
    lidar_max_m: _Pos = 3.5
    lidar_beams: Annotated[int, Field(ge=4, le=4096)] = 360
    # UWB: paper eq. (1), d = d_true + N(0, 0.10 m) with line of sight, none otherwise.
    uwb_sigma_m: _NonNeg = 0.10
    # A constant offset of every range (antenna delay). The paper's model has none; real
    # DW1000 radios read +0.12 to +0.18 m long in line of sight (baselines.md §6; LIAS: +0.17 m).
    uwb_los_bias_m: float = 0.0
    uwb_rate_hz: _Pos = 20.0
    # Optional NLOS model (baselines.md §6): through walls a reading exists but carries a
    # positive bias drawn uniformly from this interval per sample.
    uwb_nlos: bool = False
    uwb_nlos_bias_m: tuple[_NonNeg, _NonNeg] = (0.3, 1.5)
    # Beyond this distance there is no reading, in either model.
    uwb_max_range_m: _Pos = 30.0
    # Recording rate of the odometry and true-pose streams in the sensor log.
    log_odom_rate_hz: _Pos = 25.0

    @model_validator(mode="after")
    def _check(self) -> SimParams:
        lo, hi = self.uwb_nlos_bias_m
        if lo > hi:
            raise ValueError(
                f"uwb_nlos_bias_m must be (low, high) with low <= high, got {lo}, {hi}"
            )
        if self.lidar_min_m >= self.lidar_max_m:
            raise ValueError(
                f"lidar_min_m ({self.lidar_min_m}) must be below lidar_max_m ({self.lidar_max_m})"
            )
        for rid, e in self.wheel_scale_error_per_robot.items():
            if not -0.5 < e < 0.5:
                raise ValueError(f"wheel_scale_error_per_robot[{rid}] = {e} is outside (-0.5, 0.5)")
        return self


def draw_per_robot(
    robot_ids: list[int],
    common: float,
    sigma: float,
    overrides: dict[int, float],
    rngs: list[np.random.Generator],
) -> FloatArray:
    """One systematic value per robot: its override, else ``common + N(0, sigma)``.

    Each robot draws from its own generator, and always draws (even when overridden or sigma
    is 0), so one robot's override or the team size never changes another robot's value.
    """
    out = np.empty(len(robot_ids), dtype=np.float64)
    for k, rid in enumerate(robot_ids):
        draw = float(rngs[k].standard_normal())
        out[k] = overrides[rid] if rid in overrides else common + sigma * draw
    return out


_SCALAR_ROWS = 4  # up to this many movers, the collision pre-test runs on plain floats


def wheel_speeds(
    v_mps: FloatArray, w_radps: FloatArray, separation_m: float, max_wheel_mps: float
) -> tuple[FloatArray, FloatArray]:
    """Left and right wheel speeds (m/s) for a twist; both scaled down if one is too fast."""
    half = 0.5 * separation_m
    left = v_mps - w_radps * half
    right = v_mps + w_radps * half
    peak = np.maximum(np.abs(left), np.abs(right))
    scale = np.where(peak > max_wheel_mps, max_wheel_mps / np.maximum(peak, 1e-300), 1.0)
    return left * scale, right * scale


def arc_step(pose: FloatArray, ds_m: FloatArray, dtheta_rad: FloatArray) -> FloatArray:
    """Poses ``(n, 3)`` after moving ``ds_m`` along an arc turning by ``dtheta_rad``.

    Exact for a constant twist: the chord has length ``ds·sinc(Δθ/2)`` and heading
    ``θ + Δθ/2``. Headings are kept in [-pi, pi).
    """
    if pose.shape[0] == 1:
        # one robot moves at a time in TDMA: plain floats, ~8x cheaper than the array calls
        x, y, th = (float(v) for v in pose[0])
        h = 0.5 * float(dtheta_rad[0])
        c = float(ds_m[0]) * (math.sin(h) / h if h != 0.0 else 1.0)
        th_new = (th + 2.0 * h + math.pi) % (2.0 * math.pi) - math.pi
        return np.array([[x + c * math.cos(th + h), y + c * math.sin(th + h), th_new]])
    theta = pose[:, 2]
    half = 0.5 * dtheta_rad
    chord = ds_m * np.sinc(half / math.pi)  # numpy's sinc is sin(pi x)/(pi x)
    out = np.empty_like(pose)
    out[:, 0] = pose[:, 0] + chord * np.cos(theta + half)
    out[:, 1] = pose[:, 1] + chord * np.sin(theta + half)
    out[:, 2] = (theta + dtheta_rad + math.pi) % (2.0 * math.pi) - math.pi
    return out


class Obstacles(Protocol):
    """The part of :class:`teamd.sim.world.World` the physics needs."""

    occupied: BoolArray
    resolution_m: float
    origin_xy: tuple[float, float]

    def is_free_many(
        self, xs: npt.ArrayLike, ys: npt.ArrayLike, radius_m: float = ...
    ) -> BoolArray: ...

    def free_space_clearance(self, x: float, y: float) -> float: ...


class FleetState:
    """True poses, commands and odometry of all robots, stepped together.

    ``walls`` answers the collision queries (the world). ``odom_rngs`` holds one Generator per
    robot, so a robot's odometry noise does not depend on the others.
    """

    def __init__(
        self,
        params: SimParams,
        robot_ids: list[int],
        start_poses: FloatArray,
        walls: Obstacles,
        odom_rngs: list[np.random.Generator],
        wheel_scale: FloatArray,
        gyro_bias_radps: FloatArray,
    ) -> None:
        n = len(robot_ids)
        if start_poses.shape != (n, 3):
            raise ValueError(f"start_poses must be ({n}, 3), got {start_poses.shape}")
        if len(odom_rngs) != n:
            raise ValueError(f"need one odometry generator per robot, got {len(odom_rngs)}")
        self.params = params
        self.robot_ids = list(robot_ids)
        self.n = n
        self.pose = np.array(start_poses, dtype=np.float64)
        self.pose[:, 2] = (self.pose[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
        self.cmd_v = np.zeros(n)
        self.cmd_w = np.zeros(n)
        # What the wheels actually did in the last step (after limits and collisions).
        self.v = np.zeros(n)
        self.w = np.zeros(n)
        self.odom = np.zeros((n, 3))
        self.odom_v = np.zeros(n)
        self.odom_w = np.zeros(n)
        self.wheel_scale = np.asarray(wheel_scale, dtype=np.float64)
        self.gyro_bias = np.asarray(gyro_bias_radps, dtype=np.float64)
        self.collisions = np.zeros(n, dtype=np.int64)
        self.distance_m = np.zeros(n)
        self._walls = walls
        # Lower bound of the distance from any point of a cell to any occupied cell:
        # centre-to-centre EDT minus a cell diagonal (half a diagonal at each end).
        occ = np.asarray(walls.occupied, dtype=np.bool_)
        self._res = float(walls.resolution_m)
        self._ox, self._oy = (float(walls.origin_xy[0]), float(walls.origin_xy[1]))
        edt = np.asarray(ndimage.distance_transform_edt(~occ), dtype=np.float64) * self._res
        self._safe_m = np.where(occ, -1.0, edt - self._res * math.sqrt(2.0))
        self._rngs = odom_rngs
        # The IMU's noise stream is spawned from the first odometry generator's seed, without
        # drawing from it, so the wheel-noise streams are the same in both heading modes.
        seed_seq = odom_rngs[0].bit_generator.seed_seq if odom_rngs else None
        self._imu_rng = np.random.default_rng(
            seed_seq.spawn(1)[0] if isinstance(seed_seq, np.random.SeedSequence) else 0
        )
        # Noise comes in blocks per robot (one generator each): a per-step call per robot would
        # cost more than the physics.
        self._block = 512
        self._noise = np.zeros((n, 0, 2))
        self._noise_at = 0

    def set_command(self, index: int, v_mps: float, w_radps: float) -> None:
        p = self.params
        self.cmd_v[index] = min(max(v_mps, -p.max_v_mps), p.max_v_mps)
        self.cmd_w[index] = min(max(w_radps, -p.max_w_radps), p.max_w_radps)

    def _next_noise(self) -> FloatArray:
        if self._noise_at >= self._noise.shape[1]:
            self._noise = np.stack([g.standard_normal((self._block, 2)) for g in self._rngs])
            self._noise_at = 0
        out: FloatArray = self._noise[:, self._noise_at, :]
        self._noise_at += 1
        return out

    def _surely_free(self, xy: FloatArray) -> BoolArray:
        """A cheap sufficient test: True where the disc certainly touches no wall."""
        res = self._res
        if xy.shape[0] <= _SCALAR_ROWS:
            # a few movers (TDMA: one): plain floats beat a dozen array calls on tiny arrays
            h, w = self._safe_m.shape
            rad = self.params.robot_radius_m
            ox, oy = self._ox, self._oy
            flags = []
            for x, y in xy[:, :2].tolist():
                if not (math.isfinite(x) and math.isfinite(y)):
                    flags.append(False)
                    continue
                c, r = math.floor((x - ox) / res), math.floor((y - oy) / res)
                if not (0 <= c < w and 0 <= r < h):
                    flags.append(False)
                    continue
                edge = min(x - ox, ox + w * res - x, y - oy, oy + h * res - y)
                flags.append(min(float(self._safe_m[r, c]), edge) > rad)
            return np.array(flags, dtype=np.bool_)
        c = np.floor((xy[:, 0] - self._ox) / res).astype(np.intp)
        r = np.floor((xy[:, 1] - self._oy) / res).astype(np.intp)
        h, w = self._safe_m.shape
        inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        lower = self._safe_m[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)]
        edge = np.minimum(
            np.minimum(xy[:, 0] - self._ox, self._ox + w * res - xy[:, 0]),
            np.minimum(xy[:, 1] - self._oy, self._oy + h * res - xy[:, 1]),
        )
        out: BoolArray = inside & (np.minimum(lower, edge) > self.params.robot_radius_m)
        return out

    def blocked(self, movers: npt.NDArray[np.intp], candidate: FloatArray) -> BoolArray:
        """Which of the robots ``movers`` (m,) may not go to ``candidate`` (m, 2 or 3).

        Blocked: the new disc overlaps a wall, or comes nearer than two radii to another
        robot's current position, or to another mover's new position (both stop; the rule is
        symmetric, so the outcome does not depend on robot order). Moving away from an overlap
        is never blocked.
        """
        p = self.params
        r = p.robot_radius_m
        cand = candidate[:, :2]
        cur = self.pose[movers, :2]
        hit = ~self._surely_free(cand)
        if hit.any():
            unsure = np.flatnonzero(hit)
            hit[unsure] = ~self._walls.is_free_many(cand[unsure, 0], cand[unsure, 1], r)
            for i in np.flatnonzero(hit):
                # Already touching a wall (a start pose, or a peer pushed it there): moving
                # away is allowed, moving deeper is not.
                old = self._walls.free_space_clearance(float(cur[i, 0]), float(cur[i, 1]))
                if old < r:
                    new = self._walls.free_space_clearance(float(cand[i, 0]), float(cand[i, 1]))
                    hit[i] = new <= old
        if p.robots_collide and self.n > 1 and movers.size == 1:
            hit[0] |= self._bumps_one(int(movers[0]), float(cand[0, 0]), float(cand[0, 1]))
        elif p.robots_collide and self.n > 1:
            everyone = self.pose[:, :2]
            d_old = _pairwise_sq(cur, everyone)  # (m, n), squared throughout
            d_old[np.arange(movers.size), movers] = np.inf
            # Only movers with a robot within two radii plus both robots' step can touch one.
            step_m = float(np.sqrt(((cand - cur) ** 2).sum(axis=1)).max(initial=0.0))
            close = np.flatnonzero((d_old < (2.0 * r + 2.0 * step_m + 1e-9) ** 2).any(axis=1))
            if close.size:
                rows = np.arange(close.size)
                lim2 = 4.0 * r * r
                d_new = _pairwise_sq(cand[close], everyone)
                d_new[rows, movers[close]] = np.inf
                near_old = d_old[close]
                closer = (d_new < lim2) & (d_new < near_old)
                # Two movers heading into the same spot both stop.
                d_both = _pairwise_sq(cand[close], cand)
                d_both[rows, close] = np.inf
                clash = (d_both < lim2) & (d_both < near_old[:, movers])
                hit[close] |= closer.any(axis=1) | clash.any(axis=1)
        return hit

    def _bumps_one(self, i: int, cx: float, cy: float) -> bool:
        """:meth:`blocked`'s robot rule for a single mover ``i`` going to (cx, cy), in plain
        floats (TDMA's case): it may not come nearer than two radii to a standing robot
        unless it is moving away from it."""
        lim2 = 4.0 * self.params.robot_radius_m**2
        ux, uy = float(self.pose[i, 0]), float(self.pose[i, 1])
        for j, (ex, ey) in enumerate(self.pose[:, :2].tolist()):
            if j == i:
                continue
            d_new = (cx - ex) ** 2 + (cy - ey) ** 2
            if d_new < lim2 and d_new < (ux - ex) ** 2 + (uy - ey) ** 2:
                return True
        return False

    def step(self, dt_s: float) -> None:
        p = self.params
        half_sep = 0.5 * p.wheel_separation_m
        left, right = wheel_speeds(self.cmd_v, self.cmd_w, p.wheel_separation_m, p.max_v_mps)
        v = 0.5 * (left + right)
        w = (right - left) / p.wheel_separation_m
        movers = np.flatnonzero((v != 0.0) | (w != 0.0))
        if movers.size:
            candidate = arc_step(self.pose[movers], v[movers] * dt_s, w[movers] * dt_s)
            translating = np.flatnonzero(v[movers] != 0.0)
            if translating.size:
                who = movers[translating]
                hit = self.blocked(who, candidate[translating])
                if hit.any():
                    stopped = who[hit]
                    self.collisions[stopped] += 1
                    v[stopped] = 0.0
                    left[stopped] = -w[stopped] * half_sep
                    right[stopped] = w[stopped] * half_sep
                    candidate = arc_step(self.pose[movers], v[movers] * dt_s, w[movers] * dt_s)
            self.pose[movers] = candidate
        self.v = v
        self.w = w
        self.distance_m += np.abs(v) * dt_s
        self._odometry(left * dt_s, right * dt_s, dt_s, w * dt_s)

    def _odometry(
        self, d_left_m: FloatArray, d_right_m: FloatArray, dt_s: float, true_dth: FloatArray
    ) -> None:
        p = self.params
        if p.odom_noise_var_m2 > 0.0:
            noise = self._next_noise()
            d_left_m = d_left_m + noise[:, 0] * np.sqrt(p.odom_noise_var_m2 * np.abs(d_left_m))
            d_right_m = d_right_m + noise[:, 1] * np.sqrt(p.odom_noise_var_m2 * np.abs(d_right_m))
        scale = 1.0 + self.wheel_scale
        d_left_m = d_left_m * scale
        d_right_m = d_right_m * scale
        ds = 0.5 * (d_left_m + d_right_m)
        if p.odom_heading == "imu":
            walk = p.gyro_noise_radps_rt_hz * math.sqrt(dt_s)
            dth = true_dth + self.gyro_bias * dt_s + walk * self._imu_rng.standard_normal(ds.shape)
        else:
            dth = (d_right_m - d_left_m) / p.wheel_separation_m + self.gyro_bias * dt_s
        theta = self.odom[:, 2]
        mid = theta + 0.5 * dth
        self.odom[:, 0] += ds * np.cos(mid)
        self.odom[:, 1] += ds * np.sin(mid)
        self.odom[:, 2] = (theta + dth + math.pi) % (2.0 * math.pi) - math.pi
        self.odom_v = ds / dt_s
        self.odom_w = dth / dt_s


def _pairwise_sq(a_xy: FloatArray, b_xy: FloatArray) -> FloatArray:
    dx = a_xy[:, 0:1] - b_xy[None, :, 0]
    dy = a_xy[:, 1:2] - b_xy[None, :, 1]
    out: FloatArray = dx * dx + dy * dy
    return out
