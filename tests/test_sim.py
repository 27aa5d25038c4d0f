"""The simulator: physics, odometry, LiDAR and UWB models, devices, loop, logs, determinism."""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from teamd.errors import ConfigError
from teamd.sim.devices import LatestScan, disc_hits, uwb_sample
from teamd.sim.logs import read_sensor_log
from teamd.sim.robot import SimParams, arc_step, wheel_speeds
from teamd.sim.simulation import Simulation, run_standalone
from teamd.sim.world import RobotStart, Scenario, World, load_world
from teamd.tdma_clock import ManualClock, TdmaSchedule

RES = 0.05


def room(
    starts: list[tuple[float, float, float]],
    *,
    size_m: tuple[float, float] = (10.0, 6.0),
    wall_x_m: float | None = None,
) -> World:
    """A walled rectangular room (origin at its corner), optionally split by a wall at x."""
    w, h = round(size_m[0] / RES), round(size_m[1] / RES)
    occ = np.zeros((h, w), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    if wall_x_m is not None:
        c = round(wall_x_m / RES)
        occ[:, c : c + 2] = True
    robots = tuple(RobotStart(i, x, y, th, th) for i, (x, y, th) in enumerate(starts))
    return World("room", occ, RES, (0.0, 0.0), Scenario("room", robots, 60.0))


QUIET = SimParams(
    odom_noise_var_m2=0.0, lidar_sigma_m=0.0, uwb_sigma_m=0.0, gyro_noise_radps_rt_hz=0.0
)


def drive_straight(sim: Simulation, robot_id: int, v: float, seconds: float) -> None:
    sim.set_command(robot_id, v, 0.0)
    for _ in range(round(seconds / sim.params.physics_dt_s)):
        sim.step()


# --- parameters --------------------------------------------------------------------------------


def test_defaults_are_the_papers_and_turtlebot_constants() -> None:
    p = SimParams()
    assert (p.max_v_mps, p.max_w_radps) == (0.22, 2.84)
    assert (p.wheel_separation_m, p.wheel_radius_m, p.robot_radius_m) == (0.160, 0.033, 0.105)
    assert (p.lidar_beams, p.lidar_rate_hz, p.lidar_sigma_m) == (360, 5.0, 0.01)
    assert (p.lidar_min_m, p.lidar_max_m) == (0.12, 3.5)
    assert (p.uwb_sigma_m, p.uwb_rate_hz, p.uwb_nlos) == (0.10, 20.0, False)


def test_params_reject_typos_and_nonsense() -> None:
    with pytest.raises(ValidationError, match="extra"):
        SimParams(lidar_hz=1.0)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="uwb_nlos_bias_m"):
        SimParams(uwb_nlos_bias_m=(1.5, 0.3))
    with pytest.raises(ValidationError, match="lidar_min_m"):
        SimParams(lidar_min_m=4.0)
    with pytest.raises(ValidationError):
        SimParams(physics_dt_s=0.0)


def test_simulation_rejects_unknown_robots_and_counts() -> None:
    world = room([(1.0, 1.0, 0.0)])
    with pytest.raises(ConfigError, match="has 1 robot starts"):
        Simulation(world, n_robots=3)
    sim = Simulation(world)
    with pytest.raises(ConfigError, match="no robot 7"):
        sim.radio(7)
    with pytest.raises(ValueError, match="finite"):
        sim.set_command(0, math.nan, 0.0)


# --- kinematics --------------------------------------------------------------------------------

_CORRIDOR_SIM = Simulation(load_world("corridor"), n_robots=4)


