"""The robot daemon: Algorithm 1 of the paper as structured asyncio.

One :class:`Agent` runs on each robot. Its ``run`` method owns one TaskGroup with named tasks:

- ``radio-receive``: neighbours' coordinates (Algorithm 1 line 3);
- ``membership``: liveliness of the team; the TDMA schedule re-forms over the robots alive;
- ``odometry``: wheel odometry into the Localizer, and the pose history scans are matched to;
- ``tdma-window``: in this robot's window, drive, range to the robots standing still and
  trilaterate through the Localizer (lines 4-8); it falls back to odometry with < 3 anchors;
- ``lidar``: each scan updates the map only if a pose estimate lies within ``sync_timeout_s``
  (100 ms in the paper) of the scan's stamp (lines 9-10);
- ``publish-pose`` (10 Hz) and ``publish-map`` (changed tiles, 1 Hz) (line 11);
- ``map-queryable``: serves tiles newer than what a sink holds.

The devices come in through ``teamd.io.base`` interfaces, so simulation or hardware is chosen by
configuration alone.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from teamd.config import AgentConfig
from teamd.drive import DriveParams, drive_command
from teamd.errors import DeviceError, GeometryError, ScheduleError, TeamdError, WireError
from teamd.grid import GridConfig, OccupancyGrid
from teamd.io.base import Lidar, MotorBase, Odometry, RangeReading, RangingRadio, Scan
from teamd.localize import (
    Localizer,
    OdomNoise,
    PoseEstimate,
    PoseHistory,
    RangeBias,
    anchor_at_instant,
    burst_sigma,
    odom_displacement,
    select_anchors,
    trilaterate,
    wrap_angle,
)
from teamd.mesh import Mesh, Overflow, Query
from teamd.replica import ReplicaRound, TeamReplica
from teamd.scanaid import ScanAligner, without_along_track
from teamd.tdma_clock import Clock, ScheduleLimits, Slot, TdmaSchedule, TdmaTimer
from teamd.teamfilter import TeamFilter, TeamMember
from teamd.teaminit import RangeMatrix, heading_and_handedness
from teamd.tilestore import TileStore
from teamd.wire import (
    DropCounter,
    Keys,
    Message,
    OdomMsg,
    PoseMsg,
    RangeObs,
    RangesMsg,
    TeamStateMsg,
    TileMsg,
    TileRequest,
    decode,
    encode,
    try_decode,
)

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

__all__ = ["Agent", "AgentDevices", "NeighbourTable", "PoseHistory"]


@dataclass
class AgentDevices:
    radio: RangingRadio
    lidar: Lidar
    base: MotorBase


_UNKNOWN_VAR_M2 = 1e6  # a position variance that says "not placed yet"
# a peer that moved more than this while a calibration range was taken was not where it said
_BIAS_STILL_M = 0.02
_MAX_ANCHOR_VAR_M2 = 25.0  # neighbours less certain than 5 m are not used as anchors


@dataclass(frozen=True, slots=True)
class Neighbour:
    robot_id: int
    xy: tuple[float, float]
    cov_xy: tuple[float, float, float, float]
    moving: bool
    source: str
    stamp_s: float
    received_s: float
    mirrored: bool = False
    theta_var: float = 0.05**2

    def cov3(self) -> FloatArray:
        """The (3, 3) pose covariance: the reported position block, the heading variance."""
        c = self.cov_xy
        return np.array([[c[0], c[1], 0.0], [c[2], c[3], 0.0], [0.0, 0.0, self.theta_var]])

    def in_frame(self, mirrored: bool) -> Neighbour:
        """This neighbour's coordinates in a frame of the given handedness."""
        if self.mirrored == mirrored:
            return self
        c = self.cov_xy
        return Neighbour(
            self.robot_id, (-self.xy[0], self.xy[1]), (c[0], -c[1], -c[2], c[3]), self.moving,
            self.source, self.stamp_s, self.received_s, mirrored, self.theta_var,
        )  # fmt: skip


class NeighbourTable:
    """The latest coordinates of every other robot, as received over the radio."""

    def __init__(self) -> None:
        self._by_id: dict[int, Neighbour] = {}
        # recent positions per robot, for anchors that move while they are ranged (concurrent
        # mode: one UWBRange takes 0.5 s)
        self._tracks: dict[int, PoseHistory] = {}

    def update(self, msg: PoseMsg, received_s: float) -> None:
        old = self._by_id.get(msg.robot)
        if old is not None and old.stamp_s > msg.t:
            return  # at-least-once delivery may reorder; keep the newest
        self._tracks.setdefault(msg.robot, PoseHistory(maxlen=64)).append(
            msg.t, (msg.x, msg.y, msg.theta)
        )
        c = msg.cov
        self._by_id[msg.robot] = Neighbour(
            msg.robot, (msg.x, msg.y), (c[0], c[1], c[3], c[4]), msg.moving, msg.source,
            msg.t, received_s, msg.mirrored, c[8],
        )  # fmt: skip

    def forget(self, robot_id: int) -> None:
        self._by_id.pop(robot_id, None)
        self._tracks.pop(robot_id, None)

    def position_at(self, robot_id: int, t_s: float, mirrored: bool) -> tuple[float, float] | None:
        """Where ``robot_id`` was at ``t_s`` (interpolated, within 0.5 s of a report), in a frame
        of the given handedness."""
        nb, track = self._by_id.get(robot_id), self._tracks.get(robot_id)
        if nb is None or track is None:
            return None
        p = track.at(t_s, 0.5)
        if p is None:
            return None
        return (-p[0], p[1]) if nb.mirrored != mirrored else (p[0], p[1])

    def get(self, robot_id: int) -> Neighbour | None:
        return self._by_id.get(robot_id)

    def latest_pose(self, robot_id: int, mirrored: bool) -> tuple[float, float, float] | None:
        """The newest reported (x, y, θ) of ``robot_id`` in a frame of the given handedness."""
        nb, track = self._by_id.get(robot_id), self._tracks.get(robot_id)
        if nb is None or track is None:
            return None
        p = track.at(nb.stamp_s, 0.0)
        if p is None:
            return None
        return (-p[0], p[1], wrap_angle(math.pi - p[2])) if nb.mirrored != mirrored else p

    def anchors(
        self,
        now_s: float,
        alive: set[int],
        exclude: int,
        max_age_s: float,
        mirrored: bool = False,
        include_moving: bool = False,
    ) -> list[Neighbour]:
        """Neighbours usable as instantaneous anchors: alive, placed, standing still (unless
        ``include_moving``), recently heard; in the caller's handedness."""
        return [
            n.in_frame(mirrored)
            for rid, n in sorted(self._by_id.items())
            if rid != exclude
            and rid in alive
            and (include_moving or not n.moving)
            and now_s - n.received_s <= max_age_s
            and n.cov_xy[0] + n.cov_xy[3] <= _MAX_ANCHOR_VAR_M2
        ]

    def any_mirrored(self) -> bool:
        return any(n.mirrored for n in self._by_id.values())

    def __len__(self) -> int:
        return len(self._by_id)


@dataclass(frozen=True, slots=True)
class _Obs:
    nb: Neighbour
    mean_m: float
    spread_m: float
    n: int
    t_mid_s: float
    stamp_s: float


# odometry readings per OdomMsg: 5 Hz at the base's 20 Hz; a round waits up to this long for
# the others' odometry to reach it
_ODOM_BATCH = 4
_HANDOVER_REAL_S = 0.1  # the least real time a mover waits for its predecessor's joint state
# below these the base counts as at rest: well under a Burger's slowest drive, ~10 encoder
# ticks per 50 ms poll (a holding servo jitters one or two), far over the gyro's noise
_REST_MPS = 5e-3
_REST_RADPS = 0.02


