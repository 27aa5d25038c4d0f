"""`teamd sim` end to end: 4 agents and a sink over loopback Zenoh in `corridor` and `lavatube`.

Each run is :func:`teamd.mission.mission`, exactly what ``teamd sim`` runs, for a few simulated
minutes at 10x (about 20 s of wall time each). The agents and the sink wait on simulated time,
so a loaded machine slows a run down rather than changing it, and repeated runs agree closely.
Measured on a loaded 2-core machine (other suites running), before and after the mission moved
to simulation-paced time (the later figures, two identical runs, are the binding ones):

========  =========================  =========================  =========================  ========
world     loc. RMSE (m)              loc. max (m)               map known error            explored
========  =========================  =========================  =========================  ========
corridor  0.072 0.087 0.109 | 0.161  0.138 0.260 0.262 | 0.510  0.043 0.078 0.063 | 0.125  40-47 m²
lavatube  0.148 0.142 0.176 | 0.131  0.489 0.344 0.458 | 0.501  0.046 0.036 0.047 | 0.067  92-97 m²
========  =========================  =========================  =========================  ========

The bounds allow about 2x the worst figure seen. Explored area is bounded below at about 3/4
of what was seen: robots that stop driving, or a sink that loses tiles, fall far short.
The paper's own figure for TEAM in simulation is about 0.2-0.5 m of localisation error.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest

from teamd.config import AgentConfig, SinkConfig
from teamd.grid import GridConfig, OccupancyGrid
from teamd.mapio import read_map_server
from teamd.mesh import Mesh, loopback_settings
from teamd.mission import MissionSettings, mission, odometry_priors
from teamd.sink import Sink
from teamd.tdma_clock import RealClock
from teamd.tilestore import TileStore


class Bounds(NamedTuple):
    duration_s: float
    rmse_m: float
    max_m: float
    known_error: float
    min_area_m2: float


BOUNDS = {
    "corridor": Bounds(150.0, rmse_m=0.35, max_m=1.0, known_error=0.25, min_area_m2=30.0),
    "lavatube": Bounds(180.0, rmse_m=0.35, max_m=1.0, known_error=0.15, min_area_m2=70.0),
}


def _dig(d: Any, *path: str) -> Any:
    for p in path:
        d = d[p]
    return d


@pytest.mark.slow
@pytest.mark.parametrize("world", sorted(BOUNDS))
async def test_four_agents_and_a_sink_localise_and_map(world: str, tmp_path: Path) -> None:
    b = BOUNDS[world]
    # the state a previous mission left in the same directory: a new mission starts afresh
    # (resumed, this tile would count for robot 0 and add 4 m² far from the world)
    stale = OccupancyGrid(GridConfig())
    stale.integrate_scan((400.0, 400.0, 0.0), np.full(360, 2.0), np.deg2rad(np.arange(360.0)), 3.5)
    tkey = next(iter(stale.tiles))
    TileStore(tmp_path / "sink-state").append([(0, tkey, 9, stale.encode_tile(tkey))])
    settings = MissionSettings(
        world=world, robots=4, duration_s=b.duration_s, speedup=10.0, out_dir=tmp_path,
        progress=False, write_logs=False,
    )  # fmt: skip
    result = await mission(settings)
    m = result.metrics
    ids = [str(i) for i in range(4)]

    # localisation against the simulator's truth, every robot and overall
    loc = m["localization"]
    assert loc["overall"]["rmse_m"] < b.rmse_m, loc["overall"]
    for rid in ids:
        assert loc[rid]["max_m"] < b.max_m, (rid, loc[rid])
    # the team used UWB fixes, not dead reckoning alone
    for rid in ids:
        assert _dig(m, "agents", rid, "counters", "fixes") >= 10, rid

    # the merged map against the ground truth
    mp = m["map"]
    assert mp["known_error"] < b.known_error, mp
    assert mp["explored_area_m2"] > b.min_area_m2, mp
    assert mp["occupied_precision"] > 0.5, mp

    # the sink got every robot's every tile (pushes, plus the final re-query) and no garbage
    sink = m["sink"]
    for rid in ids:
        assert sink["robots"][rid]["tiles_held"] == m["agents"][rid]["tiles"], rid
        assert sink["robots"][rid]["alive"], rid
        # 10 Hz nominal; at 10x the agents' 10 ms sleeps stretch it to ~7 Hz (measured), and a
        # busy sink coalesces some: a third of nominal still means a steady stream
        assert sink["robots"][rid]["poses"] > 0.3 * 10.0 * b.duration_s, rid
    assert sink["drops"] == {}
    assert sink["map_area_m2"] == pytest.approx(mp["explored_area_m2"])

    # the outputs a user looks at
    for name in ("merged.yaml", "merged.pgm", "merged.png", "truth.yaml", "metrics.json"):
        assert (tmp_path / name).is_file(), name
    rows = list(csv.DictReader((tmp_path / "trajectories.csv").read_text().splitlines()))
    assert {r["robot"] for r in rows} == set(ids)
    assert json.loads((tmp_path / "metrics.json").read_text())["world"] == world

    # a sink restarted on the mission's state directory has the very map it wrote
    cfg = SinkConfig(out_dir=tmp_path, state_dir=tmp_path / "sink-state",
                     mesh=loopback_settings(None))  # fmt: skip
    resumed = Sink(cfg, Mesh(cfg.mesh), RealClock())
    assert resumed.explored_area_m2() == pytest.approx(mp["explored_area_m2"])
    occupancy, origin = resumed.merged_grid().occupancy_dense(crop=True)
    written = read_map_server(tmp_path / "merged.yaml")
    assert np.array_equal(written.occupancy, occupancy)
    assert written.origin[:2] == pytest.approx(origin)


@pytest.mark.slow
async def test_the_team_filter_travels_with_the_turn_and_localises(tmp_path: Path) -> None:
    """estimator "team" (the TDMA default): each mover continues the joint filter the previous
    one published, fusing every round of its window, moving or standing.

    Measured (corridor, 120 simulated s at 10x): RMSE 0.018 m, max 0.043 m, one late
    hand-over (the very first window); the per-robot EKF on the same run: RMSE 0.070 m, max
    0.173 m."""
    settings = MissionSettings(
        world="corridor", robots=4, duration_s=120.0, speedup=10.0, out_dir=tmp_path,
        progress=False, write_logs=False,
    )  # fmt: skip
    m = (await mission(settings)).metrics
    assert m["localization"]["overall"]["rmse_m"] < 0.06, m["localization"]["overall"]
    for rid in ("0", "1", "2", "3"):
        c = _dig(m, "agents", rid, "counters")
        assert m["localization"][rid]["max_m"] < 0.2, (rid, m["localization"][rid])
        assert c["team_rounds"] >= 10, (rid, c)
        assert c["team_handover_late"] <= 2, (rid, c)
        assert c["team_states_adopted"] >= 10, (rid, c)
        assert c["team_states_bad"] == 0, (rid, c)
    # one robot built the first joint state; everyone else continued it
    assert sum(_dig(m, "agents", r, "counters", "team_rebuilds") for r in "0123") == 1


@pytest.mark.slow
async def test_with_exact_sensors_the_team_filter_stays_exact(tmp_path: Path) -> None:
    """Exact UWB, odometry and gyro leave the joint filter nothing to be wrong about but its
    timing: when a round is fused, which instant a burst belongs to, where the mover stood
    when it handed over. Any error there shows up here as drift of the whole team.

    Measured (corridor, 120 simulated s at 10x): RMSE 2.5 mm, max 9.4 mm; before those three
    were fixed (the hand-over before the base came to rest, rounds fused up to an odometry
    period behind, bursts stamped at the call's middle): RMSE 21 mm, max 45 mm."""
    from teamd.sim.robot import SimParams

    exact = SimParams(uwb_sigma_m=0.0, odom_noise_var_m2=0.0, gyro_noise_radps_rt_hz=0.0)
    settings = MissionSettings(
        world="corridor", robots=4, duration_s=120.0, speedup=10.0, out_dir=tmp_path,
        progress=False, write_logs=False, sim=exact,
    )  # fmt: skip
    m = (await mission(settings)).metrics
    assert m["localization"]["overall"]["rmse_m"] < 0.008, m["localization"]["overall"]
    for rid in ("0", "1", "2", "3"):
        assert m["localization"][rid]["max_m"] < 0.02, (rid, m["localization"][rid])
        c = _dig(m, "agents", rid, "counters")
        assert c["team_settle_late"] == 0, (rid, c)
        assert c["team_rounds"] >= 10, (rid, c)


@pytest.mark.slow
async def test_in_concurrent_mode_every_robot_runs_the_whole_teams_filter(tmp_path: Path) -> None:
    """Concurrent mode (everyone drives and ranges at once), estimator "auto" = "team": every
    robot's replica (teamd.replica) fuses everyone's odometry and rounds, and they all fuse the
    same rounds, because on loopback they all hear everything.

    Measured (corridor, 120 simulated s at 10x, seed 0): RMSE 0.024 m, max 0.073 m (0.040 /
    0.109 m before the start heading counted with the mission's 0.005 rad and before the
    robots waited for the team's calibration); the per-robot EKF then: 0.871 / 2.25 m."""
    settings = MissionSettings(
        world="corridor", robots=4, duration_s=120.0, speedup=10.0, out_dir=tmp_path,
        progress=False, write_logs=False, mode="concurrent",
    )  # fmt: skip
    m = (await mission(settings)).metrics
    assert m["localization"]["overall"]["rmse_m"] < 0.1, m["localization"]["overall"]
    reps = [_dig(m, "agents", rid, "replica") for rid in ("0", "1", "2", "3")]
    for rid, rep in zip("0123", reps, strict=True):
        assert m["localization"][rid]["max_m"] < 0.3, (rid, m["localization"][rid])
        assert rep["rounds"] >= 150, (rid, rep)
        assert rep["late_rounds"] <= 0.05 * rep["rounds"], (rid, rep)
        assert rep["bad_rounds"] == rep["bad_robots"] == 0, (rid, rep)
        # rounds that came before this robot's own start (robots finish initialising a few
        # tenths of a second apart): 3 and 7 of 319 seen
        assert rep["unknown_robot"] <= 0.05 * rep["rounds"], (rid, rep)
        assert _dig(m, "agents", rid, "counters", "team_rounds") == rep["rounds"]
    rounds = [r["rounds"] for r in reps]
    assert max(rounds) - min(rounds) <= 0.02 * max(rounds), rounds


@pytest.mark.slow
async def test_the_lidar_aid_fuses_wall_constraints_and_is_off_by_default(tmp_path: Path) -> None:
    """lidar_aid_hz > 0: the mover's scans are matched to its own map and the cross-track and
    heading constraint goes into the joint filter. Measured not to pay here (README): in the
    corridor (300 s at 10x) it takes the RMSE from 0.021 m to 0.127 m, for 5 ms CPU a match,
    because the own map is drawn from the team's own estimates. This run checks that it runs
    (constraints fused, few gated) and stays bounded."""
    settings = MissionSettings(
        world="corridor", robots=4, duration_s=80.0, speedup=10.0, out_dir=tmp_path,
        progress=False, write_logs=False, lidar_aid_hz=2.0,
    )  # fmt: skip
    m = (await mission(settings)).metrics
    for rid in ("0", "1", "2", "3"):
        c = _dig(m, "agents", rid, "counters")
        assert c["lidar_aid_matches"] >= 10, (rid, c)
        assert c["lidar_aid_fused"] >= 0.8 * c["lidar_aid_matches"], (rid, c)
        assert m["localization"][rid]["max_m"] < 0.5, (rid, m["localization"][rid])
    assert AgentConfig(robot_id=0).lidar_aid_hz == 0.0


async def test_the_physics_gives_up_a_stall_instead_of_racing_through_it() -> None:
    """After a stall the simulation catches up at most 5 physics steps and then keeps the
    pace: racing through seconds of simulated time would make every message in flight on the
    real radio (a joint state handed to the next mover) arrive seconds late."""
    import asyncio

    from teamd.mission import step_simulation
    from teamd.sim.simulation import Simulation
    from teamd.sim.world import load_world
    from teamd.tdma_clock import ManualClock

    sim = Simulation(load_world("corridor"), n_robots=1)
    dt = sim.params.physics_dt_s
    pace = ManualClock()
    task = asyncio.create_task(step_simulation(sim, pace))
    try:
        await asyncio.wait_for(pace.wait_sleepers(1), 5.0)
        await pace.advance(10 * dt)  # on pace: ten steps
        await asyncio.wait_for(pace.wait_sleepers(1), 5.0)
        assert sim.t_s == pytest.approx(10 * dt)
        pace._t += 100.0  # a stall: the pace jumps 100 s while the loop does not run
        await asyncio.wait_for(pace.wait_sleepers(1), 5.0)
        for _ in range(50):  # let the loop run: no step may happen without the pace moving
            await asyncio.sleep(0)
        assert sim.t_s <= 10 * dt + 6 * dt + 1e-9  # the backlog it caught up, not 100 s
        t1 = sim.t_s
        await pace.advance(10 * dt)  # then on pace again
        await asyncio.wait_for(pace.wait_sleepers(1), 5.0)
        assert sim.t_s == pytest.approx(t1 + 10 * dt, abs=1.01 * dt)
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task


def test_the_robots_are_told_which_systematic_odometry_errors_the_simulator_makes() -> None:
    from teamd.sim.leapfrog import drift_params
    from teamd.sim.robot import SimParams

    zero = {"odom_scale_sigma": 0.0, "gyro_bias_sigma_radps": 0.0, "gyro_bias_walk_radps": 0.0}
    assert odometry_priors(SimParams(), "sim") == zero  # the paper's odometry: none
    assert odometry_priors(SimParams(), "hardware") == {}
    assert odometry_priors(drift_params(), "sim") == {}  # both kinds: the hardware priors
    one = SimParams(wheel_scale_error_per_robot={2: 0.01})
    assert odometry_priors(one, "sim") == {k: v for k, v in zero.items() if "gyro" in k}
    biased = SimParams(gyro_bias_sigma_radps=1e-4)
    assert odometry_priors(biased, "sim") == {"odom_scale_sigma": 0.0}