@given(
    st.floats(min_value=-0.3, max_value=0.3),
    st.floats(min_value=-3.0, max_value=3.0),
    st.integers(min_value=1, max_value=50),
)
def test_arc_step_is_exact_whatever_the_step_count(v: float, w: float, n: int) -> None:
    pose = np.array([[0.3, -0.2, 0.4]])
    total_s = 1.0
    one = arc_step(pose, np.array([v * total_s]), np.array([w * total_s]))
    many = pose
    for _ in range(n):
        many = arc_step(many, np.array([v * total_s / n]), np.array([w * total_s / n]))
    assert np.allclose(one[:, :2], many[:, :2], atol=1e-9)
    assert math.isclose(math.cos(one[0, 2] - many[0, 2]), 1.0, abs_tol=1e-12)  # same heading mod 2π


_pose_st = st.tuples(
    st.floats(-50.0, 50.0), st.floats(-50.0, 50.0), st.floats(-math.pi, math.pi, exclude_max=True)
)


@given(_pose_st, st.floats(-0.01, 0.01), st.floats(-0.06, 0.06))
def test_arc_step_of_one_robot_is_the_arrays_step(
    pose: tuple[float, float, float], ds: float, dth: float
) -> None:
    """The plain-float path for a single mover gives what the array path gives for it."""
    one = arc_step(np.array([pose]), np.array([ds]), np.array([dth]))
    two = arc_step(np.array([pose, pose]), np.array([ds, ds]), np.array([dth, dth]))
    assert np.allclose(one[0, :2], two[0, :2], rtol=0, atol=1e-12)
    assert math.isclose(math.cos(one[0, 2] - two[0, 2]), 1.0, abs_tol=1e-15)
    assert -math.pi <= one[0, 2] < math.pi


@given(st.lists(st.tuples(st.floats(-5.0, 45.0), st.floats(-6.0, 6.0)), min_size=1, max_size=4))
def test_the_collision_pretest_on_a_few_movers_is_the_arrays(xy: list[tuple[float, float]]) -> None:
    """Up to four movers the wall pre-test runs on plain floats: the same answer as on arrays
    (checked by padding the same points past the scalar limit)."""
    fleet = _CORRIDOR_SIM.fleet
    pts = np.array(xy, dtype=np.float64)
    few = fleet._surely_free(pts)
    many = fleet._surely_free(np.vstack([pts] * 5))[: len(xy)]
    assert few.tolist() == many.tolist()


_FIVE = Simulation(load_world("corridor", n_robots=5), n_robots=5)


@given(
    st.lists(st.tuples(st.floats(2.0, 6.0), st.floats(-0.8, 0.8)), min_size=4, max_size=4),
    st.tuples(st.floats(-0.02, 0.02), st.floats(-0.02, 0.02)),
    st.integers(0, 3),
)
def test_the_robot_rule_for_one_mover_is_the_arrays(
    xy: list[tuple[float, float]], step: tuple[float, float], i: int
) -> None:
    """One mover (TDMA) takes the plain-float robot rule; the array rule gives the same for
    it when a second, far-off mover rides along (robot 4, 30 m down the corridor)."""
    fleet = _FIVE.fleet
    fleet.pose[:4, :2] = xy
    fleet.pose[4] = (35.0, 0.0, 0.0)
    cand = np.array([[xy[i][0] + step[0], xy[i][1] + step[1], 0.0]])
    alone = fleet.blocked(np.array([i]), cand)
    with_far = fleet.blocked(np.array([i, 4]), np.vstack([cand, [[35.01, 0.0, 0.0]]]))
    assert alone[0] == with_far[0]


def test_quarter_circle_lands_where_geometry_says() -> None:
    # v/w = 1 m radius; a quarter turn from the origin heading +x ends at (1, 1) heading +y.
    out = arc_step(np.zeros((1, 3)), np.array([math.pi / 2]), np.array([math.pi / 2]))
    assert out[0] == pytest.approx([1.0, 1.0, math.pi / 2])


def test_wheel_limit_keeps_curvature() -> None:
    left, right = wheel_speeds(np.array([0.22]), np.array([2.84]), 0.16, 0.22)
    assert max(abs(left[0]), abs(right[0])) == pytest.approx(0.22)
    v = (left + right) / 2
    w = (right - left) / 0.16
    assert w[0] / v[0] == pytest.approx(2.84 / 0.22)


