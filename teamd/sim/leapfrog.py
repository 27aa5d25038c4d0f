"""Deterministic leapfrog harness: the team's drift measured on the simulator, without agents.

One :class:`~teamd.sim.simulation.Simulation` stepped by hand (no clock, no Zenoh). The robots
stand in a staggered two-lane formation along a route (the world's centre line) and move one
at a time: the rearmost drives along the centre line to ``ahead_m`` in front of the leader and
stops in the other lane. While it drives it ranges to the standing robots exactly as
:class:`teamd.agent.Agent` does (``samples`` UWB exchanges per anchor at the radio's rate,
averaged by :func:`teamd.localize.average_ranges`, odometry-compensated to the end of the
round for every estimator but ``paper``, sigma = spread/√n, anchors at the standing robots'
*estimated* positions with their published covariance), and its Localizer predicts from wheel
odometry at ``odom_rate_hz``; each standing robot's Localizer predicts from its own (drifting)
odometry too. A stationary round closes each hop, as the end of a TDMA window does.

The motion control steers by the true pose, so every estimator sees the same path and, for a
seed, the same sensor readings: comparisons between estimators are paired.

Pure simulation plus :mod:`teamd.localize`; used by ``benchmarks/leapfrog.py`` and the drift
tests.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt
from scipy.stats import chi2

from teamd.errors import ConfigError
from teamd.localize import (
    Localizer,
    OdomNoise,
    PoseEstimate,
    PoseHistory,
    anchor_at_instant,
    average_ranges,
    burst_sigma,
    odom_displacement,
    select_anchors,
)
from teamd.sim.devices import uwb_sample
from teamd.sim.simulation import SimParams, Simulation
from teamd.sim.world import RobotStart, Scenario, World, load_world
from teamd.smoother import SmootherSettings, Stop, TeamSmoother
from teamd.teamfilter import TeamFilter, TeamMember

__all__ = [
    "HopRecord",
    "LeapfrogConfig",
    "LeapfrogResult",
    "SmootherObserver",
    "StopObserver",
    "drift_params",
    "matched_noise",
    "nees_mc_band",
    "run_leapfrog",
]

FloatArray = npt.NDArray[np.float64]

_CHI2_2_95 = 5.991  # χ²(2) 95 % quantile: a single 2-D NEES sample's bound


# a hop's odometry at 20 Hz: a 16-robot hop drives 16 m, about 90 s
_HOP_ODOM_MAX = 1 << 14


def matched_noise(params: SimParams) -> OdomNoise:
    """The motion model that states exactly what the simulator does with ``params`` (IMU
    heading): wheel-travel noise along the heading only (so nothing across, no drift), the
    gyro's rate noise, no turn-proportional error (the simulated gyro has no scale-factor
    error), a constant gyro bias and the wheel-scale spread. :class:`OdomNoise`'s defaults are
    more cautious, for hardware (a MEMS gyro's scale factor is good to a few per cent); a NEES
    check must use this one, or it measures the caution instead of the filter."""
    if params.odom_heading != "imu":
        raise ConfigError("matched_noise models the IMU heading only")
    bias = math.hypot(params.gyro_bias_radps, params.gyro_bias_sigma_radps)
    return OdomNoise(
        along_var_per_m=params.odom_noise_var_m2 / 2.0,
        across_var_per_m=0.0,
        turn_var_per_rad=0.0,
        drift_var_per_m=0.0,
        scale_sigma=max(params.wheel_scale_error_sigma, abs(params.wheel_scale_error), 1e-4),
        gyro_bias_sigma_radps=max(bias, 1e-5),
        gyro_noise_radps=params.gyro_noise_radps_rt_hz,
        bias_walk_radps=1e-7,
    )


def nees_mc_band(
    nees_runs: npt.ArrayLike, dof: int = 2, level: float = 0.95
) -> tuple[FloatArray, float, float, float]:
    """The Monte-Carlo NEES test (Bar-Shalom, Li & Kirubarajan 2001, §5.4.2): ``nees_runs``
    (M runs, T instants) of one quantity's NEES; at each instant the mean over the M runs is
    χ²(M·dof)/M-distributed for a consistent filter. Returns (mean over runs (T,), the two-
    sided ``level`` band's low and high, the fraction of instants inside the band: near
    ``level`` when consistent, low when the filter is over- or under-confident)."""
    E = np.asarray(nees_runs, dtype=np.float64)
    if E.ndim != 2 or E.shape[0] < 1 or E.shape[1] < 1:
        raise ConfigError(f"nees_runs must be (runs, instants), got shape {E.shape}")
    m = E.shape[0]
    a = (1.0 - level) / 2.0
    lo, hi = (float(v) / m for v in chi2.ppf([a, 1.0 - a], m * dof))
    mean = E.mean(axis=0)
    inside = float(np.mean((mean >= lo) & (mean <= hi)))
    return mean, lo, hi, inside


def drift_params(**overrides: object) -> SimParams:
    """The issue's realistic error budget: 1 % wheel-radius scale error per robot (σ), gyro
    bias 0.05 °/s (± 0.02 °/s per robot), UWB σ 0.1 m, LiDAR σ 0.01 m."""
    base: dict[str, object] = {
        "wheel_scale_error": 0.0,
        "wheel_scale_error_sigma": 0.01,
        "gyro_bias_radps": math.radians(0.05),
        "gyro_bias_sigma_radps": math.radians(0.02),
        "uwb_sigma_m": 0.10,
        "lidar_sigma_m": 0.01,
    }
    base.update(overrides)
    return SimParams.model_validate(base)


@dataclass(frozen=True)
class LeapfrogConfig:
    """One leapfrog run. ``progress_m`` of the leader along the route, or ``duration_s`` of
    simulated time, whichever comes first; errors are recorded every ``checkpoint_m``."""

    world: str = "corridor"
    n_robots: int = 4
    seed: int = 0
    estimator: str = "ekf"
    progress_m: float = 100.0
    duration_s: float = math.inf
    ahead_m: float = 1.0
    lane_m: float = 0.6
    samples: int = 10
    max_anchors: int = 6
    odom_rate_hz: float = 20.0
    checkpoint_m: float = 10.0
    physics_dt_s: float = 0.1
    hop_timeout_s: float = 120.0
    # all robots stand still first, as after power-up, so each measures its own gyro bias
    warmup_s: float = 10.0
    # estimator "team": fuse the rounds taken while driving too (False: only the standing round)
    team_moving_rounds: bool = True
    # the estimators' per-sample UWB sigma (AgentConfig.uwb_sigma_m), floor of a burst's spread
    range_sigma_m: float = 0.1
    world_seed: int = 0
    params: SimParams = field(default_factory=drift_params)
    localizer_kwargs: tuple[tuple[str, object], ...] = ()

    def __post_init__(self) -> None:
        if self.n_robots < 4:
            raise ConfigError(
                f"leapfrog needs >= 4 robots (3 anchors + 1 mover), got {self.n_robots}"
            )
        for name in ("progress_m", "ahead_m", "lane_m", "checkpoint_m", "physics_dt_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"LeapfrogConfig.{name} must be finite and > 0, got {v}")
        if not self.duration_s > 0:
            raise ConfigError(f"LeapfrogConfig.duration_s must be > 0, got {self.duration_s}")


@dataclass(frozen=True, slots=True)
class RangeStop:
    """One anchor's averaged range at a stop: peer id, mean and spread (m), sample count."""

    peer: int
    mean_m: float
    spread_m: float
    n: int


@dataclass(frozen=True)
class HopRecord:
    """What the mover measured at the stationary round that ends a hop (the smoother's input).

    ``odom`` the raw wheel-odometry pose (own odometry frame) at the stop; ``ranges`` the
    stationary round; ``anchor_xy`` (k, 2) and ``anchor_cov`` (k, 2, 2) the anchors as used;
    ``odom_increment``/``odom_cov`` the motion since this robot's previous stop
    (:meth:`teamd.localize.Localizer.mark_stop`), what ``RangesMsg`` carries.
    """

    hop: int
    robot: int
    t_s: float
    odom: tuple[float, float, float]
    ranges: tuple[RangeStop, ...]
    anchor_xy: FloatArray
    anchor_cov: FloatArray
    odom_increment: tuple[float, float, float]
    odom_cov: FloatArray


class StopObserver(Protocol):
    """Told of every stop; may return corrected poses (x, y, θ, cov (3, 3)) per robot id."""

    def __call__(
        self, rec: HopRecord, poses: dict[int, PoseEstimate]
    ) -> dict[int, tuple[tuple[float, float, float], FloatArray]] | None: ...


@dataclass
class LeapfrogResult:
    """Per checkpoint: leader progress (m), worst and per-robot position errors (m); per hop:
    every robot's 2-D NEES and error. ``cpu_per_update_s`` is the mean process CPU time of one
    ``update_ranges`` call; ``updates`` how many were made."""

    config: LeapfrogConfig
    progress_m: list[float] = field(default_factory=list)
    worst_err_m: list[float] = field(default_factory=list)
    errors_m: list[list[float]] = field(default_factory=list)
    hop_nees: list[float] = field(default_factory=list)
    hop_err_m: list[float] = field(default_factory=list)
    max_err_m: float = 0.0
    hops: int = 0
    failed_hops: int = 0
    sim_time_s: float = 0.0
    updates: int = 0
    cpu_update_s: float = 0.0
    wall_s: float = 0.0
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def cpu_per_update_s(self) -> float:
        return self.cpu_update_s / max(self.updates, 1)

    @property
    def final_worst_m(self) -> float:
        return self.worst_err_m[-1] if self.worst_err_m else math.nan

    @property
    def nees_mean(self) -> float:
        return float(np.mean(self.hop_nees)) if self.hop_nees else math.nan

    @property
    def nees_outside(self) -> float:
        """Fraction of single NEES samples above the χ²(2) 95 % quantile (0.05 if consistent)."""
        if not self.hop_nees:
            return math.nan
        return float(np.mean(np.asarray(self.hop_nees) > _CHI2_2_95))


class _Route:
    """A polyline centre line parameterised by arc length s."""

    def __init__(self, points_xy: Sequence[tuple[float, float]]) -> None:
        P = np.asarray(points_xy, dtype=np.float64)
        keep = np.concatenate(([True], np.linalg.norm(np.diff(P, axis=0), axis=1) > 1e-6))
        self.P = P[keep]
        seg = np.linalg.norm(np.diff(self.P, axis=0), axis=1)
        self.s = np.concatenate(([0.0], np.cumsum(seg)))
        self.length_m = float(self.s[-1])

    def point(self, s_m: float) -> tuple[float, float, float]:
        """(x, y, heading) of the centre line at arc length ``s_m`` (clamped)."""
        s = min(max(s_m, 0.0), self.length_m)
        i = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2))
        a, b = self.P[i], self.P[i + 1]
        f = (s - self.s[i]) / max(self.s[i + 1] - self.s[i], 1e-12)
        p = a + f * (b - a)
        return float(p[0]), float(p[1]), math.atan2(float(b[1] - a[1]), float(b[0] - a[0]))

    def offset(self, s_m: float, lateral_m: float) -> tuple[float, float]:
        x, y, h = self.point(s_m)
        return x - lateral_m * math.sin(h), y + lateral_m * math.cos(h)

    def project(self, xy: Sequence[float]) -> float:
        """Arc length of the centre-line point nearest ``xy``."""
        q = np.asarray(xy[:2], dtype=np.float64)
        a, b = self.P[:-1], self.P[1:]
        ab = b - a
        t = np.clip(np.einsum("kd,kd->k", q - a, ab) / np.einsum("kd,kd->k", ab, ab), 0.0, 1.0)
        foot = a + t[:, None] * ab
        i = int(np.argmin(np.linalg.norm(foot - q, axis=1)))
        return float(self.s[i] + t[i] * (self.s[i + 1] - self.s[i]))


