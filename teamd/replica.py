"""The concurrent-mode team filter: every robot runs the whole team's joint EKF on raw data.

Pure numerics (numpy): nothing here touches asyncio, Zenoh or a device.

Why. In concurrent mode every robot drives and ranges at once, so no anchor stands still and
the joint state cannot travel with a TDMA turn (:mod:`teamd.teamfilter`). A per-robot filter
that takes the neighbours' published estimates as anchors (``Localizer`` ``ekf``) counts the
same information again and again: the team's common position and heading, which inter-robot
ranges cannot see at all, then wanders with the range noise (corridor, 25 min at the paper's
odometry: 11.5 m max error, against 0.24 m for dead reckoning alone). Here each robot keeps a
replica of one :class:`~teamd.teamfilter.TeamFilter` over all robots and feeds it only raw
measurements: every robot's wheel odometry (``teamd.wire.OdomMsg``) and every robot's range
rounds (``teamd.wire.RangesMsg``). Nothing is counted twice, the common mode keeps the
odometry's own uncertainty, and ranges correct only what they observe.

Order. A round is fused once every robot's odometry has reached its instant (or, for a robot
that fell silent, once ``max_wait_s`` has passed), in time order; each robot is first
predicted to that instant by its odometry, interpolated between readings. A round older than
the filter's time arrived too late and is dropped, counted (``late_rounds``). Replicas that
received the same messages hold the same state; one that missed some holds a consistent
estimate with less information.
"""

from __future__ import annotations

import bisect
import heapq
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from teamd.errors import ConfigError, GeometryError
from teamd.localize import (
    OdomNoise,
    PoseEstimate,
    anchor_at_instant,
    interpolate_pose,
    odom_displacement,
    odometry_increment,
    wrap_angle,
)
from teamd.teamfilter import TeamFilter

__all__ = ["ReplicaRound", "TeamReplica"]

Pose3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ReplicaRound:
    """One robot's range round: ranges (m) with sigmas (m) to ``peers``, the round's instant
    ``t_s`` and each range's sampling midpoint ``t_mid_s`` (s, team clock)."""

    robot: int
    t_s: float
    peers: tuple[int, ...]
    ranges_m: tuple[float, ...]
    sigmas_m: tuple[float, ...]
    t_mid_s: tuple[float, ...]


class _Odometry:
    """One robot's raw odometry readings (its own frame), interpolated on demand."""

    __slots__ = ("poses", "stamps")

    def __init__(self, maxlen: int) -> None:
        self.stamps: deque[float] = deque(maxlen=maxlen)
        self.poses: deque[Pose3] = deque(maxlen=maxlen)

    def add(self, t_s: float, pose: Pose3) -> bool:
        if self.stamps and t_s <= self.stamps[-1]:
            return False
        self.stamps.append(t_s)
        self.poses.append(pose)
        return True

    @property
    def last_s(self) -> float:
        return self.stamps[-1] if self.stamps else -math.inf

    def at(self, t_s: float) -> Pose3 | None:
        """The odometry at ``t_s``: interpolated inside the readings, the last one after them
        (a robot whose newer readings are not in yet, or that stopped sending); None before."""
        ts = self.stamps
        if not ts or t_s < ts[0]:
            return None
        i = bisect.bisect_left(ts, t_s)
        if i == len(ts):
            return self.poses[-1]
        if ts[i] == t_s:
            return self.poses[i]
        t0, t1 = ts[i - 1], ts[i]
        return interpolate_pose(self.poses[i - 1], self.poses[i], (t_s - t0) / (t1 - t0))


@dataclass(slots=True)
class _Member:
    odom: _Odometry
    joined_s: float  # the instant of the pose it joined with
    # the odometry reading the filter's state of this robot was last predicted to, and when
    latched: Pose3 | None = None
    latched_s: float = -math.inf