# --- odometry ----------------------------------------------------------------------------------


def test_odometry_scale_error_matches_configuration() -> None:
    world = room([(1.0, 3.0, 0.0), (1.0, 1.0, 0.0)])
    params = QUIET.model_copy(update={"wheel_scale_error_per_robot": {0: 0.05, 1: -0.02}})
    sim = Simulation(world, params, record=False)
    sim.set_command(1, 0.2, 0.0)
    drive_straight(sim, 0, 0.2, 10.0)
    for rid, scale in ((0, 1.05), (1, 0.98)):
        true_m = sim.true_pose(rid)[0] - 1.0
        odom = sim.odometry(rid)
        assert true_m == pytest.approx(2.0, abs=1e-6)
        assert odom.x_m / true_m == pytest.approx(scale, rel=1e-9)
        assert odom.v_mps == pytest.approx(0.2 * scale)


def test_odometry_noise_is_a_random_walk_in_distance() -> None:
    # Per wheel, variance odom_noise_var_m2 per metre: over 2 m the heading error has
    # sigma = sqrt(2 * var * d) / separation.
    var = 1e-4
    n = 40
    starts = [(1.0, 0.3 + 0.14 * i, 0.0) for i in range(n)]
    world = room(starts, size_m=(10.0, 6.5))
    params = SimParams(odom_noise_var_m2=var, robots_collide=False, odom_heading="wheels")
    sim = Simulation(world, params, record=False)
    for rid in sim.robot_ids:
        sim.set_command(rid, 0.2, 0.0)
    for _ in range(500):  # 10 s: 2 m each
        sim.step()
    th = np.array([sim.odometry(r).theta_rad for r in sim.robot_ids])
    expected = math.sqrt(2 * var * 2.0) / 0.16
    assert np.std(th) == pytest.approx(expected, rel=0.3)
    assert abs(np.mean(th)) < 3 * expected / math.sqrt(n)


def test_gyro_bias_turns_the_odometry_heading_of_a_standing_robot() -> None:
    world = room([(2.0, 2.0, 0.5)])
    sim = Simulation(world, QUIET.model_copy(update={"gyro_bias_radps": 0.01}), record=False)
    for _ in range(5000):  # 100 s
        sim.step()
    assert sim.odometry(0).theta_rad == pytest.approx(1.0, abs=1e-9)
    assert sim.true_pose(0) == (2.0, 2.0, 0.5)


def test_per_robot_systematic_draws_are_seeded_and_independent() -> None:
    world = room([(1.0 + i, 1.0, 0.0) for i in range(4)])
    p = SimParams(wheel_scale_error_sigma=0.02)
    a = Simulation(world, p, seed=3).fleet.wheel_scale
    b = Simulation(world, p, seed=3).fleet.wheel_scale
    c = Simulation(world, p, seed=4).fleet.wheel_scale
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert len(set(a.tolist())) == 4
    assert 0.0 < np.std(a) < 0.1
    pinned = Simulation(
        world, p.model_copy(update={"wheel_scale_error_per_robot": {2: 0.1}}), seed=3
    ).fleet.wheel_scale
    assert pinned[2] == 0.1
    assert np.array_equal(np.delete(pinned, 2), np.delete(a, 2))


# --- collisions --------------------------------------------------------------------------------


def test_robot_stops_at_a_wall_and_its_wheels_stop_too() -> None:
    world = room([(9.0, 3.0, 0.0)])
    sim = Simulation(world, QUIET, record=False)
    drive_straight(sim, 0, 0.22, 10.0)
    x, y, _ = sim.true_pose(0)
    assert world.is_free(x, y, 0.105)
    assert x > 9.7  # it got to the wall (inner face at 9.95 m)
    assert int(sim.fleet.collisions[0]) > 100
    # Odometry counts only the travel that happened.
    assert sim.odometry(0).x_m == pytest.approx(x - 9.0, abs=1e-9)
    sim.set_command(0, 0.0, 1.0)  # turning in place against the wall is allowed
    for _ in range(50):
        sim.step()
    assert sim.true_pose(0)[2] == pytest.approx(1.0, abs=1e-9)