def _route_for(world: World) -> _Route:
    r0 = world.scenario.robots[0]
    starts = world.scenario.robots
    cx = float(np.mean([r.x_m for r in starts]))
    cy = float(np.mean([r.y_m for r in starts]))
    pts: list[tuple[float, float]] = [
        (cx - 1.0 * math.cos(r0.theta_rad), cy - 1.0 * math.sin(r0.theta_rad))
    ]
    pts += list(r0.waypoints)
    last = pts[-1]
    h = r0.target_heading_rad
    if not r0.waypoints:
        pts.append((cx, cy))
        last = (cx, cy)
    pts.append((last[0] + 200.0 * math.cos(h), last[1] + 200.0 * math.sin(h)))
    return _Route(pts)


class _Harness:
    def __init__(
        self,
        cfg: LeapfrogConfig,
        make: Callable[[int, tuple[float, float, float]], Localizer] | None,
        observer: StopObserver | None,
    ) -> None:
        self.cfg = cfg
        base = load_world(cfg.world, seed=cfg.world_seed)
        self.route = _route_for(base)
        n = cfg.n_robots
        starts = []
        # staggered formation: robot k at ahead_m·(n-1-k) behind the leader, lanes alternating
        for k in range(n):
            s = 1.0 + cfg.ahead_m * (n - 1 - k)
            lane = cfg.lane_m if k % 2 == 0 else -cfg.lane_m
            x, y = self.route.offset(s, lane)
            h = self.route.point(s)[2]
            starts.append(RobotStart(robot_id=k, x_m=x, y_m=y, theta_rad=h, target_heading_rad=h))
        world = World(
            base.name, base.occupied, base.resolution_m, base.origin_xy,
            Scenario(base.name, tuple(starts), base.scenario.duration_s), base.seed,
        )  # fmt: skip
        params = cfg.params.model_copy(
            update={"physics_dt_s": cfg.physics_dt_s, "lidar_rate_hz": 1e-6}
        )
        self.sim = Simulation(world, params, seed=cfg.seed, record=False)
        # UWB noise streams of the harness's own (the simulator's are private), one per robot
        self.uwb_rng = {
            r.robot_id: np.random.default_rng(
                np.random.SeedSequence(cfg.seed, spawn_key=(r.robot_id, 7))
            )
            for r in starts
        }
        self.ids = list(self.sim.robot_ids)
        self.lane = {k: (cfg.lane_m if k % 2 == 0 else -cfg.lane_m) for k in self.ids}
        kwargs = dict(cfg.localizer_kwargs)

        def default_make(rid: int, pose: tuple[float, float, float]) -> Localizer:
            # "team" takes the per-robot filter's noise model and initial covariance
            kind = "ekf" if cfg.estimator == "team" else cfg.estimator
            return Localizer(pose, estimator=kind, **kwargs)  # type: ignore[arg-type]

        mk = make if make is not None else default_make
        self.team: TeamFilter | None = None
        self.loc: dict[int, Localizer | TeamMember]
        if cfg.estimator == "team":
            probe = mk(starts[0].robot_id, (starts[0].x_m, starts[0].y_m, starts[0].theta_rad))
            self.team = TeamFilter(
                {r.robot_id: (r.x_m, r.y_m, r.theta_rad) for r in starts},
                {r.robot_id: np.asarray(probe.pose.covariance) for r in starts},
                probe.odom_noise,
            )
            self.loc = {r.robot_id: TeamMember(self.team, r.robot_id) for r in starts}
        else:
            self.loc = {r.robot_id: mk(r.robot_id, (r.x_m, r.y_m, r.theta_rad)) for r in starts}
        for rid, loc in self.loc.items():
            loc.predict(self._odom(rid), 0.0)
            if isinstance(loc, Localizer):
                loc.mark_stop()
        self.observer = observer
        self.uwb_period_s = 1.0 / params.uwb_rate_hz
        # UWB exchanges per physics step (the radio's 20 Hz against a coarser physics step)
        self.per_step = max(1, round(cfg.physics_dt_s / self.uwb_period_s))
        self.odom_period_s = 1.0 / cfg.odom_rate_hz
        self._next_odom_s = 0.0
        self.mover: int | None = None
        self.path: list[tuple[float, float]] = []
        self.odo_hist = PoseHistory(_HOP_ODOM_MAX)
        self.result = LeapfrogResult(cfg)

    # -- plumbing ---------------------------------------------------------------------------
    def _odom(self, rid: int) -> tuple[float, float, float]:
        o = self.sim.odometry(rid)
        return (o.x_m, o.y_m, o.theta_rad)

    def _control(self) -> None:
        """Waypoint pursuit on the true pose: turn in place when far off, else drive."""
        k = self.mover
        if k is None:
            return
        if not self.path:
            self.sim.set_command(k, 0.0, 0.0)
            return
        x, y, th = self.sim.true_pose(k)
        gx, gy = self.path[0]
        dist = math.hypot(gx - x, gy - y)
        final = len(self.path) == 1
        if dist < (0.05 if final else 0.3):
            self.path.pop(0)
            if not self.path:
                self.sim.set_command(k, 0.0, 0.0)
                return
            gx, gy = self.path[0]
            dist = math.hypot(gx - x, gy - y)
        err = math.remainder(math.atan2(gy - y, gx - x) - th, 2.0 * math.pi)
        w = max(-1.5, min(1.5, 2.5 * err))
        v = 0.0 if abs(err) > 0.5 else min(0.22, 0.6 * dist + 0.04) * math.cos(err)
        self.sim.set_command(k, v, w)

    def _tick(self) -> None:
        self._control()
        self.sim.step()
        t = self.sim.t_s
        if self.mover is not None and t >= self._next_odom_s - 1e-9:
            self._next_odom_s += self.odom_period_s
            q = self._odom(self.mover)
            self.odo_hist.append(t, q)
            self.loc[self.mover].predict(q, t)

    def _standing_predict(self) -> None:
        t = self.sim.t_s
        for rid in self.ids:
            if rid != self.mover:
                self.loc[rid].predict(self._odom(rid), t)

    def _uwb(self, rid: int, peer: int, n: int) -> list[float]:
        """``n`` raw ranges now, from the simulator's sensor model (paper eq. (1), NLOS option);
        a sample with no reading is dropped, as the radio drops it."""
        px, py, _ = self.sim.true_pose(rid)
        qx, qy, _ = self.sim.true_pose(peer)
        d = math.hypot(qx - px, qy - py)
        prm = self.sim.params
        los = d <= prm.uwb_max_range_m and self.sim.world.line_of_sight((px, py), (qx, qy))
        out = []
        for _ in range(n):
            r = uwb_sample(d, los, prm, self.uwb_rng[rid])
            if r is not None and math.isfinite(r) and r >= 0.0:
                out.append(r)
        return out

    # -- ranging (Agent._range_until / _apply_ranges) ---------------------------------------
    def _round(self, moving: bool) -> tuple[list[RangeStop], FloatArray, FloatArray] | None:
        k = self.mover
        assert k is not None
        me = self.loc[k]
        others = [r for r in self.ids if r != k]
        cand = np.array([self.loc[r].pose.xy for r in others])
        kk = 3 if self.cfg.estimator == "paper" else min(self.cfg.max_anchors, len(others))
        chosen = [others[int(i)] for i in select_anchors(me.pose.xy, cand, k=kk)]
        obs: list[tuple[int, float, float, int, float, float]] = []
        for peer in chosen:
            raw: list[float] = []
            t_sum = 0.0
            while len(raw) < self.cfg.samples:
                self._tick()
                got = self._uwb(k, peer, min(self.per_step, self.cfg.samples - len(raw)))
                raw += got
                t_sum += len(got) * self.sim.t_s
            self._standing_predict()
            if not raw:
                continue
            mean, spread = average_ranges(np.asarray(raw))
            # the mean range is the range at the samples' mean time (the robot moves ~linearly)
            obs.append((peer, mean, spread, len(raw), t_sum / len(raw), self.sim.t_s))
        if not obs:
            return None
        stamp = max(o[5] for o in obs)
        pose = me.pose
        A = np.array([self._anchor_at(self.loc[o[0]].pose, o[4], stamp, pose) for o in obs])
        Ca = np.array([np.asarray(self.loc[o[0]].pose.covariance)[:2, :2] for o in obs])
        ranges = np.array([o[1] for o in obs])
        sig = np.array([burst_sigma(o[2], o[3], self.cfg.range_sigma_m) for o in obs])
        c0 = time.process_time()
        if isinstance(me, TeamMember):
            if moving and not self.cfg.team_moving_rounds:
                return [RangeStop(o[0], o[1], o[2], o[3]) for o in obs], A, Ca
            offsets = A - np.array([self.loc[o[0]].pose.xy for o in obs])
            me.update_peers([o[0] for o in obs], ranges, sig, stamp, offsets)
        else:
            me.update_ranges(A, ranges, sig, stamp, anchor_cov=Ca, moving=moving)
        self.result.cpu_update_s += time.process_time() - c0
        self.result.updates += 1
        stops = [RangeStop(o[0], o[1], o[2], o[3]) for o in obs]
        return stops, A, Ca

    def _anchor_at(
        self, anchor: PoseEstimate, t_mid: float, t_to: float, pose: PoseEstimate
    ) -> tuple[float, float]:
        """Where the anchor must be for the range taken around ``t_mid`` to hold at ``t_to``
        (the agent's ``_at_instant``); the paper's estimator takes the ranges as measured."""
        a = (anchor.x_m, anchor.y_m)
        if self.cfg.estimator == "paper":
            return a
        q0, q1 = self.odo_hist.at(t_mid, 0.25), self.odo_hist.at(t_to, 0.25)
        if q0 is None or q1 is None:
            return a
        return anchor_at_instant(a, odom_displacement(q0, q1, pose.theta_rad))

    # -- the leapfrog -----------------------------------------------------------------------
    def _s_true(self, rid: int) -> float:
        return self.route.project(self.sim.true_pose(rid))

    def _hop(self, hop: int) -> bool:
        s_all = {rid: self._s_true(rid) for rid in self.ids}
        k = min(s_all, key=lambda r: s_all[r])
        s_lead = max(s_all.values())
        s_goal = min(s_lead + self.cfg.ahead_m, self.route.length_m - 1.0)
        lane = -self.lane[max(s_all, key=lambda r: s_all[r])]
        self.lane[k] = lane
        s0 = s_all[k]
        path = [self.route.offset(s, 0.0) for s in np.arange(s0 + 0.4, s_goal - 0.5, 1.0)]
        path.append(self.route.offset(s_goal - 0.5, 0.5 * lane))
        path.append(self.route.offset(s_goal, lane))
        self.mover, self.path = k, path
        self.odo_hist = PoseHistory(_HOP_ODOM_MAX)
        self._next_odom_s = self.sim.t_s
        t_end = self.sim.t_s + self.cfg.hop_timeout_s
        self._tick()
        while self.path and self.sim.t_s < t_end:
            self._round(moving=True)
        ok = not self.path
        self.path = []
        for _ in range(3):  # stop completely before the stationary round
            self._tick()
        got = self._round(moving=False)
        me = self.loc[k]
        if isinstance(me, Localizer):
            inc, inc_cov = me.mark_stop()
            if got is not None and self.observer is not None:
                stops, A, Ca = got
                rec = HopRecord(
                    hop, k, self.sim.t_s, self._odom(k), tuple(stops), A, Ca, inc, inc_cov
                )
                fixed = self.observer(rec, {rid: self.loc[rid].pose for rid in self.ids})
                for rid, (pose, cov) in (fixed or {}).items():
                    loc = self.loc[rid]
                    if isinstance(loc, Localizer):
                        loc.reset(pose, cov, self.sim.t_s, "fix")
        self.mover = None
        return ok

    def _errors(self) -> list[float]:
        out = []
        for rid in self.ids:
            p = self.loc[rid].pose
            tx, ty, _ = self.sim.true_pose(rid)
            out.append(math.hypot(p.x_m - tx, p.y_m - ty))
        return out

    def _nees(self) -> list[float]:
        out = []
        for rid in self.ids:
            p = self.loc[rid].pose
            tx, ty, _ = self.sim.true_pose(rid)
            e = np.array([p.x_m - tx, p.y_m - ty])
            P = np.asarray(p.covariance)[:2, :2]
            try:
                out.append(float(e @ np.linalg.solve(P, e)))
            except np.linalg.LinAlgError:
                out.append(math.inf)
        return out

    def run(self) -> LeapfrogResult:
        cfg, res = self.cfg, self.result
        wall0 = time.perf_counter()
        s_lead0 = max(self._s_true(r) for r in self.ids)
        next_cp = cfg.checkpoint_m
        hop = 0
        res.progress_m.append(0.0)
        res.errors_m.append(self._errors())
        res.worst_err_m.append(max(res.errors_m[-1]))
        while self.sim.t_s < cfg.warmup_s - 1e-9:
            self._tick()
            self._standing_predict()
        while self.sim.t_s < cfg.duration_s:
            hop += 1
            if not self._hop(hop):
                res.failed_hops += 1
            errs = self._errors()
            res.hop_err_m += errs
            res.hop_nees += self._nees()
            res.max_err_m = max(res.max_err_m, max(errs))
            progress = max(self._s_true(r) for r in self.ids) - s_lead0
            while progress >= next_cp - 1e-9 and next_cp <= cfg.progress_m + 1e-9:
                res.progress_m.append(next_cp)
                res.errors_m.append(errs)
                res.worst_err_m.append(max(errs))
                next_cp += cfg.checkpoint_m
            if (
                progress >= cfg.progress_m
                or max(self._s_true(r) for r in self.ids) >= self.route.length_m - 1.5
            ):
                break
        res.hops = hop
        res.sim_time_s = self.sim.t_s
        res.wall_s = time.perf_counter() - wall0
        tot: dict[str, int] = {}
        for loc in self.loc.values():
            for key, v in loc.counters.items():
                tot[key] = tot.get(key, 0) + v
        res.counters = tot
        return res