@dataclass
class AgentCounters:
    fixes: int = 0
    fallbacks: int = 0
    ranges_ok: int = 0
    ranges_missing: int = 0
    bias_ranges_skipped: int = 0  # range-bias calibration: the peer moved (or went unheard)
    scans: int = 0
    scans_integrated: int = 0
    scans_unsynced: int = 0
    scans_skipped_static: int = 0
    scans_before_init: int = 0
    unknown_robots: int = 0
    poses_not_alive: int = 0  # pose reports from robots without a liveliness token, ignored
    lidar_aid_matches: int = 0  # scans matched to the own map (lidar_aid_hz)
    lidar_aid_fused: int = 0  # of them, constraints the joint filter took
    poses_sent: int = 0
    tiles_sent: int = 0
    queries_served: int = 0
    device_errors: int = 0
    schedule_reforms: int = 0
    team_rounds: int = 0  # rounds fused into the joint team filter
    team_handover_late: int = 0  # own windows begun without the predecessor's joint state
    team_settle_late: int = 0  # hand-overs sent before the base reported rest
    team_refreshed: int = 0  # robots of a stale joint state replaced by fresher reports
    team_states_sent: int = 0
    team_states_adopted: int = 0
    team_states_bad: int = 0
    team_rebuilds: int = 0


def _odom_noise(config: AgentConfig) -> OdomNoise:
    """The motion model of this robot's filters: its heading source and systematic priors."""
    base = OdomNoise() if config.odom_heading == "imu" else OdomNoise.wheels()
    return replace(
        base,
        scale_sigma=config.odom_scale_sigma,
        gyro_bias_sigma_radps=config.gyro_bias_sigma_radps,
        bias_walk_radps=config.gyro_bias_walk_radps,
    )