def test_robots_driving_head_on_stop_apart() -> None:
    world = room([(3.0, 3.0, 0.0), (5.0, 3.0, math.pi)])
    sim = Simulation(world, QUIET, record=False)
    sim.set_command(1, 0.2, 0.0)
    drive_straight(sim, 0, 0.2, 10.0)
    gap = math.dist(sim.true_pose(0)[:2], sim.true_pose(1)[:2])
    assert 0.21 <= gap < 0.22  # touching, not overlapping
    assert int(sim.fleet.collisions.sum()) > 0


# --- LiDAR -------------------------------------------------------------------------------------


def first_scan(sim: Simulation, robot_id: int) -> np.ndarray:
    while sim.latest_scan(robot_id) is None:
        sim.step()
    scan = sim.latest_scan(robot_id)
    assert scan is not None
    return scan.ranges_m


def test_scan_matches_world_raycast_within_noise() -> None:
    pose = (3.3, 2.1, 0.7)
    world = room([pose])
    sim = Simulation(world, seed=5)
    ranges = first_scan(sim, 0)
    truth = world.raycast(pose[0], pose[1], pose[2] + sim.beam_angles_rad, 3.5)
    seen = np.isfinite(ranges)
    # A return exactly where the geometry has a wall within range; noise may only flip beams
    # whose wall is at the 3.5 m edge.
    flipped = seen != np.isfinite(truth)
    assert np.all(np.abs(truth[flipped] - 3.5) < 0.05)
    both = seen & np.isfinite(truth)
    err = ranges[both] - truth[both]
    assert both.sum() > 100
    assert abs(err.mean()) < 3 * 0.01 / math.sqrt(both.sum())
    assert err.std() == pytest.approx(0.01, rel=0.15)


def test_other_robots_appear_in_scans() -> None:
    world = room([(2.0, 3.0, 0.0), (3.0, 3.0, 0.0)])
    sim = Simulation(world, QUIET)
    ranges = first_scan(sim, 0)
    assert ranges[0] == pytest.approx(1.0 - 0.105, abs=1e-9)  # the body straight ahead
    half_deg = math.degrees(math.asin(0.105 / 1.0))
    k = math.floor(half_deg)
    assert np.all(ranges[1 : k + 1] < 1.0)
    assert np.all(ranges[k + 2 : 20] > 3.0)  # past the body: the far wall or nothing


@given(st.integers(min_value=0, max_value=2**31))
def test_disc_hits_match_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    poses = np.column_stack((rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), rng.uniform(-7, 7, 2)))
    centres = rng.uniform(-2, 2, (4, 2))
    scanner = np.repeat(np.arange(2), 4)
    got = disc_hits(poses, scanner, np.tile(centres, (2, 1)), 0.105, 90)
    for i in range(2):
        a = poses[i, 2] + 2 * np.pi * np.arange(90) / 90
        best = np.full(90, np.inf)
        for c in centres:
            rel = c - poses[i, :2]
            d2 = rel @ rel
            if d2 <= 0.105**2:
                continue
            p = np.cos(a) * rel[0] + np.sin(a) * rel[1]
            disc = 0.105**2 - (d2 - p * p)
            t = np.where(disc >= 0, p - np.sqrt(np.maximum(disc, 0)), np.inf)
            best = np.minimum(best, np.where(t > 0, t, np.inf))
        assert np.array_equal(np.isfinite(best), np.isfinite(got[i]))
        fin = np.isfinite(best)
        assert np.allclose(got[i][fin], best[fin], atol=1e-9)