class SmootherObserver:
    """The team smoother in the loop: every stop goes into a :class:`TeamSmoother` (as the
    sink would get it from ``RangesMsg``), and every robot takes the smoothed newest pose."""

    def __init__(
        self, settings: SmootherSettings | None = None, range_sigma_m: float = 0.1
    ) -> None:
        self.smoother = TeamSmoother(settings)
        self.range_sigma_m = range_sigma_m
        self._started = False

    def __call__(
        self, rec: HopRecord, poses: dict[int, PoseEstimate]
    ) -> dict[int, tuple[tuple[float, float, float], FloatArray]] | None:
        sm = self.smoother
        if not self._started:
            self._started = True
            for rid, p in poses.items():
                if rid != rec.robot:
                    sm.add(Stop(rid, 0, 0.0, (p.x_m, p.y_m, p.theta_rad), np.asarray(p.covariance)))
        me = poses[rec.robot]
        ranges = tuple(
            (o.peer, o.mean_m, burst_sigma(o.spread_m, o.n, self.range_sigma_m)) for o in rec.ranges
        )
        sm.add(
            Stop(
                rec.robot, rec.hop, rec.t_s, (me.x_m, me.y_m, me.theta_rad),
                np.asarray(me.covariance), ranges, rec.odom_increment, rec.odom_cov,
            )
        )  # fmt: skip
        out = sm.solve()
        return {rid: (sp.pose, sp.cov) for rid, sp in out.items()}


def run_leapfrog(
    cfg: LeapfrogConfig,
    make_localizer: Callable[[int, tuple[float, float, float]], Localizer] | None = None,
    observer: StopObserver | None = None,
) -> LeapfrogResult:
    """Run one leapfrog traverse (deterministic for ``cfg``)."""
    return _Harness(cfg, make_localizer, observer).run()
