"""The simulated mission (``teamd sim``): N agents and a sink on loopback Zenoh in one process.

Each agent and the sink open their own Zenoh session (routers, as on the robots), on free
loopback ports with multicast scouting off. Devices are the simulator's, behind the same
interfaces as the hardware drivers. The physics follows a scaled clock; the agents and the sink
wait on simulated time itself (`teamd.sim.clock.SimClock`), so a slow machine slows the mission
instead of desynchronising it.

Outputs in ``out_dir``: ``merged.yaml/.pgm/.png``, ``truth.yaml/.pgm``, ``trajectories.csv``,
``metrics.json`` and the sensor logs (``logs/``).
"""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import json
import logging
import math
import shutil
import sys
import time
from contextlib import AsyncExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from teamd.agent import Agent, AgentDevices
from teamd.config import AgentConfig, SimDevices, SinkConfig
from teamd.errors import ConfigError
from teamd.grid import OccupancyGrid, compare_maps
from teamd.mapio import write_map_server
from teamd.mesh import Mesh, MeshSettings, free_tcp_port
from teamd.sim.clock import SimClock
from teamd.sim.hil import HilRobot
from teamd.sim.simulation import SimParams, Simulation
from teamd.sim.world import RobotStart, World, load_world
from teamd.sink import Sink
from teamd.tdma_clock import Clock, ScaledClock

log = logging.getLogger(__name__)

__all__ = ["MissionResult", "MissionSettings", "run_mission"]


class MissionSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    world: str = "lavatube"
    robots: int = Field(4, ge=1)
    duration_s: float | None = None
    speedup: float = Field(20.0, gt=0)
    mode: Literal["tdma", "concurrent"] = "tdma"
    # "auto": "team", the joint filter in either mode (teamd.config.AgentConfig)
    estimator: Literal["auto", "paper", "fix", "ekf", "team"] = "auto"
    lidar_rate_hz: float = Field(5.0, gt=0)
    # estimator "team": scans matched to the own map at most this often (AgentConfig); 0 = off
    lidar_aid_hz: float = Field(0.0, ge=0)
    # estimator "team": AgentConfig.team_stop_round_s, team_moving_rounds,
    # team_moving_sigma_factor (None: the AgentConfig default)
    team_stop_round_s: float | None = None
    team_moving_rounds: bool | None = None
    team_moving_sigma_factor: float | None = None
    seed: int = 0
    out_dir: Path = Path("teamd-out")
    hil_robots: int = Field(0, ge=0)
    progress: bool = True
    window_s: float = 5.0
    sample_hz: float = Field(2.0, gt=0)
    sim: SimParams | None = None
    write_logs: bool = True
    # known: start poses given (range-bias calibration); heading: positions known, headings
    # found by an L-move; unknown: the frame from pairwise ranges too (paper §III-A).
    init: Literal["known", "heading", "unknown"] = "known"
    # The given start poses are exact (the baselines start from them too); the robots are told
    # they are known to these sigmas, as from a start jig (AgentConfig.initial_sigma_m, ...).
    start_sigma_m: float = Field(0.01, gt=0)
    start_heading_sigma_rad: float = Field(0.005, gt=0)
    # "sim": the agents are told which systematic odometry errors the simulated bases make. A
    # kind the simulator does not make (the paper's odometry makes neither) is held at 0
    # instead of estimated; a kind it makes keeps the hardware prior. RBPF's motion model
    # follows the odometry in the same way (teamd.eval.harness.EvalSettings.slam_motion).
    # "hardware": the AgentConfig defaults, a real Burger's, whatever the simulator does.
    odometry_prior: Literal["sim", "hardware"] = "sim"