def test_lidar_rate_is_configurable() -> None:
    world = room([(2.0, 2.0, 0.0)])
    for rate, expected in ((5.0, 50), (0.1, 1)):
        sim = Simulation(world, SimParams(lidar_rate_hz=rate))
        for _ in range(500):  # 10 s
            sim.step()
        assert sim.scans_made == expected


async def test_lidar_device_latest_scan_wins_and_counts_drops() -> None:
    world = room([(2.0, 2.0, 0.0)])
    sim = Simulation(world)
    async with sim.lidar(0) as lidar:
        for _ in range(30):  # 0.6 s: three revolutions
            sim.step()
        scan = await lidar.read_scan(timeout_s=1.0)
        assert scan.stamp_s == pytest.approx(0.6)
        assert lidar.counters.dropped == 2
        assert scan.ranges_m.shape == scan.angles_rad.shape == (360,)


async def test_latest_scan_slot_wakes_a_waiting_reader() -> None:
    slot = LatestScan()
    world = room([(2.0, 2.0, 0.0)])
    sim = Simulation(world)
    getter = asyncio.create_task(slot.get())
    await asyncio.sleep(0)
    assert not getter.done()
    scan = first_scan(sim, 0)
    slot.put(sim.latest_scans[0])  # type: ignore[arg-type]
    got = await asyncio.wait_for(getter, 1.0)
    assert np.array_equal(got.ranges_m, scan)


# --- UWB ---------------------------------------------------------------------------------------


def test_uwb_model_mean_and_sigma() -> None:
    rng = np.random.default_rng(11)
    p = SimParams()
    samples = np.array([uwb_sample(4.0, True, p, rng) for _ in range(4000)], dtype=float)
    assert abs(samples.mean() - 4.0) < 4 * 0.1 / math.sqrt(4000)
    assert samples.std() == pytest.approx(0.10, rel=0.05)
    assert uwb_sample(4.0, False, p, rng) is None  # paper eq. (1): no line of sight, no reading
    assert uwb_sample(31.0, True, p, rng) is None  # beyond the maximum range


def test_uwb_nlos_option_adds_a_positive_bias() -> None:
    rng = np.random.default_rng(12)
    p = SimParams(uwb_nlos=True, uwb_nlos_bias_m=(0.3, 1.5))
    s = np.array([uwb_sample(4.0, False, p, rng) for _ in range(4000)], dtype=float)
    assert s.mean() - 4.0 == pytest.approx(0.9, abs=0.03)
    assert np.percentile(s, 1) > 4.0  # bias >= 0.3 m dominates sigma 0.1 m
    assert s.std() == pytest.approx(math.sqrt(1.2**2 / 12 + 0.01), rel=0.1)


def test_uwb_sees_walls_in_the_world() -> None:
    world = room([(2.0, 3.0, 0.0), (6.0, 3.0, 0.0), (2.0, 1.0, 0.0)], wall_x_m=4.0)
    sim = Simulation(world)
    assert sim.uwb_sample(0, 1) is None  # through the wall
    r = sim.uwb_sample(0, 2)
    assert r is not None
    assert abs(r - 2.0) < 0.5
    nlos = Simulation(world, SimParams(uwb_nlos=True))
    r = nlos.uwb_sample(0, 1)
    assert r is not None
    assert r > 4.0
    log = sim.log.robots[0]
    assert log.range_peer.tolist() == [1, 2]
    assert np.isnan(log.range_m[0])
    assert log.range_los.tolist() == [False, True]
    assert log.range_true_m == pytest.approx([4.0, 2.0])


