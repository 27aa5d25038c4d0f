"""The simulated mission (``teamd sim``): N agents and a sink on loopback Zenoh in one process.

Each agent and the sink open their own Zenoh session (routers, as on the robots), on free
loopback ports with multicast scouting off. Devices are the simulator's, behind the same
interfaces as the hardware drivers; everything runs on one scaled clock.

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
from teamd.grid import OccupancyGrid, compare_maps
from teamd.mapio import write_map_server
from teamd.mesh import Mesh, MeshSettings, free_tcp_port
from teamd.sim.simulation import SimParams, Simulation
from teamd.sim.world import World, load_world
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
    estimator: Literal["paper", "fix", "ekf"] = "ekf"
    lidar_rate_hz: float = Field(5.0, gt=0)
    seed: int = 0
    out_dir: Path = Path("teamd-out")
    hil_robots: int = Field(0, ge=0)
    progress: bool = True
    window_s: float = 5.0
    sample_hz: float = Field(2.0, gt=0)
    sim: SimParams | None = None
    write_logs: bool = True


@dataclass
class MissionResult:
    metrics: dict[str, object]
    out_dir: Path


def _truth_pose_err(est: tuple[float, float], true: tuple[float, float]) -> float:
    return math.hypot(est[0] - true[0], est[1] - true[1])


class _Recorder:
    """Samples true and estimated poses of every robot at ``hz`` of simulated time."""

    def __init__(self, sim: Simulation, agents: list[Agent], clock: Clock, hz: float) -> None:
        self.sim, self.agents, self.clock, self.period = sim, agents, clock, 1.0 / hz
        self.rows: list[tuple[float, int, float, float, float, float, float, float, str]] = []

    def sample(self) -> None:
        t = self.clock.now()
        for a in self.agents:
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


class _Done(Exception):
    pass


async def run_mission(s: MissionSettings) -> int:
    result = await mission(s)
    overall = result.metrics.get("localization", {})
    print(json.dumps({"out_dir": str(result.out_dir), "summary": result.metrics.get("summary")}))
    _ = overall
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
    sink_cfg = SinkConfig(
        out_dir=out, state_dir=out / "sink-state", mesh=_mesh_settings(ports[0], [])
    )
    wall0 = time.monotonic()
    agents: list[Agent] = []
    async with AsyncExitStack() as stack:
        # Routers take about 0.5 s each to open: open them all before simulated time starts.
        sink_mesh = await stack.enter_async_context(Mesh(sink_cfg.mesh))
        meshes = [
            await stack.enter_async_context(Mesh(_mesh_settings(ports[i + 1], [ports[0]])))
            for i in range(len(ids))
        ]
        clock = ScaledClock(s.speedup)
        sink = Sink(sink_cfg, sink_mesh, clock)
        for i, rid in enumerate(ids):
            st = starts[rid]
            cfg = AgentConfig(
                robot_id=rid,
                mode=s.mode,
                window_s=s.window_s,
                estimator=s.estimator,
                initial_pose=(st.x_m, st.y_m, st.theta_rad),
                target_heading_rad=st.target_heading_rad,
                waypoints=st.waypoints,
                team_members=tuple(ids),
                mesh=meshes[i].settings,
                devices=SimDevices(world=s.world, seed=s.seed),
            )
            mesh = meshes[i]
            radio = await stack.enter_async_context(sim.radio(rid))
            lidar = await stack.enter_async_context(sim.lidar(rid))
            base = await stack.enter_async_context(sim.base(rid))
            agents.append(Agent(cfg, AgentDevices(radio, lidar, base), mesh, clock))
        rec = _Recorder(sim, agents, clock, s.sample_hz)
        prog = _Progress(s.progress, duration_s)

        async def stopper() -> None:
            while clock.now() < duration_s:
                await clock.sleep(min(5.0, duration_s - clock.now()))
                errs = [
                    _truth_pose_err((a.pose.x_m, a.pose.y_m), sim.true_pose(a.id)[:2])
                    for a in agents
                ]
                prog.show(clock.now(), sum(len(a.grid.tiles) for a in agents) * 10.24, max(errs))
            # Whatever the sink missed under load it now asks each robot's queryable for,
            # over the mesh, while the agents still run.
            for a in agents:
                await sink.fetch_missing(a.id)
            raise _Done

        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(sim.run(clock), name="simulation")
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
    with open(out / "trajectories.csv", "w", newline="") as f:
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
        for row in rec.rows:
            w.writerow([f"{row[0]:.3f}", row[1], *(f"{v:.4f}" for v in row[2:8]), row[8]])
    if s.write_logs:
        sim.log.save(out / "logs")
    merged = sink.merged_grid()
    metrics: dict[str, object] = {
        "settings": json.loads(s.model_dump_json()),
        "world": world.name,
        "duration_s": duration_s,
        "wall_s": wall_s,
        "localization": _loc_metrics(rec.rows),
        "map": map_metrics(merged, world),
        "agents": {str(a.id): a.status() for a in agents},
        "sink": sink.status(),
    }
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