class Agent:
    """One robot's TEAM daemon."""

    def __init__(
        self,
        config: AgentConfig,
        devices: AgentDevices,
        mesh: Mesh,
        clock: Clock,
        *,
        initial_pose: tuple[float, float, float] | None = None,
    ) -> None:
        self.config = config
        self.id = config.robot_id
        self.devices = devices
        self.mesh = mesh
        self.clock = clock
        self.keys = Keys(config.team)
        pose0 = initial_pose if initial_pose is not None else config.initial_pose
        # Unknown initial positions: the frame comes from pairwise ranges in the first cycle;
        # until then the pose is published with an "unknown" covariance so nobody uses it.
        self.frame_known = pose0 is not None
        self.heading_known = self.frame_known and config.initial_heading_known
        if pose0 is None:
            pose0 = (0.0, 0.0, 0.0)
            cov0 = np.diag([_UNKNOWN_VAR_M2, _UNKNOWN_VAR_M2, math.pi**2])
        else:
            sxy = config.initial_sigma_m
            sth = config.initial_heading_sigma_rad if self.heading_known else math.pi
            cov0 = np.diag([sxy**2, sxy**2, sth**2])
        # estimator "team": the joint filter travels from mover to mover (teamd.teamfilter);
        # the robot's own EKF still gives its live pose while it drives
        self.uses_team = config.estimator == "team" and config.mode == "tdma"
        # estimator "team" in concurrent mode: every robot runs a replica of the whole team's
        # filter on everyone's raw odometry and ranges (teamd.replica)
        self.uses_replica = config.estimator == "team" and config.mode == "concurrent"
        self.replica: TeamReplica | None = None  # set in __init__'s end, with the localizer
        self._odom_out: list[tuple[float, tuple[float, float, float]]] = []
        self.team: TeamFilter | None = None
        self._team_t = -math.inf  # team time of the joint state held
        self._team_me: TeamMember | None = None  # set during this robot's own window
        self._team_news = asyncio.Event()  # a newer joint state was adopted
        self._range_s = 0.5  # the last range's duration: a team round must end in the window
        self._aligner = (
            ScanAligner() if self.uses_team and config.lidar_aid_hz > 0 else None
        )  # the LiDAR aid: scans matched to the own map while driving
        self._aid_next_s = -math.inf
        self.localizer = Localizer(
            pose0,
            estimator="ekf" if config.estimator == "team" else config.estimator,
            stamp_s=clock.now(),
            initial_cov=cov0,
            odom_noise=_odom_noise(config),
        )
        if self.uses_replica:
            self.replica = TeamReplica(
                self.localizer.odom_noise, max_odom_step_m=self.localizer.max_odom_step_m
            )
        self.ready = self.heading_known
        self.mirrored = False
        self.bias: RangeBias | None = None
        self.bias_estimate_m: float | None = None
        self.init_frame: dict[int, tuple[float, float]] | None = None
        self.init_heading_rad: float | None = None
        self.grid = OccupancyGrid(GridConfig(resolution_m=config.grid_resolution_m))
        # The robot's own map survives a restart (systemd Restart=on-failure): tiles resume at
        # their saved versions, so the sink, which ignores versions it holds, takes the new ones.
        self._store = TileStore(config.state_dir / "map") if config.state_dir else None
        if self._store is not None:
            for robot, tkey, version, data in self._store.load():
                if robot == self.id:
                    self.grid.restore_tile(tkey, data, version)
        self.history = PoseHistory()
        # Raw wheel odometry (its own frame): displacements over a ranging round come from
        # here, free of the jumps fixes put into the estimate's history.
        self._odo_history = PoseHistory()
        self.history.append(clock.now(), pose0)
        self.neighbours = NeighbourTable()
        self.drops = DropCounter()
        self.counters = AgentCounters()
        members = set(config.team_members) | {self.id}
        self._matrix = RangeMatrix(sorted(members))
        self.alive: set[int] = {self.id}
        self._expected = members
        limits = ScheduleLimits(range_samples=config.ranging_samples)
        self.schedule = TdmaSchedule(
            sorted(members),
            window_s=config.window_s,
            buffer_s=config.buffer_s,
            mode=config.mode,
            limits=limits,
        )
        self._timer = TdmaTimer(lambda: self.schedule, clock, self.id)
        # Initialisation always takes turns, even in concurrent mode: anchors must stand still.
        self._init_schedule = TdmaSchedule(
            sorted(members), window_s=config.window_s, buffer_s=config.buffer_s, limits=limits
        )
        self.moving = False
        self._latest_scan: Scan | None = None
        self._last_integrated: tuple[float, float, float] | None = None
        self._pose_seq = 0
        self._pose_t = -math.inf  # the last report's stamp: reports never go back in time
        self._window = 0
        self._last_stop_window: int | None = None
        self.drive = DriveParams(max_v_mps=devices.base.max_v_mps)
        self._waypoint = 0

    # -- public state -------------------------------------------------------------------------
    @property
    def pose(self) -> PoseEstimate:
        return self.localizer.pose

    def status(self) -> dict[str, object]:
        p = self.pose
        return {
            "robot": self.id,
            "pose": [p.x_m, p.y_m, p.theta_rad],
            "source": p.source,
            "alive": sorted(self.alive),
            "moving": self.moving,
            "tiles": len(self.grid.tiles),
            "range_bias_m": self.bias_estimate_m,
            "range_bias_applied": self.bias is not None,
            "counters": dict(self.counters.__dict__),
            "drops": self.drops.as_dict(),
            "team_filter": {} if self.team is None else dict(self.team.counters),
            "replica": {} if self.replica is None else self.replica.status(),
        }

    # -- the daemon ---------------------------------------------------------------------------
    async def run(self) -> None:
        """Run until cancelled. Leaving, even on error, stops the motors."""
        token = self.mesh.liveliness_token(self.keys.alive(self.id))
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._radio_receive(), name=f"r{self.id}-radio-receive")
                tg.create_task(self._ranges_receive(), name=f"r{self.id}-ranges-receive")
                if self.uses_team:
                    tg.create_task(self._team_receive(), name=f"r{self.id}-team-receive")
                if self.uses_replica:
                    tg.create_task(self._replica_receive(), name=f"r{self.id}-replica-receive")
                    tg.create_task(self._replica_run(), name=f"r{self.id}-replica")
                tg.create_task(self._membership(), name=f"r{self.id}-membership")
                tg.create_task(self._odometry(), name=f"r{self.id}-odometry")
                tg.create_task(self._tdma_window(), name=f"r{self.id}-tdma-window")
                tg.create_task(self._lidar(), name=f"r{self.id}-lidar")
                tg.create_task(self._publish_pose(), name=f"r{self.id}-publish-pose")
                tg.create_task(self._publish_map(), name=f"r{self.id}-publish-map")
                tg.create_task(self._map_queryable(), name=f"r{self.id}-map-queryable")
        finally:
            token.undeclare()
            await self._safe_stop()

    # -- radio receive (Algorithm 1 line 3) ---------------------------------------------------
    async def _valid_messages(self, key_expr: str, overflow: Overflow) -> AsyncIterator[Message]:
        """Decoded messages on ``key_expr``; invalid ones are dropped and counted by reason."""
        sub = self.mesh.subscribe(key_expr, maxsize=256, overflow=overflow)
        async with sub:
            async for sample in sub:
                msg = try_decode(sample.key, sample.payload, self.keys, self.drops)
                if msg is not None:
                    yield msg

    async def _radio_receive(self) -> None:
        async for msg in self._valid_messages(self.keys.all_poses(), Overflow.LATEST_PER_KEY):
            if isinstance(msg, PoseMsg) and msg.robot != self.id:
                if msg.robot not in self.alive:
                    # its liveliness token is gone (or not seen yet): a late report from a
                    # dead robot must not bring it back as an anchor; the next one will do
                    self.counters.poses_not_alive += 1
                    continue
                self.neighbours.update(msg, self.clock.now())

    async def _ranges_receive(self) -> None:
        """The team's initialisation ranges (window 0), for the pairwise-range frame; later
        rounds feed the concurrent-mode replica."""
        async for msg in self._valid_messages(self.keys.all_ranges(), Overflow.DROP_OLDEST):
            if not isinstance(msg, RangesMsg) or msg.robot == self.id:
                continue
            if msg.window == 0:
                for o in msg.anchors:
                    self._matrix.add(msg.robot, o.peer, o.mean_m)
            elif self.replica is not None:
                self.replica.add_round(self._replica_round(msg.robot, msg.t, msg.anchors))

    # -- the concurrent-mode replica (estimator "team", mode "concurrent") ----------------------
    def _replica_round(self, robot: int, t_s: float, a: Sequence[RangeObs]) -> ReplicaRound:
        """A robot's round, as it publishes it, as the replica's input (this robot's own and
        everyone else's alike): each range's sigma from its burst
        (:func:`teamd.localize.burst_sigma`) times ``team_moving_sigma_factor`` (everyone
        drives: every round is a moving one, and counts as one in TDMA does), its instant the
        sampling midpoint (the round's for a sender without one)."""
        return ReplicaRound(
            robot=robot,
            t_s=t_s,
            peers=tuple(o.peer for o in a),
            ranges_m=tuple(o.mean_m for o in a),
            sigmas_m=tuple(
                burst_sigma(o.spread_m, o.n, self.config.uwb_sigma_m)
                * self.config.team_moving_sigma_factor
                for o in a
            ),
            t_mid_s=tuple(t_s if o.t_mid is None else o.t_mid for o in a),
        )

    async def _replica_receive(self) -> None:
        async for msg in self._valid_messages(self.keys.all_odom(), Overflow.DROP_OLDEST):
            if isinstance(msg, OdomMsg) and msg.robot != self.id and self.replica is not None:
                rep = self.replica
                for t, q in zip(msg.stamps, msg.poses, strict=True):
                    rep.add_odometry(msg.robot, t, q)
                if self.ready and msg.robot not in rep:
                    self._replica_join(msg.robot)
                self._replica_step()

    def _replica_join(self, rid: int) -> bool:
        """Robot ``rid`` joins the replica where its latest report put it."""
        assert self.replica is not None
        nb = self.neighbours.get(rid)
        q = self.neighbours.latest_pose(rid, self.mirrored)
        if nb is None or q is None or rid not in self.alive:
            return False
        nb = nb.in_frame(self.mirrored)
        if self.replica.add_robot(rid, q, nb.cov3(), nb.stamp_s):
            self.counters.team_rebuilds += 1
            return True
        return False

    def _replica_start(self) -> None:
        """The initialised team goes into the replica: this robot where it stands, the others
        where their reports put them (the rest join when their odometry arrives)."""
        rep = self.replica
        assert rep is not None
        p = self.pose
        rep.add_robot(self.id, (p.x_m, p.y_m, p.theta_rad), p.covariance, p.stamp_s)
        for rid in sorted(self.alive - {self.id}):
            self._replica_join(rid)

    async def _replica_run(self) -> None:
        """Fuse what is complete: here for rounds held up by a silent robot (new odometry
        triggers the rest)."""
        rep = self.replica
        assert rep is not None
        while True:
            await self.clock.sleep(rep.max_wait_s / 2)
            self._replica_step()

    def _replica_step(self) -> None:
        """Fuse what is complete; the live pose then follows the replica, moved on to the
        latest odometry."""
        rep = self.replica
        if rep is None or not rep.advance(self.clock.now()) or self.id not in rep:
            return
        stamp = self.localizer.pose.stamp_s  # the latest odometry both took
        odom = self._odo_history.at(stamp, 1.0)
        if odom is None:
            return
        p = rep.pose_now(self.id, odom, stamp)
        self.localizer.reset((p.x_m, p.y_m, p.theta_rad), p.covariance, stamp, "fix")
        self.history.append(stamp, (p.x_m, p.y_m, p.theta_rad))
        self.counters.team_rounds = rep.counters["rounds"]

    # -- the joint team filter (estimator "team") -------------------------------------------------
    async def _team_receive(self) -> None:
        async for msg in self._valid_messages(self.keys.all_team_states(), Overflow.LATEST_PER_KEY):
            if isinstance(msg, TeamStateMsg):
                self.adopt_team_state(msg)

    def adopt_team_state(self, msg: TeamStateMsg) -> bool:
        """Adopt the newest joint state another robot published at the end of its window;
        a bad one (non-finite or asymmetric covariance, robots outside the configured team)
        is counted in ``team_states_bad`` and dropped. True when adopted."""
        if msg.robot == self.id or msg.t <= self._team_t:
            return False
        if self.config.team_members and not set(msg.ids) <= self._expected:
            self.counters.team_states_bad += 1
            log.warning("robot %d: team state from %d names robots outside the team %s",
                        self.id, msg.robot, sorted(self._expected))  # fmt: skip
            return False
        n = len(msg.mean)
        try:
            cov = np.frombuffer(msg.cov, dtype="<f8").reshape(n, n)
            f = TeamFilter.from_state(msg.ids, msg.mean, cov, self.localizer.odom_noise)
        except (GeometryError, ValueError) as exc:
            self.counters.team_states_bad += 1
            log.warning("robot %d: team state from %d dropped: %s", self.id, msg.robot, exc)
            return False
        if self._team_me is not None:
            return False  # this robot's own window: its state is the newest
        if self.team is not None:
            f.counters = self.team.counters  # cumulative over the states this robot held
        self.team, self._team_t = f, msg.t
        self.counters.team_states_adopted += 1
        self._team_news.set()
        if self.id in f and not self.moving:
            # a sender that missed this robot's last window holds it where it was before
            self._team_refresh_self(f)
            self._take_team_pose()
        return True

    def _team_refresh_self(self, f: TeamFilter) -> None:
        p = self.pose
        if f.refresh(self.id, (p.x_m, p.y_m, p.theta_rad), p.covariance):
            self.counters.team_refreshed += 1

    def _take_team_pose(self, stamp_s: float | None = None) -> None:
        """This robot's own estimate becomes its block of the joint state, at ``stamp_s`` (by
        default the instant of the odometry both filters last took: a later stamp on an
        older odometry would let the next reading count as older than the pose)."""
        assert self.team is not None
        p = self.team.pose(self.id)
        t = self.localizer.pose.stamp_s if stamp_s is None else stamp_s
        self.localizer.reset((p.x_m, p.y_m, p.theta_rad), p.covariance, t, "fix")
        self.history.append(t, (p.x_m, p.y_m, p.theta_rad))

    async def _team_begin(self, slot: Slot) -> None:
        """At the start of this robot's window: wait (bounded) for the joint state its
        predecessor published at the end of its window, grow it by robots it lacks, and put
        in this robot's own gyro bias, which it measured while standing."""
        since = slot.start_s - self.config.window_s  # the predecessor's window began then
        if len(self.alive) > 1 and self._team_t < since:
            # at least _HANDOVER_REAL_S of real time: a simulation 20x faster than real time
            # leaves the radio 25 ms for 0.5 s, and a busy machine's event loop misses that
            wait_s = max(
                self.config.team_handover_wait_s, _HANDOVER_REAL_S / self.clock.real_s(1.0)
            )
            wait_s = min(wait_s, 0.5 * (self.config.window_s - self.config.buffer_s))
            deadline = self.clock.now() + wait_s
            while self._team_t < since and self.clock.now() < deadline:
                self._team_news.clear()
                try:
                    await self.clock.wait_for(self._team_news.wait(), deadline - self.clock.now())
                except TimeoutError:
                    break
            if self._team_t < since:
                self.counters.team_handover_late += 1
        members = {self.id} | {
            rid for rid in self.alive - {self.id} if self.neighbours.get(rid) is not None
        }
        f = self.team
        new = members if f is None else members - set(f.ids)
        if new:
            poses: dict[int, tuple[float, float, float]] = {}
            covs: dict[int, FloatArray] = {}
            for rid in new:
                nb = self.neighbours.get(rid)
                if rid == self.id or nb is None:
                    p = self.pose
                    poses[rid], covs[rid] = (p.x_m, p.y_m, p.theta_rad), np.asarray(p.covariance)
                else:
                    nb = nb.in_frame(self.mirrored)
                    poses[rid] = (nb.xy[0], nb.xy[1], 0.0)
                    covs[rid] = nb.cov3()
            f = (
                TeamFilter(poses, covs, self.localizer.odom_noise)
                if f is None
                else f.with_robots(poses, covs)
            )
            self.team = f
            self.counters.team_rebuilds += 1
        assert f is not None  # this robot is always a member
        # a state that missed a window holds that robot where it was before it drove: the
        # robots' own latest reports say where they stand
        self._team_refresh_self(f)
        for rid in f.ids:
            # every other robot stands now; a report sent while it still drove (the last one
            # before its window ended) is still far closer than a state that missed the window
            nb = self.neighbours.get(rid) if rid != self.id else None
            if nb is None:
                continue
            nb = nb.in_frame(self.mirrored)
            if f.refresh(rid, (nb.xy[0], nb.xy[1], 0.0), nb.cov3(), keep_heading=True):
                self.counters.team_refreshed += 1
        b, var_b, _, _ = self.localizer.systematic()
        f.set_bias(self.id, b, var_b)
        odom = await self._odometry_now()
        self._team_me = TeamMember(f, self.id)
        # the joint filter latches here; the per-robot one already has this reading or a newer
        self._team_me.predict((odom.x_m, odom.y_m, odom.theta_rad), odom.stamp_s)

    async def _team_settle(self, end_s: float) -> None:
        """Bring the joint filter to where this robot came to rest before it is handed over.

        The odometry task predicts at its own rate, so the last prediction is up to one period
        old when the drive stops, and a real base decelerates after that. Handed over there,
        every window left the mover a few centimetres behind itself in the team's eyes, always
        along its drive: the next movers trilaterated against that and the whole team drifted
        with it (lavatube, 25 min: every robot 0.7 m off at the end, all the same way).
        """
        assert self._team_me is not None
        period = 1.0 / self.config.odom_rate_hz
        # half of what is left of the buffer: the hand-over must still reach the next mover
        deadline = self.clock.now() + 0.5 * max(0.0, end_s - self.clock.now())
        while True:
            odom = await self._read_odometry_within(period, "settle")
            if odom is not None:
                self._apply_odometry(odom)
                still = abs(odom.v_mps) < _REST_MPS and abs(odom.w_radps) < _REST_RADPS
                if still:
                    return
            if self.clock.now() >= deadline:
                self.counters.team_settle_late += 1
                return
            await self.clock.sleep(min(period, max(0.0, deadline - self.clock.now())))

    def _team_end(self, stamp_s: float) -> None:
        f = self.team
        if f is None:
            return
        ids, mean, cov = f.state()
        msg = TeamStateMsg(
            robot=self.id, t=stamp_s, ids=ids, mean=tuple(float(v) for v in mean),
            cov=np.ascontiguousarray(cov, dtype="<f8").tobytes(),
        )  # fmt: skip
        self.mesh.put(self.keys.team_state(self.id), encode(msg))
        self._team_t = stamp_s
        self.counters.team_states_sent += 1

    # -- membership ---------------------------------------------------------------------------
    async def _membership(self) -> None:
        async for key, alive in self.mesh.watch_liveliness(self.keys.all_alive()):
            try:
                rid = self.keys.robot_of(key)
            except WireError as exc:
                self.drops.count(exc)
                continue
            if self.config.team_members and rid not in self._expected:
                # A token for a robot outside the configured team gets no windows.
                self.counters.unknown_robots += 1
                continue
            before = set(self.alive)
            if alive:
                self.alive.add(rid)
            elif rid != self.id:
                self.alive.discard(rid)
                self.neighbours.forget(rid)
            if self.alive != before:
                self._reform()

    def _reform(self) -> None:
        members = sorted(self.alive | ({self.id}))
        self.schedule = self.schedule.reform(members, self.clock.now())
        self._timer.notify_schedule_changed()
        self.counters.schedule_reforms += 1
        log.info("robot %d: schedule re-formed over %s", self.id, members)

    # -- odometry -----------------------------------------------------------------------------
    async def _odometry(self) -> None:
        period = 1.0 / self.config.odom_rate_hz
        while True:
            try:
                odom = await self.devices.base.read_odometry(timeout_s=None)
            except (DeviceError, TimeoutError) as exc:
                self.counters.device_errors += 1
                log.debug("robot %d odometry: %s", self.id, exc)
                await self.clock.sleep(period)
                continue
            self._apply_odometry(odom)
            await self.clock.sleep(period)

    async def _read_odometry_within(self, timeout_s: float, what: str) -> Odometry | None:
        """One odometry reading within ``timeout_s`` of team time; None (a device error,
        counted) if the base does not give one."""
        try:
            return await self.clock.wait_for(
                self.devices.base.read_odometry(timeout_s=None), timeout_s
            )
        except (DeviceError, TimeoutError) as exc:
            self.counters.device_errors += 1
            log.debug("robot %d odometry for %s: %s", self.id, what, exc)
            return None

    def _apply_odometry(self, odom: Odometry) -> None:
        """One odometry reading into every estimator this robot runs, and its histories. The
        odometry task, the ranging rounds and the settle all go through here, so during a
        window the per-robot filter and the joint one stay at the same reading (a reset of one
        to the other's pose is then consistent)."""
        q = (odom.x_m, odom.y_m, odom.theta_rad)
        self._odo_history.append(odom.stamp_s, q)
        if self.replica is not None and self.replica.add_odometry(self.id, odom.stamp_s, q):
            self._odom_out.append((odom.stamp_s, q))
            if len(self._odom_out) >= _ODOM_BATCH:
                self._flush_odometry()
        est = self.localizer.predict(q, odom.stamp_s)
        if self._team_me is not None:
            self._team_me.predict(q, odom.stamp_s)
        self.history.append(est.stamp_s, (est.x_m, est.y_m, est.theta_rad))

    def _flush_odometry(self) -> None:
        out, self._odom_out = self._odom_out, []
        msg = OdomMsg(
            robot=self.id, stamps=tuple(t for t, _ in out), poses=tuple(q for _, q in out)
        )
        self.mesh.put(self.keys.odom(self.id), encode(msg))

    # -- initialisation (paper §III-A) --------------------------------------------------------
    async def _own_init_window(self, need_s: float) -> float:
        """Wait for a turn of this robot with at least ``need_s`` left; returns its end."""
        if need_s > self.config.window_s:
            raise ScheduleError(
                f"robot {self.id}: an initialisation step needs {need_s:.2f} s, longer than "
                f"the {self.config.window_s} s TDMA window"
            )
        while True:
            sched = self._init_schedule.reform(sorted(self.alive | {self.id}), self.clock.now())
            now = self.clock.now()
            start_s, end_s = sched.next_window(self.id, now)
            if start_s > now:
                await self.clock.sleep_until(start_s)
            if end_s - self.clock.now() >= need_s:
                return end_s
            await self.clock.sleep_until(end_s)

    async def _range_all(self, end_s: float) -> list[RangeReading]:
        """Average ranges to every alive robot (it stands still: it is not its turn)."""
        out = []
        for peer in sorted(self.alive - {self.id}):
            if self.clock.now() >= end_s:
                break
            r = await self._read_range(peer)
            if r is not None:
                out.append(r)
        return out

    def _ranging_time_s(self, n: int) -> float:
        return n * self.config.ranging_samples / 20.0 + 0.2

    def _init_need_s(self, n: int) -> float:
        """Ranging time for n peers, capped at one window: a large team ranges to the peers
        that fit in the turn (``_range_all`` stops at the window's end)."""
        return min(self._ranging_time_s(n), self.config.window_s - self.config.buffer_s)

    async def _init_frame(self) -> None:
        """Unknown initial positions: range to everyone, share, and build the frame."""
        n_peers = len(self.alive) - 1
        end_s = await self._own_init_window(self._init_need_s(n_peers))
        obs = await self._range_all(end_s)
        for r in obs:
            self._matrix.add(self.id, r.peer_id, r.mean_m)
        self.mesh.put(
            self.keys.ranges(self.id),
            encode(
                RangesMsg(
                    robot=self.id, t=self.clock.now(), window=0, x=0.0, y=0.0, theta=0.0,
                    anchors=tuple(RangeObs(peer=r.peer_id, mean_m=r.mean_m,
                                           spread_m=r.spread_m, n=r.n_samples) for r in obs),
                )
            ),
        )  # fmt: skip
        deadline = self.clock.now() + 3.0 * self._init_schedule.cycle_s
        while not self._matrix.complete() and self.clock.now() < deadline:
            await self.clock.sleep(0.2)
        try:
            frame = self._matrix.frame()
        except GeometryError as exc:
            raise TeamdError(f"robot {self.id}: cannot build the team frame: {exc}") from exc
        self.init_frame = frame
        x, y = frame[self.id]
        if self.neighbours.any_mirrored():
            self.mirrored, x = True, -x
        self.localizer.reset(
            (x, y, 0.0), np.diag([0.1**2, 0.1**2, math.pi**2]), self.clock.now(), "init"
        )
        self.frame_known = True
        log.info("robot %d: team frame from %d pairs: at (%.2f, %.2f)",
                 self.id, self._matrix.measured_pairs(), x, y)  # fmt: skip

    async def _wait_team_init(self) -> None:
        """Concurrent mode: stand until the robots after this one in the initialisation turns
        have had theirs. They range to this robot as an anchor at a known place; driving off
        after its own turn made the last lava-tube robot calibrate against moving peers."""
        sched = self._init_schedule.reform(sorted(self.alive | {self.id}), self.clock.now())
        last = max(sched.members)
        if last == self.id:
            return
        _, end_s = sched.next_window(last, self.clock.now())
        if end_s - self.clock.now() <= sched.cycle_s:
            await self.clock.sleep_until(end_s)

    async def _init_bias(self) -> None:
        """Known initial positions: estimate the UWB range offset from the known distances."""
        n_peers = len(self.alive) - 1
        if n_peers < 1:
            return
        end_s = await self._own_init_window(self._init_need_s(n_peers))
        me = self.pose.xy
        rb = RangeBias(mode=self.config.range_bias if self.config.range_bias != "off" else "global")
        errs, ses = [], []
        for r in await self._range_all(end_s):
            # The known distance holds only to a peer that stood while the range was taken: in
            # concurrent mode the first robots drive off while the last ones calibrate, and a
            # peer 0.14 m on from its report made a lava-tube robot add 0.14 m to every range.
            t0_s = 2.0 * r.mid_s - r.stamp_s
            a0 = self.neighbours.position_at(r.peer_id, t0_s, self.mirrored)
            a1 = self.neighbours.position_at(r.peer_id, r.stamp_s, self.mirrored)
            if a0 is None or a1 is None or math.dist(a0, a1) > _BIAS_STILL_M:
                self.counters.bias_ranges_skipped += 1
                continue
            true_m = math.dist(me, a1)
            rb.add(self.id, r.peer_id, r.mean_m, true_m)
            errs.append(r.mean_m - true_m)
            ses.append(burst_sigma(r.spread_m, r.n_samples, self.config.uwb_sigma_m))
        if not errs:
            return
        rb.fit()
        b = float(np.median(errs))
        se = float(np.sqrt(np.mean(np.square(ses))) / math.sqrt(len(errs)))
        self.bias_estimate_m = b
        # A correction smaller than its own noise would only add error.
        if abs(b) > 3.0 * se:
            self.bias = rb
        log.info("robot %d: range bias %.3f m (se %.3f m, %s)", self.id, b, se,
                 "applied" if self.bias else "not significant")  # fmt: skip

    async def _static_fix(self, end_s: float) -> tuple[float, float] | None:
        anchors = self.neighbours.anchors(
            self.clock.now(), self.alive, self.id, self.config.anchor_max_age_s, self.mirrored
        )
        obs = []
        for nb in anchors:
            if self.clock.now() >= end_s:
                break
            r = await self._read_range(nb.robot_id)
            if r is not None:
                obs.append((nb.xy, self._unbiased(nb.robot_id, r.mean_m), r.spread_m, r.n_samples))
        if len(obs) < 3:
            return None
        fix = trilaterate(
            np.array([o[0] for o in obs]),
            np.array([o[1] for o in obs]),
            np.array([burst_sigma(o[2], o[3], self.config.uwb_sigma_m) for o in obs]),
            method="wls",
            prior=self.pose.xy,
        )
        return (float(fix.position[0]), float(fix.position[1]))

    async def _drive_odom(self, v_mps: float, w_radps: float, dist_m: float, turn_rad: float,
                          end_s: float) -> float:  # fmt: skip
        """Drive until odometry shows ``dist_m`` or ``turn_rad``; returns the odometry turn."""
        base = self.devices.base
        o0 = await self._odometry_now()
        turned = 0.0
        try:
            while self.clock.now() < end_s:
                try:
                    await base.set_velocity(v_mps, w_radps)
                except (DeviceError, TimeoutError) as exc:
                    self.counters.device_errors += 1
                    log.debug("robot %d init move: %s", self.id, exc)
                await self.clock.sleep(0.05)
                o = await self._odometry_now()
                turned = math.atan2(math.sin(o.theta_rad - o0.theta_rad),
                                    math.cos(o.theta_rad - o0.theta_rad))  # fmt: skip
                if dist_m > 0 and math.hypot(o.x_m - o0.x_m, o.y_m - o0.y_m) >= dist_m:
                    break
                if turn_rad > 0 and abs(turned) >= turn_rad:
                    break
        finally:
            await self._safe_stop()
        return turned

    async def _init_move(
        self, v_mps: float, w_radps: float, dist_m: float, turn_rad: float, need_s: float
    ) -> float:
        end_s = await self._own_init_window(need_s)
        self.moving = True
        try:
            return await self._drive_odom(v_mps, w_radps, dist_m, turn_rad, end_s)
        finally:
            self.moving = False

    async def _init_heading(self) -> None:
        """Unknown heading: an L-shaped move, trilaterated at its corners (paper §III-A)."""
        d = self.config.init_move_m
        v = min(0.15, self.devices.base.max_v_mps)
        leg_s = d / v + 0.5
        fix_s = self._ranging_time_s(max(len(self.alive) - 1, 3))
        turn_s = (math.pi / 2) / 1.2 + 0.5
        for _attempt in range(3):
            # Each step waits for a turn of this robot with enough time left for it; the robot
            # stands still between steps, so a fix may come a window after its move.
            if self.neighbours.any_mirrored() and not self.mirrored:
                self._adopt_mirror()
            p0 = (self.pose.x_m, self.pose.y_m)
            await self._init_move(v, 0.0, d, 0.0, leg_s)
            p1 = await self._static_fix(await self._own_init_window(fix_s))
            turn = await self._init_move(0.0, 1.2, 0.0, math.pi / 2, turn_s)
            await self._init_move(v, 0.0, d, 0.0, leg_s)
            p2 = await self._static_fix(await self._own_init_window(fix_s))
            if p1 is None or p2 is None or turn < 0.5:
                log.warning("robot %d: heading init move not trilaterated; retrying", self.id)
                continue
            heading, mirrored = heading_and_handedness(p0, p1, p2, turn)
            if mirrored:
                self._adopt_mirror()
                p2 = (-p2[0], p2[1])
            self.init_heading_rad = heading
            self.localizer.reset(
                (p2[0], p2[1], heading), np.diag([0.05**2, 0.05**2, 0.05**2]),
                self.clock.now(), "init",
            )  # fmt: skip
            self.heading_known = True
            log.info("robot %d: heading %.3f rad from the L-move%s", self.id, heading,
                     " (frame mirrored)" if mirrored else "")  # fmt: skip
            return
        raise TeamdError(f"robot {self.id}: could not determine its heading after 3 attempts")

    def _adopt_mirror(self) -> None:
        """Reflect this robot's estimate into the mirrored (x -> -x) team frame."""
        if self.mirrored:
            return
        p = self.pose
        cov = np.asarray(p.covariance, dtype=np.float64).copy()
        cov[0, 1] = cov[1, 0] = -cov[0, 1]
        cov[0, 2] = cov[2, 0] = -cov[0, 2]
        self.localizer.reset((-p.x_m, p.y_m, math.pi - p.theta_rad), cov, self.clock.now(),
                             "init")  # fmt: skip
        self.mirrored = True

    async def _read_range(self, peer: int) -> RangeReading | None:
        """One averaged range to ``peer``, counted (``ranges_ok``, ``ranges_missing``).
        :meth:`teamd.io.base.RangingRadio.range` has already dropped and counted the samples
        no range can have, so a reading here is finite."""
        r = await self.devices.radio.range(
            peer, samples=self.config.ranging_samples, timeout_s=None
        )
        if r is None:
            self.counters.ranges_missing += 1
            return None
        self.counters.ranges_ok += 1
        return r

    def _unbiased(self, peer: int, range_m: float) -> float:
        if self.bias is None:
            return range_m
        return float(self.bias.correct(self.id, peer, range_m))

    # -- TDMA window (Algorithm 1 lines 4-8) --------------------------------------------------
    async def _wait_for_team(self) -> None:
        """Start only when the expected team is visible (or after a grace period)."""
        deadline = self.clock.now() + 3.0 * self.config.window_s
        while self.alive < self._expected and self.clock.now() < deadline:
            await self.clock.sleep(0.1)

    async def _tdma_window(self) -> None:
        await self._wait_for_team()
        if not self.frame_known:
            await self._init_frame()
        elif self.config.range_bias != "off":
            await self._init_bias()
        if not self.heading_known:
            await self._init_heading()
        if self.config.mode == "concurrent":
            await self._wait_team_init()
        self.ready = True
        if self.uses_replica:
            self._replica_start()  # before the first round: none may go to the per-robot EKF
        self.localizer.mark_stop()  # the first odometry edge starts at this stop
        while True:
            # The timer re-reads the schedule when membership re-forms it, so a slot handed
            # over from a robot that just died is taken at once, not a window later.
            slot = await self._timer.wait_window()
            self._window += 1
            drive_end = range_end = slot.buffer_start_s
            if self.uses_team:
                # the joint state must be published before the next mover starts from it: the
                # rounds end with the drive, and the buffer carries the hand-over
                drive_end = max(slot.start_s, drive_end - self.config.team_stop_round_s)
                await self._team_begin(slot)
            else:
                range_end = slot.end_s
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._drive(drive_end), name=f"r{self.id}-drive")
                    tg.create_task(self._range_until(range_end), name=f"r{self.id}-ranging")
            finally:
                if self._team_me is not None:
                    task = asyncio.current_task()
                    try:
                        if task is None or not task.cancelling():
                            # (a cancelled daemon's simulated time may no longer advance)
                            await self._team_settle(slot.end_s)
                    finally:
                        self._take_team_pose()
                        self._team_end(self.clock.now())
                        self._team_me = None
            await self.clock.sleep_until(slot.end_s)

    def _target_heading(self) -> float:
        wps = self.config.waypoints
        p = self.pose
        while self._waypoint < len(wps):
            wx, wy = wps[self._waypoint]
            if math.hypot(wx - p.x_m, wy - p.y_m) > 1.0:
                return math.atan2(wy - p.y_m, wx - p.x_m)
            self._waypoint += 1
        return self.config.target_heading_rad

    async def _drive(self, until_s: float) -> None:
        """Simple drive control: follow the target direction, avoid obstacles seen by the LiDAR."""
        base = self.devices.base
        self.moving = True
        try:
            while self.clock.now() < until_s:
                scan = self._latest_scan
                err = self._target_heading() - self.pose.theta_rad
                err = math.atan2(math.sin(err), math.cos(err))
                if scan is None:
                    v, w = 0.0, 0.0
                else:
                    v, w = drive_command(scan.ranges_m, scan.angles_rad, err, self.drive)
                try:
                    await base.set_velocity(v, w)
                except (DeviceError, TimeoutError) as exc:
                    self.counters.device_errors += 1
                    log.debug("robot %d drive: %s", self.id, exc)
                await self.clock.sleep(min(0.1, max(0.0, until_s - self.clock.now())))
        finally:
            await self._safe_stop()
            self.moving = False

    async def _odometry_now(self) -> Odometry:
        """The base's odometry, waiting out transient device errors."""
        while True:
            try:
                return await self.devices.base.read_odometry(timeout_s=None)
            except (DeviceError, TimeoutError) as exc:
                self.counters.device_errors += 1
                log.debug("robot %d odometry: %s", self.id, exc)
                await self.clock.sleep(0.05)

    async def _safe_stop(self) -> None:
        """Command zero velocity; a device that does not answer is retried, never fatal."""
        for attempt in range(3):
            try:
                await self.devices.base.stop()
                return
            except (DeviceError, TimeoutError) as exc:
                self.counters.device_errors += 1
                log.warning("robot %d: stop failed (attempt %d): %s", self.id, attempt + 1, exc)

    async def _range_until(self, end_s: float) -> None:
        """Range to the standing robots and trilaterate, round after round, until the window ends.

        The paper's estimator trilaterates each round of ranges as measured, although the robot
        moved while they were taken (UWBRange takes 0.5 s per anchor). The other estimators
        first bring every range to one instant with the odometry displacement since the middle
        of its sampling (:meth:`_at_instant`). The EKF also takes rounds of fewer than 3 ranges
        (a partial update).
        """
        partial_ok = self.config.estimator in ("ekf", "team")
        while self.clock.now() < end_s:
            anchors = self._choose_anchors()
            if len(anchors) < 3 and not partial_ok:
                self.counters.fallbacks += 1
                await self.clock.sleep(min(0.5, max(0.0, end_s - self.clock.now())))
                continue
            if not anchors:
                self.counters.fallbacks += 1
                await self.clock.sleep(min(0.5, max(0.0, end_s - self.clock.now())))
                continue
            obs: list[_Obs] = []
            for nb in anchors:
                # the joint filter's rounds must be in before its hand-over: no range that
                # would end after end_s
                reserve = self._range_s if self.uses_team else 0.0
                if self.clock.now() + reserve >= end_s:
                    break
                t0 = self.clock.now()
                reading = await self._read_range(nb.robot_id)
                self._range_s = max(0.0, self.clock.now() - t0)
                if reading is None:
                    continue
                o = _Obs(nb, self._unbiased(nb.robot_id, reading.mean_m), reading.spread_m,
                         reading.n_samples,
                         reading.mid_s, reading.stamp_s)  # fmt: skip
                obs.append(o)
            if obs:
                self._apply_ranges(obs, await self._predict_now())
            elif self.uses_team and self.clock.now() + self._range_s >= end_s:
                return

    def _choose_anchors(self) -> list[Neighbour]:
        # In concurrent mode (the paper's simulation setting) everyone drives and ranges at
        # once, so anchors are the neighbours' latest published coordinates, moving or not.
        cands = self.neighbours.anchors(
            self.clock.now(),
            self.alive,
            self.id,
            self.config.anchor_max_age_s,
            self.mirrored,
            include_moving=self.config.mode == "concurrent",
        )
        if len(cands) <= 3:
            return cands
        k = 3 if self.config.estimator == "paper" else min(self.config.max_anchors, len(cands))
        xy = np.array([c.xy for c in cands], dtype=np.float64)
        idx = select_anchors(self.pose.xy, xy, k=k)
        return [cands[int(i)] for i in idx]

    def _at_instant(self, o: _Obs, t_to: float) -> tuple[float, float]:
        """Where the anchor of ``o`` must be for its range to hold at ``t_to``.

        The robot moved since the middle of the range's sampling (wheel odometry), and in
        concurrent mode the anchor did too (its own reports): the range is kept and the anchor
        moved by the difference (:func:`teamd.localize.anchor_at_instant`, exact where a first
        -order range correction is biased). The paper's estimator takes ranges as measured.
        """
        if self.config.estimator == "paper":
            return o.nb.xy
        a1 = self.neighbours.position_at(o.nb.robot_id, t_to, self.mirrored)
        anchor = a1 if a1 is not None else o.nb.xy
        off = self._instant_offset(o, t_to)
        return (anchor[0] + off[0], anchor[1] + off[1])

    def _instant_offset(self, o: _Obs, t_to: float) -> tuple[float, float]:
        """The virtual-anchor shift of ``o`` to ``t_to``: this robot's displacement since the
        range (its heading turns the odometry into the team frame) minus the anchor's."""
        me = (0.0, 0.0)
        q0 = self._odo_history.at(o.t_mid_s, 0.25)
        q1 = self._odo_history.at(t_to, 0.25)
        if q0 is not None and q1 is not None:
            me = odom_displacement(q0, q1, self.pose.theta_rad)
        moved = (0.0, 0.0)
        # in TDMA the anchors stand: a change in their reports is their estimate moving (an
        # adopted joint state, a fix), not them, and must not shift the range
        if self.config.mode == "concurrent":
            a0 = self.neighbours.position_at(o.nb.robot_id, o.t_mid_s, self.mirrored)
            a1 = self.neighbours.position_at(o.nb.robot_id, t_to, self.mirrored)
            if a0 is not None and a1 is not None:
                moved = (a1[0] - a0[0], a1[1] - a0[1])
        return anchor_at_instant((0.0, 0.0), me, moved)

    async def _predict_now(self) -> float | None:
        """Predict the estimators to the base's odometry now; its stamp, None if unread.

        A round's ranges are brought to this instant and fused into a state predicted to the
        same instant. The odometry task's last prediction is up to a period older than the
        round, and a moving round fused there corrects the state for motion the next
        prediction then adds again.
        """
        odom = await self._read_odometry_within(1.0 / self.config.odom_rate_hz, "a round")
        if odom is None:
            return None
        self._apply_odometry(odom)
        # where the state is: a reading older than the odometry task's latest is skipped
        return self.localizer.pose.stamp_s

    def _apply_ranges(self, obs: Sequence[_Obs], stamp_s: float | None = None) -> None:
        # the round's instant: the odometry just predicted to (the last range's end without)
        stamp = max(o.stamp_s for o in obs) if stamp_s is None else stamp_s
        ranges_m = np.array([o.mean_m for o in obs], dtype=np.float64)
        # The sample spread over sqrt(n) is the standard error of the mean range.
        sigmas_m = np.array(
            [burst_sigma(o.spread_m, o.n, self.config.uwb_sigma_m) for o in obs], dtype=np.float64
        )
        anchors = tuple(
            RangeObs(
                peer=o.nb.robot_id, mean_m=o.mean_m, spread_m=o.spread_m, n=o.n, t_mid=o.t_mid_s
            )
            for o in obs
        )
        if self.replica is not None and self.id in self.replica:
            # the round goes to this robot's replica as everyone's does (the RangesMsg below);
            # the live pose follows the replica once the others' odometry has reached it
            self.replica.add_round(self._replica_round(self.id, stamp, anchors))
            self._replica_step()
            p = self.localizer.pose
            est = replace(p, source="fix" if len(obs) >= 3 else "odometry", n_anchors=len(obs))
        elif self._team_me is not None and (self.config.team_moving_rounds or not self.moving):
            # this robot's window: the round goes into the joint filter, which weighs each
            # anchor by what the team knows of it; the live pose follows the joint estimate
            offsets = np.array([self._instant_offset(o, stamp) for o in obs], dtype=np.float64)
            peers = [o.nb.robot_id for o in obs]
            if self.moving:
                sigmas_m = sigmas_m * self.config.team_moving_sigma_factor
            est = self._team_me.update_peers(peers, ranges_m, sigmas_m, stamp, offsets)
            self.counters.team_rounds += 1
            self._take_team_pose(stamp)
            if est.n_anchors == 0:
                est = replace(est, source="odometry")  # every range gated or dropped
        else:
            anchors_xy = np.array([self._at_instant(o, stamp) for o in obs], dtype=np.float64)
            anchor_cov = np.array(
                [[[o.nb.cov_xy[0], o.nb.cov_xy[1]], [o.nb.cov_xy[2], o.nb.cov_xy[3]]] for o in obs],
                dtype=np.float64,
            )
            est = self.localizer.update_ranges(
                anchors_xy, ranges_m, sigmas_m, stamp, anchor_cov=anchor_cov, moving=self.moving
            )
        if est.source == "fix":
            self.counters.fixes += 1
        else:
            self.counters.fallbacks += 1
        self.history.append(stamp, (est.x_m, est.y_m, est.theta_rad))
        # At the first round after the drive stopped, the odometry motion since the previous
        # stop goes with the ranges: an SE(2) edge for the team smoother (teamd.smoother).
        odom: dict[str, object] = {}
        if not self.moving and self._last_stop_window != self._window:
            inc, ocov = self.localizer.mark_stop()
            if self._last_stop_window is not None:
                odom = {
                    "odom_increment": inc,
                    "odom_cov": [float(c) for c in np.asarray(ocov).reshape(9)],
                    "odom_from_window": self._last_stop_window,
                }
            self._last_stop_window = self._window
        msg = RangesMsg(
            robot=self.id,
            t=stamp,
            window=self._window,
            anchors=anchors,
            x=est.x_m,
            y=est.y_m,
            theta=est.theta_rad,
            cov=[float(c) for c in np.asarray(est.covariance, dtype=np.float64).reshape(9)],
            **odom,
        )
        self.mesh.put(self.keys.ranges(self.id), encode(msg))

    # -- LiDAR (Algorithm 1 lines 9-10) -------------------------------------------------------
    async def _lidar(self) -> None:
        lidar = self.devices.lidar
        tol = self.config.sync_timeout_s
        while True:
            try:
                scan = await lidar.read_scan(timeout_s=None)
            except (DeviceError, TimeoutError) as exc:
                self.counters.device_errors += 1
                log.debug("robot %d lidar: %s", self.id, exc)
                await self.clock.sleep(0.5)
                continue
            self.counters.scans += 1
            self._latest_scan = scan
            if not self.ready:
                self.counters.scans_before_init += 1
                continue
            pose = self.history.at(scan.stamp_s, tol)
            if pose is None:
                self.counters.scans_unsynced += 1
                continue
            if self._aligner is not None and self._team_me is not None and self.moving:
                pose = self._lidar_aid(scan, pose)
            if self._redundant(pose):
                self.counters.scans_skipped_static += 1
                continue
            self.grid.integrate_scan(
                pose, scan.ranges_m, scan.angles_rad, scan.max_range_m, scan.min_range_m
            )
            self._last_integrated = pose
            self.counters.scans_integrated += 1

    def _lidar_aid(
        self, scan: Scan, pose: tuple[float, float, float]
    ) -> tuple[float, float, float]:
        """Match the scan to this robot's own map before it joins it (teamd.scanaid) and fuse
        the walls' cross-track/heading constraint into the joint filter. The constraint holds
        at the scan's time; the estimate's own motion since then carries it to now. Returns
        the pose to integrate the scan at."""
        now = self.clock.now()
        if now < self._aid_next_s or self.team is None:
            return pose
        self._aid_next_s = now + 1.0 / self.config.lidar_aid_hz
        assert self._aligner is not None
        c = self._aligner.match(
            self.grid, pose, scan.ranges_m, scan.angles_rad, scan.max_range_m, scan.min_range_m
        )
        self.counters.lidar_aid_matches += 1
        if c is None:
            return pose
        p = self.pose
        moved = (p.x_m - pose[0], p.y_m - pose[1], wrap_angle(p.theta_rad - pose[2]))
        z = (c.pose[0] + moved[0], c.pose[1] + moved[1], c.pose[2] + moved[2])
        info = without_along_track(c.info, pose[2])
        if self.team.update_pose_info(self.id, z, info, self._aligner.settings.min_info):
            self.counters.lidar_aid_fused += 1
            self._take_team_pose()
            return (float(c.pose[0]), float(c.pose[1]), float(c.pose[2]))
        return pose

    def _redundant(self, pose: tuple[float, float, float]) -> bool:
        """A scan from where the last one was integrated adds little but moving robots' shadows."""
        last = self._last_integrated
        if last is None or self.moving:
            return False
        dth = abs(math.atan2(math.sin(pose[2] - last[2]), math.cos(pose[2] - last[2])))
        return math.hypot(pose[0] - last[0], pose[1] - last[1]) < 0.05 and dth < 0.05

    # -- RadioTransmit (Algorithm 1 line 11) --------------------------------------------------
    def pose_msg(self) -> PoseMsg:
        p = self.pose
        cov = p.covariance
        self._pose_seq += 1
        # the estimate's own instant (its last odometry), not the send time: a moving anchor
        # taken where it was, but stamped up to an odometry period later, puts every robot that
        # ranges to it behind itself (concurrent mode: the whole team). Never older than the
        # last report, which receivers would drop (a reset may be stamped ahead of a base's
        # cached odometry).
        self._pose_t = max(self._pose_t, p.stamp_s)
        return PoseMsg(
            robot=self.id,
            t=self._pose_t,
            x=p.x_m,
            y=p.y_m,
            theta=p.theta_rad,
            cov=[float(c) for c in np.asarray(cov, dtype=np.float64).reshape(9)],
            source=p.source,
            n_anchors=p.n_anchors,
            seq=self._pose_seq,
            moving=self.moving,
            mirrored=self.mirrored,
        )

    async def _publish_pose(self) -> None:
        period = 1.0 / self.config.pose_rate_hz
        key = self.keys.pose(self.id)
        while True:
            self.mesh.put(key, encode(self.pose_msg()))
            self.counters.poses_sent += 1
            await self.clock.sleep(period)

    def tile_msg(self, tkey: tuple[int, int]) -> TileMsg:
        return TileMsg(
            robot=self.id,
            tx=tkey[0],
            ty=tkey[1],
            version=self.grid.version(tkey),
            resolution_m=self.grid.config.resolution_m,
            tile_cells=self.grid.config.tile_cells,
            data=self.grid.encode_tile(tkey),
            t=self.clock.now(),
        )

    async def _publish_map(self) -> None:
        period = 1.0 / self.config.map_rate_hz
        while True:
            await self.clock.sleep(period)
            batch = []
            for tkey in sorted(self.grid.pop_dirty()):
                msg = self.tile_msg(tkey)
                self.mesh.put(self.keys.tile(self.id, *tkey), encode(msg))
                self.counters.tiles_sent += 1
                batch.append((self.id, tkey, msg.version, msg.data))
            if self._store is not None and batch:
                await asyncio.to_thread(self._store.append, batch)

    async def _map_queryable(self) -> None:
        async def handle(query: Query) -> list[tuple[str, bytes]]:
            self.counters.queries_served += 1
            have: dict[str, int] = {}
            if query.payload:
                try:
                    req = decode(self.keys.map_query(self.id), query.payload, self.keys)
                except WireError as exc:
                    self.drops.count(exc)
                    return []
                if isinstance(req, TileRequest):
                    have = req.have
            out = []
            for tkey in sorted(self.grid.tiles):
                if self.grid.version(tkey) > have.get(f"{tkey[0]}_{tkey[1]}", -1):
                    out.append((self.keys.tile(self.id, *tkey), encode(self.tile_msg(tkey))))
            return out

        async with self.mesh.serve(self.keys.map_query(self.id), handle):
            await asyncio.Event().wait()