def odometry_priors(params: SimParams, prior: Literal["sim", "hardware"]) -> dict[str, float]:
    """The AgentConfig systematic-odometry fields for robots on ``params``' simulated bases:
    empty (the defaults) for ``hardware``, or for a kind of error the simulator makes."""
    if prior == "hardware":
        return {}
    out: dict[str, float] = {}
    if (
        params.wheel_scale_error == 0
        and params.wheel_scale_error_sigma == 0
        and not any(params.wheel_scale_error_per_robot.values())
    ):
        out["odom_scale_sigma"] = 0.0
    if (
        params.gyro_bias_radps == 0
        and params.gyro_bias_sigma_radps == 0
        and not any(params.gyro_bias_per_robot.values())
    ):
        out["gyro_bias_sigma_radps"] = 0.0
        out["gyro_bias_walk_radps"] = 0.0
    return out


@dataclass
class MissionResult:
    metrics: dict[str, object]
    out_dir: Path


def _truth_pose_err(est: tuple[float, float], true: tuple[float, float]) -> float:
    return math.hypot(est[0] - true[0], est[1] - true[1])


_Row = tuple[float, int, float, float, float, float, float, float, str]


@dataclass(frozen=True)
class FrameAlignment:
    """Team frame -> world: p_world = R @ p_team + t (R may include a reflection)."""

    R: np.ndarray
    t: np.ndarray

    def apply(self, x: float, y: float) -> tuple[float, float]:
        p = self.R @ np.array([x, y]) + self.t
        return float(p[0]), float(p[1])

    def as_dict(self) -> dict[str, object]:
        return {"R": self.R.tolist(), "t": self.t.tolist()}


def frame_alignment(agent: Agent, starts: dict[int, RobotStart]) -> FrameAlignment:
    """The rigid transform (with reflection, as the frame's handedness is resolved later by
    motion) that best maps the pairwise-range frame onto the true start positions (Kabsch)."""
    assert agent.init_frame is not None
    ids = sorted(agent.init_frame)
    P = np.array([agent.init_frame[i] for i in ids], dtype=np.float64)
    if agent.mirrored:
        P[:, 0] = -P[:, 0]
    Q = np.array([(starts[i].x_m, starts[i].y_m) for i in ids], dtype=np.float64)
    pc, qc = P.mean(axis=0), Q.mean(axis=0)
    U, _, Vt = np.linalg.svd((P - pc).T @ (Q - qc))
    R = (U @ Vt).T
    return FrameAlignment(R, qc - R @ pc)


def _aligned_row(r: _Row, a: FrameAlignment) -> _Row:
    ex, ey = a.apply(r[5], r[6])
    h = a.R @ np.array([math.cos(r[7]), math.sin(r[7])])
    return (r[0], r[1], r[2], r[3], r[4], ex, ey, math.atan2(h[1], h[0]), r[8])


def align_grid(grid: OccupancyGrid, a: FrameAlignment) -> OccupancyGrid:
    """Resample a team-frame grid into the world frame (nearest cell) for comparison."""
    from scipy.ndimage import affine_transform

    dense, (ox, oy) = grid.to_dense()
    res = grid.config.resolution_m
    h, w = dense.shape
    corners = np.array(
        [[ox, oy], [ox + w * res, oy], [ox, oy + h * res], [ox + w * res, oy + h * res]]
    )
    wc = (a.R @ corners.T).T + a.t
    lo, hi = wc.min(axis=0), wc.max(axis=0)
    W, H = math.ceil((hi[0] - lo[0]) / res), math.ceil((hi[1] - lo[1]) / res)
    # output index (row, col) -> world (x, y) -> team (x, y) -> input index (row, col)
    Rinv = a.R.T
    M = np.zeros((2, 2))
    M[0, 0], M[0, 1] = Rinv[1, 1], Rinv[1, 0]
    M[1, 0], M[1, 1] = Rinv[0, 1], Rinv[0, 0]
    centre_w = lo + 0.5 * res
    team0 = Rinv @ (centre_w - a.t)
    offset = np.array([(team0[1] - oy) / res - 0.5, (team0[0] - ox) / res - 0.5])
    out = affine_transform(dense, M, offset=offset, output_shape=(H, W), order=0, cval=0.0)
    return OccupancyGrid.from_dense(out, (float(lo[0]), float(lo[1])), grid.config)