async def test_radio_range_takes_ten_samples_on_the_simulated_clock() -> None:
    world = room([(2.0, 3.0, 0.0), (5.0, 3.0, 0.0)])
    sim = Simulation(world, seed=2)
    clock = ManualClock()
    stop = asyncio.Event()
    runner = asyncio.create_task(sim.run(clock, stop))
    await asyncio.wait_for(clock.wait_sleepers(1), 5.0)
    async with sim.radio(0) as radio:
        assert radio.own_id == 0
        ranging = asyncio.create_task(radio.range(1, samples=10, timeout_s=10.0))
        await asyncio.sleep(0)  # let it take its first sample slot at t = 0
        await clock.advance(1.0)
        reading = await asyncio.wait_for(ranging, 10.0)
        assert reading is not None
        assert reading.n_samples == 10
        assert reading.stamp_s == pytest.approx(0.5, abs=0.021)  # 10 samples at 20 Hz
        # the samples' mean instant, not the call's middle (0.25 s): each exchange completes
        # at the end of its period, so a moving robot's mean range is its range at 0.275 s
        assert reading.mid_s == pytest.approx(0.275, abs=0.021)
        assert abs(reading.mean_m - 3.0) < 0.15
        assert await radio.range(9, timeout_s=1.0) is None  # nobody with that id
        assert (await radio.settings()).channel == 5
    assert sim.t_s == 1.0
    stop.set()
    await clock.advance(0.1)
    await asyncio.wait_for(runner, 5.0)
    assert sim.t_s == 1.0  # stopped at the next step's wake-up, without taking it


# --- base, loop --------------------------------------------------------------------------------


async def test_base_device_drives_the_physics_and_stops_on_exit() -> None:
    world = room([(2.0, 3.0, 0.0)])
    sim = Simulation(world, QUIET, record=False)
    async with sim.base(0) as base:
        await base.set_velocity(1.0, 0.0)  # clamped to 0.22 by the base class
        for _ in range(50):
            sim.step()
        odom = await base.read_odometry()
        assert odom.x_m == pytest.approx(0.22, abs=1e-9)
        assert odom.stamp_s == pytest.approx(1.0)
        assert (await base.read_battery()).percent == 100.0
    x_after_exit = sim.true_pose(0)[0]
    for _ in range(50):
        sim.step()
    assert sim.true_pose(0)[0] == x_after_exit


async def test_run_follows_the_clock_and_stops_on_the_event() -> None:
    world = room([(2.0, 3.0, 0.0)])
    sim = Simulation(world, record=False)
    clock = ManualClock()
    stop = asyncio.Event()
    runner = asyncio.create_task(sim.run(clock, stop))
    await asyncio.wait_for(clock.wait_sleepers(1), 5.0)
    await clock.advance(2.0)
    assert sim.t_s == 2.0
    assert sim.steps == 100
    stop.set()
    await clock.advance(0.05)
    await asyncio.wait_for(runner, 5.0)
    t_stopped = sim.t_s
    await clock.advance(1.0)
    assert sim.t_s == t_stopped


# --- determinism -------------------------------------------------------------------------------


def test_same_seed_same_run_different_seed_different_noise() -> None:
    world = load_world("corridor", n_robots=4)
    a = run_standalone(world, seed=1, duration_s=12.0, mode="tdma", window_s=3.0)
    b = run_standalone(world, seed=1, duration_s=12.0, mode="tdma", window_s=3.0)
    c = run_standalone(world, seed=2, duration_s=12.0, mode="tdma", window_s=3.0)
    for rid in a.robot_ids:
        ra, rb, rc = a.robots[rid], b.robots[rid], c.robots[rid]
        assert np.array_equal(ra.scan_ranges_m, rb.scan_ranges_m)
        assert np.array_equal(ra.odom_pose, rb.odom_pose)
        assert np.array_equal(ra.true_pose, rb.true_pose)
        assert not np.array_equal(ra.scan_ranges_m, rc.scan_ranges_m)


def test_readings_do_not_depend_on_the_order_devices_are_called() -> None:
    world = room([(2.0, 3.0, 0.0), (4.0, 3.0, 0.0), (3.0, 1.0, 0.0)])
    one, two = Simulation(world, seed=9), Simulation(world, seed=9)
    a0 = [one.uwb_sample(0, 1) for _ in range(5)]
    a2 = [one.uwb_sample(2, 1) for _ in range(5)]
    b2 = [two.uwb_sample(2, 1) for _ in range(5)]
    b0 = [two.uwb_sample(0, 1) for _ in range(5)]
    assert a0 == b0
    assert a2 == b2


