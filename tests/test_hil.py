"""Hardware in the loop: real drivers over ptys served by a simulated robot (teamd.sim.hil).

The numerics (scan re-projection, odometry -> wheel ticks) are tested by properties; the device
tests open the real Pozyx, LDS-01 and OpenCR drivers on a HilRobot of a running Simulation and
compare what they read with the simulation's own values; the mission test runs the 4-robot
corridor scenario twice, all simulated and with robot 0 in the loop, over loopback Zenoh.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from contextlib import AsyncExitStack, asynccontextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teamd.agent import Agent, AgentDevices
from teamd.config import AgentConfig, SimDevices, SinkConfig
from teamd.errors import ConfigError
from teamd.grid import compare_maps
from teamd.io.base import Scan
from teamd.io.lds import LDS01
from teamd.io.opencr import TICKS_PER_REV, OpenCR, WheelOdometry, quaternion_yaw
from teamd.io.pozyx import Pozyx
from teamd.mesh import Mesh, free_tcp_port, loopback_settings
from teamd.sim.hil import HilRobot, OdometryWheels, ScanReprojector, driver_settings
from teamd.sim.simulation import SimParams, Simulation
from teamd.sim.world import load_world
from teamd.sink import Sink
from teamd.tdma_clock import ScaledClock

# Machine-shared CI: 5 simulated seconds per real second leaves headroom on 2 loaded cores.
SPEEDUP = 5.0
N = 360
STEP = 2.0 * math.pi / N


def _scan(ranges_m: np.ndarray, stamp_s: float = 0.0) -> Scan:
    angles = np.arange(N) * STEP
    return Scan(angles, ranges_m, np.ones(N), stamp_s, 3.5, 0.12)


def _circle_ranges(pose: tuple[float, float, float], radius_m: float) -> np.ndarray:
    """Ranges from ``pose`` inside a circular wall of ``radius_m`` centred on the origin."""
    x, y, th = pose
    a = th + np.arange(N) * STEP
    ux, uy = np.cos(a), np.sin(a)
    p = x * ux + y * uy
    return -p + np.sqrt(p * p + radius_m**2 - (x * x + y * y))


# ---------------------------------------------------------------------------------------------
# numerics


@given(
    st.integers(0, 2**32 - 1),
    st.floats(0.0, 0.5),
    st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi)),
)
def test_reprojection_from_the_scan_pose_is_the_scan(
    seed: int, p_missing: float, pose: tuple[float, float, float]
) -> None:
    rng = np.random.default_rng(seed)
    r = np.where(rng.random(N) < p_missing, np.inf, rng.uniform(0.13, 3.4, N))
    proj = ScanReprojector()
    proj.update(_scan(r), pose)
    out = proj.ranges_from(pose)
    np.testing.assert_array_equal(np.isinf(out), np.isinf(r))
    np.testing.assert_allclose(out[np.isfinite(r)], r[np.isfinite(r)], atol=1e-12)
    # a pose differing by a hair goes through the projection: still the scan, to 1e-9 m
    near = proj.ranges_from((pose[0] + 1e-12, pose[1], pose[2]))
    ok = np.isfinite(r)
    assert np.isfinite(near[ok]).all()
    np.testing.assert_allclose(near[ok], r[ok], atol=1e-9)


@given(
    st.floats(-0.05, 0.05),
    st.floats(-0.05, 0.05),
    st.floats(-0.6, 0.6),
    st.floats(1.0, 3.0),
)
def test_reprojection_matches_the_view_from_the_new_pose(
    dx: float, dy: float, dth: float, radius_m: float
) -> None:
    # A round room seen from its centre, re-projected to where the robot moved in 0.2 s.
    proj = ScanReprojector()
    proj.update(_scan(_circle_ranges((0.0, 0.0, 0.0), radius_m)), (0.0, 0.0, 0.0))
    out = proj.ranges_from((dx, dy, dth))
    truth = _circle_ranges((dx, dy, dth), radius_m)
    assert np.isfinite(out).all()  # no holes: a hole would be a free ray through the wall
    # interpolating a 1° chord of the wall: error below R·(1 - cos 0.5°) plus rounding
    assert np.max(np.abs(out - truth)) < radius_m * (1 - math.cos(STEP / 2)) + 1e-6


def test_reprojection_keeps_the_near_surface_and_no_phantoms() -> None:
    # A post 1 m ahead in front of a 3 m wall; beams 100..259 see nothing.
    r = np.full(N, 3.0)
    r[100:260] = np.inf
    r[-5:] = 1.0
    r[:6] = 1.0
    proj = ScanReprojector()
    proj.update(_scan(r), (0.0, 0.0, 0.0))
    out = proj.ranges_from((0.0, 0.03, 0.0))
    assert np.isinf(out[110:250]).all()  # no return stays no return
    # the post is still there, at about 1 m, and nothing nearer appears anywhere
    assert np.nanmin(out) > 0.95
    assert np.sum(np.abs(out - 1.0) < 0.05) >= 9


def test_reprojector_rejects_bad_input() -> None:
    proj = ScanReprojector()
    with pytest.raises(RuntimeError):
        proj.ranges_from((0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        proj.update(_scan(np.ones(N)), (math.nan, 0.0, 0.0))
    odd = Scan(np.linspace(0, 1, N), np.ones(N), np.ones(N), 0.0)
    with pytest.raises(ValueError, match="evenly spaced"):
        proj.update(odd, (0.0, 0.0, 0.0))


@settings(max_examples=60)
@given(st.integers(0, 2**32 - 1), st.integers(5, 200), st.integers(1, 3))
def test_wheel_ticks_reproduce_the_odometry_in_the_driver(
    seed: int, n_steps: int, every: int
) -> None:
    """The sim's odometry -> ticks + IMU yaw -> the driver's dead reckoning: the same path."""
    rng = np.random.default_rng(seed)
    # piecewise-constant twists, as the agent's 10 Hz drive commands give
    twists = np.repeat(
        np.column_stack((rng.uniform(-0.22, 0.22, n_steps), rng.uniform(-2.8, 2.8, n_steps))),
        5,
        axis=0,
    )[:n_steps]
    wheels = OdometryWheels()
    drv = WheelOdometry()
    to_ticks = TICKS_PER_REV / (2.0 * math.pi)
    x = y = th = 0.0
    dt = 0.02
    first: tuple[float, float, float] | None = None
    for k, (v, w) in enumerate(twists.tolist()):
        mid = th + 0.5 * w * dt
        x, y = x + v * dt * math.cos(mid), y + v * dt * math.sin(mid)
        th = math.remainder(th + w * dt, 2.0 * math.pi)
        state = wheels.update((x, y, th), v, w)
        if k % every:
            continue  # a slower poller skips table states
        if first is None:
            first = (x, y, th)
        seen = (x, y, th)  # the last state the driver read
        half = np.float32(state.yaw_rad / 2.0)  # the control table holds float32
        yaw = quaternion_yaw(float(np.cos(half)), 0.0, 0.0, float(np.sin(half)))
        odo = drv.update(
            round(state.left_rad * to_ticks), round(state.right_rad * to_ticks), yaw, 20 * k, 0.0
        )
    assert first is not None
    x, y, th = seen
    # The driver's frame starts at its first sample: compare motion relative to it.
    c, s = math.cos(first[2]), math.sin(first[2])
    ex = c * (x - first[0]) + s * (y - first[1])
    ey = -s * (x - first[0]) + c * (y - first[1])
    path_m = float(np.abs(twists[:, 0]).sum()) * dt
    # Skipping states loses the curvature inside them: second order in the turn per poll.
    tol_m = 2e-3 + (0.0 if every == 1 else 0.01 * path_m)
    assert math.hypot(odo.x_m - ex, odo.y_m - ey) < tol_m
    dth = math.remainder(odo.theta_rad - (th - first[2]), 2.0 * math.pi)
    assert abs(dth) < 1e-5
    assert drv.rebaselines == 0


def test_odometry_wheels_never_put_nan_on_the_wire() -> None:
    wheels = OdometryWheels()
    good = wheels.update((0.1, 0.0, 0.0), 0.1, 0.0)
    assert wheels.update((math.nan, 0.0, 0.0), 0.1, 0.0) == good


def test_driver_settings_scale_polling_not_link_safety() -> None:
    s1, s10 = driver_settings(1.0), driver_settings(10.0)
    assert s1.opencr.poll_period_s == pytest.approx(0.05)
    assert s10.opencr.poll_period_s == pytest.approx(0.005)
    assert s10.opencr.max_sample_age_s == pytest.approx(0.01)
    assert s10.pozyx.poll_interval_s == pytest.approx(0.0002)
    # the heartbeat and reply deadlines guard the real-time link: unchanged
    assert s10.opencr.heartbeat_period_s == s1.opencr.heartbeat_period_s == pytest.approx(0.1)
    assert s10.opencr.reply_timeout_s == s1.opencr.reply_timeout_s
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ConfigError):
            driver_settings(bad)


def test_hil_robot_rejects_bad_arguments() -> None:
    sim = Simulation(load_world("corridor", n_robots=2), n_robots=2, record=False)
    with pytest.raises(ConfigError, match="no robot 7"):
        HilRobot(sim, 7, speedup=5.0)
    with pytest.raises(ConfigError, match="speedup"):
        HilRobot(sim, 0, speedup=0.0)
    with pytest.raises(ConfigError, match="lidar_model"):
        HilRobot(sim, 0, speedup=5.0, lidar_model="rplidar")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# one robot's real drivers against the simulation


@dataclass
class _Rig:
    sim: Simulation
    clock: ScaledClock
    hil: HilRobot
    devices: AgentDevices


@asynccontextmanager
async def _rig(
    tmp_path: Path, params: SimParams, lidar_model: str = "lds01"
) -> AsyncIterator[_Rig]:
    world = load_world("corridor", n_robots=4)
    sim = Simulation(world, params, n_robots=4, record=False)
    clock = ScaledClock(SPEEDUP)
    async with AsyncExitStack() as stack:
        hil = await stack.enter_async_context(
            HilRobot(sim, 0, speedup=SPEEDUP, lidar_model=lidar_model, link_dir=tmp_path / "r0")  # type: ignore[arg-type]
        )
        stop = asyncio.Event()
        task = asyncio.create_task(sim.run(clock, stop), name="sim")

        async def halt() -> None:
            stop.set()
            await task

        stack.push_async_callback(halt)
        devices = await hil.open_devices(stack, clock)
        yield _Rig(sim, clock, hil, devices)


async def _fresh_scan(rig: _Rig) -> Scan:
    """A revolution that started after this call (the robot stood still all through it)."""
    t = rig.clock.now()
    while True:
        scan = await rig.devices.lidar.read_scan(timeout_s=5.0)
        if scan.stamp_s > t + 0.15:
            return scan


@pytest.mark.parametrize("model", ["lds01", "lds02"])
async def test_standing_robot_sees_the_sim_scan_through_the_lds_driver(
    tmp_path: Path, model: str
) -> None:
    async with _rig(tmp_path, SimParams(lidar_sigma_m=0.0), model) as rig:
        scan = await _fresh_scan(rig)
        truth = rig.sim.latest_scan(0)
        assert truth is not None
        ok = np.isfinite(truth.ranges_m)
        got = np.where(np.isnan(scan.ranges_m), np.inf, scan.ranges_m)
        if model == "lds01":
            # Same 1° beams: millimetre rounding only, and no return stays no return.
            np.testing.assert_array_equal(np.isinf(got), ~ok)
            assert np.max(np.abs(got[ok] - truth.ranges_m[ok])) <= 0.0006
        else:
            # LD08 geometry inverted by the emulator and corrected by the driver, 1° bins.
            both = ok & np.isfinite(got)
            assert both.sum() > 0.9 * ok.sum()
            assert np.median(np.abs(got[both] - truth.ranges_m[both])) < 0.01
        # Stamped on the sim clock, within a revolution of the scan it shows.
        assert abs(scan.stamp_s - rig.clock.now()) < 1.0
        assert rig.devices.lidar.counters.frames > 0
        assert rig.devices.lidar.counters.bad_frames == 0


async def test_pozyx_driver_ranges_what_the_sim_measures(tmp_path: Path) -> None:
    async with _rig(tmp_path, SimParams(uwb_sigma_m=0.0)) as rig:
        t0 = rig.clock.now()
        readings = await rig.devices.radio.range_many([1, 2, 3], samples=10)
        for peer, reading in readings.items():
            assert reading is not None
            true_m = math.dist(rig.sim.true_pose(0)[:2], rig.sim.true_pose(peer)[:2])
            assert reading.mean_m == pytest.approx(true_m, abs=0.001)  # Pozyx reports mm
            assert reading.n_samples == 10
        # 30 exchanges at 20 Hz of simulated time: about 1.5 s of sim time (slower if loaded)
        assert 1.4 < rig.clock.now() - t0 < 6.0
        assert rig.hil.pozyx.rangings >= 30
        assert await rig.devices.radio.range(9) is None  # nobody has id 9


async def test_opencr_driver_odometry_follows_the_sim_and_stops_on_close(tmp_path: Path) -> None:
    async with _rig(tmp_path, SimParams(wheel_scale_error=0.03, gyro_bias_radps=0.01)) as rig:
        base, sim = rig.devices.base, rig.sim
        start = await base.read_odometry()
        sim0 = sim.odometry(0)
        for _ in range(20):  # 2 s of simulated time on an arc
            await base.set_velocity(0.15, 0.6)
            await rig.clock.sleep(0.1)
        await base.stop()
        await rig.clock.sleep(0.5)
        odo, truth = await base.read_odometry(), sim.odometry(0)
        # the drifting sim odometry, not the truth: both moved the same way from the start
        assert math.hypot(truth.x_m - sim0.x_m, truth.y_m - sim0.y_m) > 0.2
        assert odo.x_m - start.x_m == pytest.approx(truth.x_m - sim0.x_m, abs=0.005)
        assert odo.y_m - start.y_m == pytest.approx(truth.y_m - sim0.y_m, abs=0.005)
        # the gyro bias turns the odometry while it stands: a poll's lag (<= 0.25 s) is 2.5 mrad
        assert math.remainder(odo.theta_rad - truth.theta_rad, math.tau) == pytest.approx(
            math.remainder(start.theta_rad - sim0.theta_rad, math.tau), abs=5e-3
        )
        emu = rig.hil.opencr
        assert emu.watchdog_trips == 0
        assert emu.heartbeat_changes >= 3  # 100 ms real apart
        assert isinstance(base, OpenCR)
        assert base.odometry.rebaselines == 0
        await base.set_velocity(0.1, 0.0)
        await emu.wait_until(lambda: emu.applied == (0.1, 0.0), timeout_s=2.0)
        await base.__aexit__(None, None, None)  # what the agent's exit does
        assert emu.commanded == (0.0, 0.0)
        assert not emu.torque_enabled
        await emu.wait_until(lambda: emu.applied == (0.0, 0.0), timeout_s=2.0)
        assert (sim.fleet.cmd_v[0], sim.fleet.cmd_w[0]) == (0.0, 0.0)


async def test_hot_unplug_through_the_stable_ports(tmp_path: Path) -> None:
    async with _rig(tmp_path, SimParams()) as rig:
        assert rig.hil.ports["lidar"] == f"pty:{tmp_path / 'r0' / 'lidar'}"
        lidar, radio = rig.devices.lidar, rig.devices.radio
        assert isinstance(lidar, LDS01)
        assert isinstance(radio, Pozyx)
        assert rig.hil.lidar is not None
        await rig.hil.lidar.unplug()
        rig.hil.pozyx.unplug()
        await radio.wait_disconnected(timeout_s=2.0)
        assert not (tmp_path / "r0" / "lidar").exists()
        await rig.hil.lidar.replug()
        rig.hil.pozyx.replug()
        await lidar.wait_connected(timeout_s=5.0)
        await radio.wait_connected(timeout_s=5.0)
        await _fresh_scan(rig)
        assert await radio.range(1) is not None
        assert lidar.counters.reconnects >= 1
        assert radio.counters.reconnects >= 1


# ---------------------------------------------------------------------------------------------
# the mission: robot 0 in the loop, the others simulated, all over loopback Zenoh


@dataclass
class _Outcome:
    loc_rmse_m: dict[int, float]
    map_known_error: float
    map_precision: float
    explored_m2: float
    sink_robots_alive: list[int]
    agents: dict[int, dict[str, object]]
    hil: dict[str, object] | None
    driver_counters: dict[str, dict[str, int]]
    sim_lag_warnings: int
    max_loop_stall_s: float


async def _mission(hil_ids: set[int], duration_s: float, out_dir: Path, seed: int = 3) -> _Outcome:
    """The corridor scenario as ``teamd sim`` builds it (teamd.mission), HIL for ``hil_ids``."""
    world = load_world("corridor", seed=seed, n_robots=4)
    sim = Simulation(world, SimParams(), seed=seed, n_robots=4, record=False)
    ids = sim.robot_ids
    starts = {r.robot_id: r for r in world.scenario.robots}
    ports = [free_tcp_port() for _ in range(len(ids) + 1)]
    sink_cfg = SinkConfig(mesh=loopback_settings(ports[0]), out_dir=out_dir)
    errors: dict[int, list[float]] = {rid: [] for rid in ids}
    hils: dict[int, HilRobot] = {}
    async with AsyncExitStack() as stack:
        sink_mesh = await stack.enter_async_context(Mesh(sink_cfg.mesh))
        meshes = [
            await stack.enter_async_context(Mesh(loopback_settings(ports[i + 1], [ports[0]])))
            for i in range(len(ids))
        ]
        clock = ScaledClock(SPEEDUP)
        sink = Sink(sink_cfg, sink_mesh, clock)
        agents: list[Agent] = []
        for i, rid in enumerate(ids):
            st_ = starts[rid]
            cfg = AgentConfig(
                robot_id=rid,
                initial_pose=(st_.x_m, st_.y_m, st_.theta_rad),
                target_heading_rad=st_.target_heading_rad,
                waypoints=st_.waypoints,
                team_members=tuple(ids),
                mesh=meshes[i].settings,
                devices=SimDevices(world="corridor", seed=seed),
            )
            if rid in hil_ids:
                hil = await stack.enter_async_context(HilRobot(sim, rid, speedup=SPEEDUP))
                hils[rid] = hil
                devices = await hil.open_devices(stack, clock)
            else:
                devices = AgentDevices(
                    await stack.enter_async_context(sim.radio(rid)),
                    await stack.enter_async_context(sim.lidar(rid)),
                    await stack.enter_async_context(sim.base(rid)),
                )
            agents.append(Agent(cfg, devices, meshes[i], clock))

        async def record_errors() -> None:
            while True:
                for a in agents:
                    tx, ty, _ = sim.true_pose(a.id)
                    errors[a.id].append(math.hypot(a.pose.x_m - tx, a.pose.y_m - ty))
                await clock.sleep(0.5)

        stall = [0.0]

        async def probe_loop() -> None:
            # How late the event loop runs a 20 ms timer: the firmware's watchdog sees the same.
            loop = asyncio.get_running_loop()
            while True:
                t = loop.time()
                await asyncio.sleep(0.02)
                stall[0] = max(stall[0], loop.time() - t - 0.02)

        async def run_all() -> None:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(sim.run(clock), name="simulation")
                tg.create_task(sink.run(), name="sink")
                for a in agents:
                    tg.create_task(a.run(), name=f"agent-{a.id}")
                tg.create_task(record_errors(), name="recorder")
                tg.create_task(probe_loop(), name="loop-probe")

        runner = asyncio.create_task(run_all())
        await clock.sleep_until(duration_s)
        for a in agents:
            await sink.fetch_missing(a.id)
        counters = {
            name: dev.counters.as_dict()
            for rid in hil_ids
            for name, dev in (
                ("radio", agents[ids.index(rid)].devices.radio),
                ("lidar", agents[ids.index(rid)].devices.lidar),
                ("base", agents[ids.index(rid)].devices.base),
            )
        }
        hil_status = {str(r): h.status() for r, h in hils.items()} or None
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
        merged = sink.merged_grid()
        err = compare_maps(merged, world.occupied, world.resolution_m, world.origin_xy)
        return _Outcome(
            loc_rmse_m={r: float(np.sqrt(np.mean(np.square(e)))) for r, e in errors.items()},
            map_known_error=err.known_error,
            map_precision=err.occupied_precision,
            explored_m2=merged.explored_area_m2(),
            sink_robots_alive=sorted(r for r, v in sink.robots.items() if v.alive),
            agents={a.id: a.status() for a in agents},
            hil=hil_status,
            driver_counters=counters,
            sim_lag_warnings=sim.lag_warnings,
            max_loop_stall_s=stall[0],
        )


@pytest.mark.slow
@pytest.mark.timeout(150)
async def test_mission_with_robot_0_in_the_loop_maps_like_the_all_sim_run(tmp_path: Path) -> None:
    duration_s = 60.0
    wall0 = time.monotonic()
    base = await _mission(set(), duration_s, tmp_path / "all-sim")
    hil = await _mission({0}, duration_s, tmp_path / "hil")
    wall_s = time.monotonic() - wall0
    print(f"all-sim: {base}\nHIL: {hil}\nwall {wall_s:.1f} s")

    # The drivers carried real traffic and the firmware never lost the link.
    c = hil.driver_counters
    assert c["radio"]["frames"] > 100
    assert c["lidar"]["frames"] > 60 * 5 * 0.5 * duration_s  # packets: ≥ half of 300/s
    assert c["base"]["frames"] > 100
    assert c["lidar"]["bad_frames"] == c["base"]["bad_frames"] == 0
    assert hil.hil is not None
    trips = hil.hil["0"]["opencr"]["watchdog_trips"]  # type: ignore[index]
    # The watchdog is real time (500 ms after the last 100 ms heartbeat). Only an event loop
    # stalled for that long (a starved machine) may trip it, and stopping is then right.
    assert trips == 0 or hil.max_loop_stall_s > 0.35, (
        f"{trips} watchdog trips with the loop never stalled over {hil.max_loop_stall_s:.2f} s"
    )
    counters0 = hil.agents[0]["counters"]
    assert isinstance(counters0, dict)
    assert counters0["fixes"] >= 3  # robot 0 trilaterated through the Pozyx driver (3 windows)
    assert counters0["scans_integrated"] > 20  # and mapped through the LDS driver

    # Localisation of robot 0: the same estimator on the same noise model. The all-sim run
    # gives 2-5 cm RMSE (README figures); the real drivers add odometry read at 20 Hz of sim
    # time with a poll's latency and ranging paced by the driver. Bound: twice the all-sim
    # figure plus 5 cm, and under 15 cm absolute (a grid cell is 5 cm; a robot lost by one
    # TDMA window's drift would be ~0.3 m off).
    assert hil.loc_rmse_m[0] < min(2.0 * base.loc_rmse_m[0] + 0.05, 0.15)
    for rid in (1, 2, 3):
        assert hil.loc_rmse_m[rid] < 0.15

    # The merged map: same area explored within 25 %, and wrong cells among the known ones
    # within 4 points of the all-sim run. Measured on this scenario: all-sim 2.2-2.8 % at
    # 5x on an idle machine, up to 5.7 % when the machine is starved (drift between fixes
    # grows when the agents' loops run late); HIL runs 2.3-5.7 % alongside.
    assert hil.explored_m2 > 0.75 * base.explored_m2
    assert hil.map_known_error < base.map_known_error + 0.04
    assert hil.map_precision > base.map_precision - 0.1
    assert hil.sink_robots_alive == [0, 1, 2, 3]