class _Recorder:
    """Samples true and estimated poses of every robot at ``hz`` of simulated time."""

    def __init__(self, sim: Simulation, agents: list[Agent], clock: Clock, hz: float) -> None:
        self.sim, self.agents, self.clock, self.period = sim, agents, clock, 1.0 / hz
        self.rows: list[tuple[float, int, float, float, float, float, float, float, str]] = []

    def sample(self) -> None:
        t = self.clock.now()
        for a in self.agents:
            if not a.frame_known:
                continue  # no estimate yet: the team frame is still being built
            tx, ty, tth = self.sim.true_pose(a.id)
            p = a.pose
            self.rows.append((t, a.id, tx, ty, tth, p.x_m, p.y_m, p.theta_rad, p.source))

    async def run(self) -> None:
        while True:
            self.sample()
            await self.clock.sleep(self.period)


def _loc_metrics(
    rows: list[tuple[float, int, float, float, float, float, float, float, str]],
) -> dict[str, object]:
    by_robot: dict[int, list[float]] = {}
    for _t, rid, tx, ty, _tth, ex, ey, _eth, _src in rows:
        by_robot.setdefault(rid, []).append(_truth_pose_err((ex, ey), (tx, ty)))
    out: dict[str, object] = {}
    allerr: list[float] = []
    for rid, errs in sorted(by_robot.items()):
        e = np.asarray(errs)
        allerr.extend(errs)
        out[str(rid)] = {
            "rmse_m": float(np.sqrt(np.mean(e**2))),
            "mean_m": float(e.mean()),
            "p95_m": float(np.percentile(e, 95)),
            "max_m": float(e.max()),
            "final_m": float(e[-1]),
        }
    if allerr:
        e = np.asarray(allerr)
        out["overall"] = {
            "rmse_m": float(np.sqrt(np.mean(e**2))),
            "mean_m": float(e.mean()),
            "p95_m": float(np.percentile(e, 95)),
            "max_m": float(e.max()),
        }
    return out


def _mesh_settings(listen_port: int, connect_ports: list[int]) -> MeshSettings:
    return MeshSettings(
        mode="router",
        listen=[f"tcp/127.0.0.1:{listen_port}"],
        connect=[f"tcp/127.0.0.1:{p}" for p in connect_ports],
    )


def write_truth(world: World, path_yaml: Path) -> None:
    occ = np.where(world.occupied, 100, 0).astype(np.int8)
    write_map_server(path_yaml, occ, world.resolution_m, world.origin_xy)


def map_metrics(grid: OccupancyGrid, world: World) -> dict[str, object]:
    err = compare_maps(grid, world.occupied, world.resolution_m, world.origin_xy)
    d: dict[str, object] = {}
    for f in dataclasses.fields(err):
        v = getattr(err, f.name)
        if isinstance(v, int | float):
            d[f.name] = v
    d["explored_area_m2"] = grid.explored_area_m2()
    return d