# --- the standalone simulator --------------------------------------------------------------------


def test_tdma_only_the_window_owner_moves_and_not_in_the_buffer() -> None:
    world = load_world("corridor", n_robots=4)
    log = run_standalone(world, seed=0, duration_s=20.0, mode="tdma", window_s=2.5, buffer_s=0.3)
    sched = TdmaSchedule(log.robot_ids, window_s=2.5, buffer_s=0.3)
    moved_any = 0
    for rid in log.robot_ids:
        rl = log.robots[rid]
        step_m = np.hypot(*np.diff(rl.true_pose[:, :2], axis=0).T)
        turned = np.abs(np.diff(np.unwrap(rl.true_pose[:, 2])))
        for k in np.flatnonzero((step_m > 0) | (turned > 0)):
            t0, t1 = rl.odom_t_s[k], rl.odom_t_s[k + 1]
            # Commands change at physics steps inside (t0, t1]: some instant there is in window.
            ts = np.linspace(t0 - 0.02, t1, 8)
            assert any(sched.is_moving(rid, float(t)) for t in ts), (rid, t0)
        moved_any += int(step_m.sum() > 0.2)
    assert moved_any == 4


def test_concurrent_drive_goes_down_the_corridor_without_collisions() -> None:
    world = load_world("corridor", n_robots=4)
    log = run_standalone(world, seed=0, duration_s=40.0, mode="concurrent")
    for rid in log.robot_ids:
        rl = log.robots[rid]
        assert rl.collisions == 0
        assert rl.true_pose[-1, 0] - rl.true_pose[0, 0] > 5.0
        assert np.all(world.is_free_many(rl.true_pose[:, 0], rl.true_pose[:, 1], 0.105))


def test_sensor_log_round_trip_and_errors(tmp_path: pytest.TempPathFactory) -> None:
    world = room([(2.0, 3.0, 0.0), (4.0, 3.0, 1.0)])
    sim = Simulation(world, seed=4)
    sim.set_command(0, 0.1, 0.2)
    for _ in range(60):
        sim.step()
    sim.uwb_sample(0, 1)
    log = sim.log
    out = log.save(tmp_path / "log")  # type: ignore[operator]
    back = read_sensor_log(out)
    assert back.robot_ids == [0, 1]
    assert np.array_equal(back.beam_angles_rad, log.beam_angles_rad)
    for rid in (0, 1):
        for name in ("odom_t_s", "odom_pose", "true_pose", "scan_t_s", "scan_ranges_m"):
            assert np.array_equal(getattr(back.robots[rid], name), getattr(log.robots[rid], name))
    assert back.robots[0].n_scans == 6  # 1.2 s at 5 Hz
    assert back.robots[0].range_peer.tolist() == [1]
    assert back.meta["params"]["lidar_rate_hz"] == 5.0
    meta = json.loads((out / "meta.json").read_text())
    meta["version"] = 99
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="version 99"):
        read_sensor_log(out)
    with pytest.raises(ConfigError, match=r"meta\.json"):
        read_sensor_log(tmp_path / "missing")  # type: ignore[operator]


@pytest.mark.parametrize("name", ["corridor", "ymaze", "lavatube"])
def test_every_builtin_world_scans_from_its_start_poses(name: str) -> None:
    # Start poses sit on cell boundaries and face along the axes: the raycaster's edge cases.
    sim = Simulation(load_world(name), record=False)
    for _ in range(10):
        sim.step()
    for rid in sim.robot_ids:
        scan = sim.latest_scan(rid)
        assert scan is not None
        assert np.isfinite(scan.ranges_m).sum() > 20  # the start areas have walls in reach
        assert not np.isnan(scan.ranges_m).any()