class TeamReplica:
    """This robot's replica of the concurrent-mode joint filter; see the module docstring.

    Robots join with :meth:`add_robot`; their odometry may come before that and is kept, so the
    motion between a robot's report and its joining is not lost. ``max_wait_s``: how long a
    round waits for a silent robot's odometry. ``max_pending``: rounds held at most (the oldest
    is dropped, counted in ``overflow_rounds``). ``max_robots``: odometry is kept for at most
    this many robots. ``max_odom_step_m``: a larger jump between two odometry readings is a
    base reset or a glitch; the robot relatches there (``odom_jumps``). ``min_range_m``:
    shorter ranges are not fused (``short_ranges``): robots that close (bunched at a dead end)
    are within the linearisation's reach of their own error, and with exact sensors such
    ranges alone took the corridor team 3.7 m off in 25 min (0.6 m: 0.50 m with noise)."""

    def __init__(
        self,
        noise: OdomNoise,
        *,
        max_wait_s: float = 1.0,
        max_pending: int = 256,
        max_robots: int = 64,
        history: int = 512,
        max_odom_step_m: float = 1.0,
        min_range_m: float = 0.6,
        gate_chi2: float = 10.83,
    ) -> None:
        if not (
            max_wait_s > 0
            and max_pending > 0
            and max_robots > 0
            and history > 1
            and max_odom_step_m > 0
            and min_range_m >= 0
        ):
            raise ConfigError(
                "max_wait_s, max_pending, max_robots, history, max_odom_step_m must be > 0"
                " and min_range_m >= 0"
            )
        self.noise = noise
        self.gate_chi2 = gate_chi2
        self.filter: TeamFilter | None = None
        self.max_wait_s = max_wait_s
        self.max_pending = max_pending
        self.max_robots = max_robots
        self.max_odom_step_m = max_odom_step_m
        self.min_range_m = min_range_m
        self._history = history
        self._odom: dict[int, _Odometry] = {}
        self._members: dict[int, _Member] = {}
        self._pending: list[tuple[float, int, ReplicaRound]] = []
        self._seq = 0
        self.t_s = -math.inf  # the instant the state is at
        self.counters: dict[str, int] = {
            "rounds": 0,
            "ranges_used": 0,
            "ranges_gated": 0,
            "late_rounds": 0,
            "overflow_rounds": 0,
            "unknown_robot": 0,
            "bad_rounds": 0,
            "stale_odometry": 0,
            "odom_jumps": 0,
            "waited_out": 0,
            "bad_robots": 0,
            "short_ranges": 0,
        }

    @property
    def ids(self) -> tuple[int, ...]:
        return () if self.filter is None else self.filter.ids

    def __contains__(self, rid: object) -> bool:
        return rid in self._members

    def add_robot(self, rid: int, pose: Pose3, cov: npt.ArrayLike, stamp_s: float) -> bool:
        """Robot ``rid`` joins the filter at ``pose`` (team frame) and (3, 3) ``cov``, as it
        was at ``stamp_s``; False if it is already in, or the pose or covariance is bad."""
        if rid in self._members:
            return False
        c = np.asarray(cov, np.float64)
        if (
            c.shape != (3, 3)
            or not np.isfinite(c).all()
            or not all(math.isfinite(v) for v in (*pose, stamp_s))
        ):
            self.counters["bad_robots"] += 1
            return False
        if self.filter is None:
            self.filter = TeamFilter({rid: pose}, {rid: c}, self.noise, self.gate_chi2)
            self.t_s = float(stamp_s)
        else:
            self.filter = self.filter.with_robots({rid: pose}, {rid: c})
        self._members[rid] = _Member(self._odometry_of(rid), float(stamp_s))
        return True

    def _odometry_of(self, rid: int) -> _Odometry:
        o = self._odom.get(rid)
        if o is None:
            o = self._odom[rid] = _Odometry(self._history)
        return o

    # -- inputs ------------------------------------------------------------------------------

    def add_odometry(self, rid: int, stamp_s: float, pose: Pose3) -> bool:
        """One raw odometry reading of robot ``rid`` (before or after it joined); False
        (counted) if the reading is not finite or not newer than its last, or the replica
        already keeps ``max_robots`` others."""
        if rid not in self._odom and len(self._odom) >= self.max_robots:
            self.counters["unknown_robot"] += 1
            return False
        if not (math.isfinite(stamp_s) and all(math.isfinite(v) for v in pose)):
            self.counters["stale_odometry"] += 1
            return False
        o = self._odometry_of(rid)
        if not o.add(float(stamp_s), (float(pose[0]), float(pose[1]), float(pose[2]))):
            self.counters["stale_odometry"] += 1
            return False
        return True

    def add_round(self, rnd: ReplicaRound) -> bool:
        """Queue a range round; False (counted) if it is late, malformed or from a robot the
        replica does not hold. Ranges to unknown peers are dropped when it is fused."""
        if rnd.robot not in self._members:
            self.counters["unknown_robot"] += 1
            return False
        k = len(rnd.peers)
        vals = (*rnd.ranges_m, *rnd.sigmas_m, *rnd.t_mid_s, rnd.t_s)
        if (
            k == 0
            or len(rnd.ranges_m) != k
            or len(rnd.sigmas_m) != k
            or len(rnd.t_mid_s) != k
            or not all(math.isfinite(v) for v in vals)
        ):
            self.counters["bad_rounds"] += 1
            return False
        if rnd.t_s < self.t_s:
            self.counters["late_rounds"] += 1
            return False
        if len(self._pending) >= self.max_pending:
            heapq.heappop(self._pending)
            self.counters["overflow_rounds"] += 1
        self._seq += 1
        heapq.heappush(self._pending, (rnd.t_s, self._seq, rnd))
        return True

    # -- processing --------------------------------------------------------------------------

    def _ready(self, t_s: float, now_s: float) -> bool:
        # a robot silent for max_wait_s (gone, or cut off) holds nobody up
        live = now_s - self.max_wait_s
        if all(m.odom.last_s >= t_s or m.odom.last_s < live for m in self._members.values()):
            return True
        if now_s - t_s >= self.max_wait_s:
            self.counters["waited_out"] += 1
            return True
        return False

    def advance(self, now_s: float) -> int:
        """Fuse every queued round whose inputs are complete, in time order; how many."""
        done = 0
        while self._pending and self._ready(self._pending[0][0], now_s):
            _, _, rnd = heapq.heappop(self._pending)
            # a round at the state's own instant is not late: rounds of robots that range in
            # step share their odometry stamp (half of them were dropped so)
            if rnd.t_s < self.t_s:  # a member's late odometry cannot reorder the queue
                self.counters["late_rounds"] += 1
                continue
            self._fuse(rnd)
            done += 1
        return done

    def _predict_all(self, t_s: float) -> None:
        """Every robot predicted by its odometry to ``t_s``, reading by reading (a robot
        without readings up to there goes as far as it has). Stepping at the base's rate, not
        once per round, lets a robot that stood still between readings measure its gyro bias
        (a zero-velocity update): a round's interval is longer than a pseudo-buffer's stop, so
        without it the replica never saw one, and the team's common bias, which ranges cannot
        see, was free to wander (4 robots abreast, exact odometry: 1-17 m in 10 minutes)."""
        for rid, m in self._members.items():
            q = m.odom.at(t_s)
            if q is None:
                continue
            if m.latched is None:
                # from where it was when it joined (its first reading, if that came later)
                t0 = min(max(m.joined_s, m.odom.stamps[0]), t_s)
                m.latched, m.latched_s = m.odom.at(t0), t0
            if t_s <= m.latched_s:
                continue
            ts = m.odom.stamps
            k = bisect.bisect_right(ts, m.latched_s)
            while k < len(ts) and ts[k] < t_s:
                self._step(rid, m, ts[k], m.odom.poses[k])
                k += 1
            self._step(rid, m, t_s, q)
        self.t_s = t_s

    def _step(self, rid: int, m: _Member, t_s: float, q: Pose3) -> None:
        assert self.filter is not None
        assert m.latched is not None
        dt = t_s - m.latched_s
        if dt <= 0.0:
            return
        dx, dy, dth = odometry_increment(m.latched, q)
        if math.hypot(dx, dy) > self.max_odom_step_m:
            self.counters["odom_jumps"] += 1
        else:
            self.filter.predict(rid, dx, dy, dth, dt)
        m.latched, m.latched_s = q, t_s

    def _displacement(self, rid: int, t0_s: float, t1_s: float) -> tuple[float, float]:
        """Robot ``rid``'s motion from ``t0_s`` to ``t1_s`` by its odometry, team frame."""
        assert self.filter is not None
        m = self._members[rid]
        q0, q1 = m.odom.at(t0_s), m.odom.at(t1_s)
        if q0 is None or q1 is None:
            return (0.0, 0.0)
        return odom_displacement(q0, q1, self.filter.pose(rid).theta_rad)

    def _fuse(self, rnd: ReplicaRound) -> None:
        self._predict_all(rnd.t_s)
        known = [j for j, p in enumerate(rnd.peers) if p in self._members and p != rnd.robot]
        self.counters["unknown_robot"] += len(rnd.peers) - len(known)
        keep = [j for j in known if rnd.ranges_m[j] >= self.min_range_m]
        self.counters["short_ranges"] += len(known) - len(keep)
        if not keep:
            return
        peers = [rnd.peers[j] for j in keep]
        offsets = np.empty((len(keep), 2))
        peer_offsets = np.empty((len(keep), 2))
        me_cache: dict[float, tuple[float, float]] = {}
        for row, j in enumerate(keep):
            tm = min(rnd.t_mid_s[j], rnd.t_s)
            me = me_cache.get(tm)
            if me is None:
                me = me_cache[tm] = self._displacement(rnd.robot, tm, rnd.t_s)
            moved = self._displacement(peers[row], tm, rnd.t_s)
            offsets[row] = anchor_at_instant((0.0, 0.0), me, moved)
            peer_offsets[row] = moved
        assert self.filter is not None
        res = self.filter.update_ranges(
            rnd.robot,
            peers,
            np.array([rnd.ranges_m[j] for j in keep]),
            np.array([rnd.sigmas_m[j] for j in keep]),
            offsets,
            peer_offsets_xy=peer_offsets,
        )
        self.counters["rounds"] += 1
        self.counters["ranges_used"] += res.used
        self.counters["ranges_gated"] += res.gated

    # -- outputs -----------------------------------------------------------------------------

    def status(self) -> dict[str, int]:
        """The counters, with the joint filter's own (``filter_``: predictions, zupts, ...)."""
        out = dict(self.counters)
        if self.filter is not None:
            out.update({f"filter_{k}": v for k, v in self.filter.counters.items()})
        return out

    def _filter(self) -> TeamFilter:
        if self.filter is None:
            raise GeometryError("the replica holds no robot yet")
        return self.filter

    def pose(self, rid: int) -> PoseEstimate:
        """Robot ``rid`` at the filter's instant :attr:`t_s`."""
        return self._filter().pose(rid, self.t_s)

    def pose_now(self, rid: int, odom_now: Sequence[float], stamp_s: float) -> PoseEstimate:
        """Robot ``rid`` at its odometry reading ``odom_now``: the filter's estimate at
        :attr:`t_s` moved on by the odometry since then."""
        p = self._filter().pose(rid, self.t_s)
        m = self._members[rid]
        q0 = m.odom.at(self.t_s) if m.latched is not None else None
        if q0 is None:
            return PoseEstimate(p.x_m, p.y_m, p.theta_rad, p.covariance, "fix", stamp_s, 0)
        q1 = (float(odom_now[0]), float(odom_now[1]), float(odom_now[2]))
        dth = wrap_angle(q1[2] - q0[2])
        th = wrap_angle(p.theta_rad + dth)
        dx, dy = odom_displacement(q0, q1, th)
        if math.hypot(dx, dy) > self.max_odom_step_m:
            dx, dy, th = 0.0, 0.0, p.theta_rad
        return PoseEstimate(p.x_m + dx, p.y_m + dy, th, p.covariance, "fix", stamp_s, 0)