class _Progress:
    def __init__(self, enabled: bool, duration_s: float) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self.duration_s = duration_s
        self.t0 = time.monotonic()

    def show(self, t_s: float, area_m2: float, err_m: float) -> None:
        if not self.enabled:
            return
        frac = min(max(t_s / self.duration_s, 0.0), 1.0)
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        sys.stderr.write(
            f"\r[{bar}] sim {t_s:7.1f}/{self.duration_s:.0f} s  map {area_m2:7.1f} m²  "
            f"loc err {err_m:5.2f} m  wall {time.monotonic() - self.t0:5.1f} s"
        )
        sys.stderr.flush()

    def done(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


_MAX_BACKLOG_STEPS = 5  # physics steps the simulation may catch up after a stall


class _Done(Exception):
    pass


async def step_simulation(sim: Simulation, pace: Clock) -> None:
    """Step the physics no faster than ``pace``, one step at a time.

    After each step the tasks it woke (agents waiting on simulated time) run before the next
    step, so a robot never keeps driving on a command its agent has not yet had the chance to
    change. On a loaded machine the mission then runs slower than ``pace``, never out of step.
    """
    dt = sim.params.physics_dt_s
    backlog_s = _MAX_BACKLOG_STEPS * dt
    behind_s = 0.0  # simulated time given up: the pace is not caught up after a stall
    while True:
        target = sim.t_s + dt
        late = pace.now() - behind_s - target
        if late > backlog_s:
            # a stalled loop must not race through seconds of simulated time: messages in
            # flight on the real radio (a joint state handed to the next mover) would arrive
            # seconds late in simulated time (measured: 28 late hand-overs in a lavatube run)
            behind_s += late - backlog_s
        await pace.sleep_until(target + behind_s)
        sim.step()
        for _ in range(_SETTLE_PASSES):
            await asyncio.sleep(0)


_SETTLE_PASSES = 3


async def run_mission(s: MissionSettings) -> int:
    result = await mission(s)
    print(json.dumps({"out_dir": str(result.out_dir), "summary": result.metrics.get("summary")}))
    return 0


async def mission(s: MissionSettings) -> MissionResult:
    world = load_world(s.world, seed=s.seed, n_robots=s.robots)
    duration_s = s.duration_s or world.scenario.duration_s
    params = (s.sim or SimParams()).model_copy(update={"lidar_rate_hz": s.lidar_rate_hz})
    sim = Simulation(world, params, seed=s.seed, n_robots=s.robots, record=s.write_logs)
    out = s.out_dir
    out.mkdir(parents=True, exist_ok=True)
    ids = sim.robot_ids
    starts = {r.robot_id: r for r in world.scenario.robots}

    ports = [free_tcp_port() for _ in range(len(ids) + 1)]
    state = out / "sink-state"
    if state.exists():
        # a new mission, not a restarted sink: resuming would merge the last run's map into
        # this one (measured: a stale lavatube state added 140 m² of wrong free space)
        log.info("mission: a new run in %s, removing the previous sink state", out)
        shutil.rmtree(state)
    sink_cfg = SinkConfig(out_dir=out, state_dir=state, mesh=_mesh_settings(ports[0], []))
    wall0 = time.monotonic()
    agents: list[Agent] = []
    hils: list[HilRobot] = []
    if s.hil_robots > len(ids):
        raise ConfigError(f"--hil {s.hil_robots}: the mission has only {len(ids)} robots")
    async with AsyncExitStack() as stack:
        # Routers take about 0.5 s each to open: open them all before simulated time starts.
        sink_mesh = await stack.enter_async_context(Mesh(sink_cfg.mesh))
        meshes = [
            await stack.enter_async_context(Mesh(_mesh_settings(ports[i + 1], [ports[0]])))
            for i in range(len(ids))
        ]
        pace = ScaledClock(s.speedup)
        clock = SimClock(sim, pace)
        sink = Sink(sink_cfg, sink_mesh, clock, persist_period_s=sink_cfg.persist_period_s)
        for i, rid in enumerate(ids):
            st = starts[rid]
            cfg = AgentConfig(
                robot_id=rid,
                mode=s.mode,
                window_s=s.window_s,
                estimator=s.estimator,
                lidar_aid_hz=s.lidar_aid_hz,
                **{
                    k: v
                    for k in ("team_stop_round_s", "team_moving_rounds", "team_moving_sigma_factor")
                    if (v := getattr(s, k)) is not None
                },
                odom_heading=params.odom_heading,
                **odometry_priors(params, s.odometry_prior),
                initial_pose=None if s.init == "unknown" else (st.x_m, st.y_m, st.theta_rad),
                initial_heading_known=s.init == "known",
                initial_sigma_m=s.start_sigma_m,
                initial_heading_sigma_rad=s.start_heading_sigma_rad,
                target_heading_rad=st.target_heading_rad,
                waypoints=st.waypoints,
                team_members=tuple(ids),
                mesh=meshes[i].settings,
                devices=SimDevices(world=s.world, seed=s.seed),
            )
            mesh = meshes[i]
            devices: AgentDevices
            if i < s.hil_robots:
                # The real drivers over ptys served by this robot's emulators (teamd.sim.hil).
                hil = await stack.enter_async_context(HilRobot(sim, rid, speedup=s.speedup))
                hils.append(hil)
                devices = await hil.open_devices(stack, clock)
            else:
                devices = AgentDevices(
                    await stack.enter_async_context(sim.radio(rid)),
                    await stack.enter_async_context(sim.lidar(rid)),
                    await stack.enter_async_context(sim.base(rid)),
                )
            agents.append(Agent(cfg, devices, mesh, clock))
        rec = _Recorder(sim, agents, clock, s.sample_hz)
        prog = _Progress(s.progress, duration_s)

        async def stopper() -> None:
            while clock.now() < duration_s:
                await clock.sleep(min(5.0, duration_s - clock.now()))
                errs = [
                    _truth_pose_err((a.pose.x_m, a.pose.y_m), sim.true_pose(a.id)[:2])
                    for a in agents
                ]
                prog.show(clock.now(), sink.explored_area_m2(), max(errs))
            # Whatever the sink missed under load it now asks each robot's queryable for,
            # over the mesh, while the agents still run.
            for a in agents:
                await sink.fetch_missing(a.id)
            raise _Done

        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(step_simulation(sim, pace), name="simulation")
                tg.create_task(sink.run(), name="sink")
                for a in agents:
                    tg.create_task(a.run(), name=f"agent-{a.id}")
                tg.create_task(rec.run(), name="recorder")
                tg.create_task(stopper(), name="stopper")
        except* _Done:
            pass
        prog.done()
        sink.write_outputs(out)
        wall_s = time.monotonic() - wall0

    write_truth(world, out / "truth.yaml")
    align = None
    if s.init == "unknown" and agents[0].init_frame is not None:
        align = frame_alignment(agents[0], starts)
        rec.rows = [_aligned_row(r, align) for r in rec.rows]
    await asyncio.to_thread(_write_csv, out / "trajectories.csv", rec.rows)
    if s.write_logs:
        sim.log.save(out / "logs")
    merged = sink.merged_grid()
    if align is not None:
        merged = align_grid(merged, align)
    metrics: dict[str, object] = {
        "settings": json.loads(s.model_dump_json()),
        "world": world.name,
        "duration_s": duration_s,
        "wall_s": wall_s,
        "frame_alignment": None if align is None else align.as_dict(),
        "localization": _loc_metrics(rec.rows),
        "map": map_metrics(merged, world),
        "agents": {str(a.id): a.status() for a in agents},
        "sink": sink.status(),
        "hil": {str(h.robot_id): h.status() for h in hils},
    }
    return _finish(metrics, out, wall_s)


def _write_csv(path: Path, rows: list[_Row]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "t",
                "robot",
                "true_x",
                "true_y",
                "true_theta",
                "est_x",
                "est_y",
                "est_theta",
                "source",
            ]
        )
        for row in rows:
            w.writerow([f"{row[0]:.3f}", row[1], *(f"{v:.4f}" for v in row[2:8]), row[8]])


def _finish(metrics: dict[str, object], out: Path, wall_s: float) -> MissionResult:
    loc = metrics["localization"]
    assert isinstance(loc, dict)
    metrics["summary"] = {
        "loc_rmse_m": loc.get("overall", {}).get("rmse_m"),
        "loc_max_m": loc.get("overall", {}).get("max_m"),
        "map": metrics["map"],
        "wall_s": wall_s,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str))
    return MissionResult(metrics, out)
