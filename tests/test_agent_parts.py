"""The agent's pure parts: team initialisation, the neighbour table and the pose history."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teamd.agent import NeighbourTable, PoseHistory
from teamd.errors import GeometryError
from teamd.teaminit import RangeMatrix, heading_and_handedness
from teamd.wire import PoseMsg

coords = st.floats(-20.0, 20.0, allow_nan=False)


def _pose(robot: int, x: float, y: float, t: float = 1.0, **kw: object) -> PoseMsg:
    cov = [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]
    return PoseMsg(
        robot=robot, t=t, seq=1, x=x, y=y, theta=0.0, cov=cov, source="fix", n_anchors=3, **kw
    )


def _dist(p: np.ndarray, q: np.ndarray) -> float:
    return float(np.hypot(*(p - q)))


@given(st.lists(st.tuples(coords, coords), min_size=4, max_size=7, unique=True))
def test_range_matrix_frame_is_congruent_to_truth(pts: list[tuple[float, float]]) -> None:
    P = np.array(pts)
    # well-posed only when robots 0, 1, 2 are spread out and every robot is distinct
    d = np.linalg.norm(P[:, None] - P[None], axis=2) + np.eye(len(P)) * 1e3
    if d.min() < 0.5:
        return
    a, b, c = P[0], P[1], P[2]
    if abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) < 1.0:
        return
    ids = [10 + 3 * i for i in range(len(P))]
    m = RangeMatrix(ids)
    for i, ri in enumerate(ids):
        for j, rj in enumerate(ids):
            if i != j:
                assert m.add(ri, rj, _dist(P[i], P[j]))
    assert m.complete()
    frame = m.frame()
    F = np.array([frame[r] for r in ids])
    # exact ranges: the frame reproduces every pairwise distance
    for i in range(len(P)):
        for j in range(len(P)):
            assert abs(_dist(F[i], F[j]) - _dist(P[i], P[j])) < 1e-4
    # paper §III-A: robot 0 at the origin, robot 1 on +y, robot 2 at x > 0
    assert np.allclose(F[0], 0.0, atol=1e-9)
    assert abs(F[1][0]) < 1e-9
    assert F[1][1] > 0
    assert F[2][0] > 0


def test_range_matrix_ignores_bad_entries() -> None:
    m = RangeMatrix([0, 1, 2])
    assert not m.add(0, 7, 1.0)  # unknown robot
    assert not m.add(0, 0, 1.0)
    assert not m.add(0, 1, float("nan"))
    assert not m.add(0, 1, -2.0)
    assert m.add(0, 1, 2.0)
    assert m.measured_pairs() == 1
    assert not m.complete()
    with pytest.raises(GeometryError):
        RangeMatrix([1, 1])


def test_range_matrix_averages_both_directions() -> None:
    m = RangeMatrix([0, 1, 2])
    m.add(0, 1, 2.0)
    m.add(1, 0, 2.2)
    m.add(0, 2, 1.0)
    m.add(1, 2, 1.5)
    assert m.complete()
    assert m.frame()[1] == pytest.approx((0.0, 2.1), abs=0.05)


@given(
    st.floats(-math.pi, math.pi),
    st.floats(0.5, 2.5),
    st.tuples(coords, coords),
    st.booleans(),
)
def test_l_move_gives_heading_and_handedness(
    heading: float, turn: float, start: tuple[float, float], mirror: bool
) -> None:
    p0 = np.array(start)
    p1 = p0 + 0.3 * np.array([math.cos(heading), math.sin(heading)])
    h2 = heading + turn
    p2 = p1 + 0.3 * np.array([math.cos(h2), math.sin(h2)])
    pts = [p0, p1, p2]
    if mirror:  # the frame seen is the reflection of the odometry's
        pts = [np.array([-p[0], p[1]]) for p in pts]
    got, mirrored = heading_and_handedness(pts[0], pts[1], pts[2], turn)
    assert mirrored == mirror
    # in the frame after reflection (if any), the final heading is the true one
    err = math.atan2(math.sin(got - h2), math.cos(got - h2))
    assert abs(err) < 1e-6


def test_l_move_rejects_no_turn() -> None:
    with pytest.raises(GeometryError, match="left turn"):
        heading_and_handedness((0, 0), (1, 0), (2, 0), 0.0)


def test_neighbour_table_selects_anchors() -> None:
    t = NeighbourTable()
    t.update(_pose(1, 1.0, 0.0), received_s=10.0)
    t.update(_pose(2, 0.0, 1.0, moving=True), received_s=10.0)
    t.update(_pose(3, 2.0, 2.0), received_s=5.0)  # stale
    t.update(_pose(4, 3.0, 0.0), received_s=10.0)  # not alive
    far = _pose(5, 1.0, 1.0).model_copy(update={"cov": [100.0, 0, 0, 0, 100.0, 0, 0, 0, 1.0]})
    t.update(far, received_s=10.0)  # not placed
    alive = {0, 1, 2, 3, 5}
    assert [n.robot_id for n in t.anchors(10.5, alive, 0, 2.0)] == [1]
    got = t.anchors(10.5, alive, 0, 2.0, include_moving=True)
    assert [n.robot_id for n in got] == [1, 2]


def test_neighbour_table_keeps_newest_and_mirrors() -> None:
    t = NeighbourTable()
    t.update(_pose(1, 1.0, 0.5, t=2.0), received_s=1.0)
    t.update(_pose(1, 9.0, 9.0, t=1.0), received_s=1.1)  # older, arrived late
    n = t.get(1)
    assert n is not None
    assert n.xy == (1.0, 0.5)
    m = t.anchors(1.2, {1}, 0, 2.0, mirrored=True)[0]
    assert m.xy == (-1.0, 0.5)
    assert m.mirrored


def test_pose_history_interpolates_within_tolerance() -> None:
    h = PoseHistory()
    h.append(0.0, (0.0, 0.0, 0.0))
    h.append(0.1, (1.0, 2.0, 0.2))
    got = h.at(0.05, 0.1)
    assert got is not None
    assert got == pytest.approx((0.5, 1.0, 0.1))
    assert h.at(0.35, 0.1) is None  # beyond the 100 ms synchronisation timeout
    assert h.at(0.18, 0.1) == pytest.approx((1.0, 2.0, 0.2))
    h.append(0.05, (9.0, 9.0, 9.0))  # out of order: ignored
    assert h.at(0.1, 0.0) == pytest.approx((1.0, 2.0, 0.2))


def test_pose_history_replaces_a_pose_at_the_same_instant() -> None:
    h = PoseHistory()
    h.append(1.0, (0.0, 0.0, 0.0))
    h.append(2.0, (1.0, 0.0, 0.0))  # the prediction
    h.append(2.0, (1.2, 0.0, 0.0))  # the fix that corrects it, same instant
    h.append(1.5, (9.0, 9.0, 0.0))  # older: ignored
    assert h.at(2.0, 0.0) == (1.2, 0.0, 0.0)
    assert h.at(1.5, 0.6) == pytest.approx((0.6, 0.0, 0.0))
    assert len(h) == 2


def test_pose_history_wraps_heading() -> None:
    h = PoseHistory()
    h.append(0.0, (0.0, 0.0, math.pi - 0.1))
    h.append(1.0, (0.0, 0.0, -math.pi + 0.1))
    got = h.at(0.5, 1.0)
    assert got is not None
    assert abs(math.atan2(math.sin(got[2]), math.cos(got[2]))) == pytest.approx(math.pi, abs=1e-9)


def test_agent_resumes_its_map_and_versions_after_a_restart(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from typing import Any, cast

    from teamd.agent import Agent, AgentDevices
    from teamd.config import AgentConfig
    from teamd.grid import GridConfig, OccupancyGrid
    from teamd.tdma_clock import ManualClock
    from teamd.tilestore import TileStore

    g = OccupancyGrid(GridConfig())
    angles = np.deg2rad(np.arange(360.0))
    for _ in range(3):  # versions > 1
        g.integrate_scan((0.0, 0.0, 0.0), np.full(360, 2.0), angles, max_range=3.5)
    TileStore(tmp_path / "map").append(
        [(5, k, g.version(k), g.encode_tile(k)) for k in sorted(g.tiles)]
        + [(6, (0, 0), 99, g.encode_tile(next(iter(g.tiles))))]  # another robot's: ignored
    )
    cfg = AgentConfig(robot_id=5, initial_pose=(0.0, 0.0, 0.0), state_dir=tmp_path)
    from teamd.sim.simulation import Simulation
    from teamd.sim.world import load_world

    sim = Simulation(load_world("corridor"), n_robots=1)
    none = cast(Any, None)  # the constructor only stores the session
    agent = Agent(cfg, AgentDevices(sim.radio(0), sim.lidar(0), sim.base(0)), none, ManualClock())
    assert sorted(agent.grid.tiles) == sorted(g.tiles)
    for k in g.tiles:
        assert agent.grid.version(k) == g.version(k) >= 3
        assert np.array_equal(agent.grid.tiles[k], g.tiles[k])
    assert agent.grid.pop_dirty() == set()  # restored tiles are not re-sent as changes
    k0 = next(iter(g.tiles))
    agent.grid.integrate_scan((0.5, 0.0, 0.0), np.full(360, 1.0), angles, max_range=3.5)
    assert agent.grid.version(k0) > g.version(k0)


def _team_agent(robot: int = 1, **cfg_kw: object):  # type: ignore[no-untyped-def]
    from typing import Any, cast

    from teamd.agent import Agent, AgentDevices
    from teamd.config import AgentConfig
    from teamd.sim.simulation import Simulation
    from teamd.sim.world import load_world
    from teamd.tdma_clock import ManualClock

    cfg = AgentConfig(robot_id=robot, initial_pose=(1.0, 0.6, 0.0), estimator="team",
                      team_members=(0, 1, 2, 3), **cfg_kw)  # type: ignore[arg-type]  # fmt: skip
    sim = Simulation(load_world("corridor"), n_robots=2)
    none = cast(Any, None)  # the constructor only stores the session
    return Agent(cfg, AgentDevices(sim.radio(1), sim.lidar(1), sim.base(1)), none, ManualClock())


def _state_msg(t: float, ids: tuple[int, ...] = (0, 1, 2, 3), robot: int = 0, **kw: object):  # type: ignore[no-untyped-def]
    from teamd.teamfilter import TeamFilter
    from teamd.wire import TeamStateMsg

    f = TeamFilter({r: (float(r), 0.5, 0.1) for r in ids},
                   {r: np.diag([1e-4, 4e-4, 1e-5]) for r in ids})  # fmt: skip
    ids_, mean, cov = f.state()
    fields = {"robot": robot, "t": t, "ids": ids_, "mean": tuple(mean),
              "cov": cov.astype("<f8").tobytes(), **kw}  # fmt: skip
    return TeamStateMsg(**fields)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kw", "sigmas"),
    [
        ({}, (0.05, 0.05, 0.05)),  # the defaults: a robot set down by hand
        ({"initial_sigma_m": 0.01, "initial_heading_sigma_rad": 0.005}, (0.01, 0.01, 0.005)),
        # heading unknown: found by the L-move, so the start says nothing about it
        ({"initial_sigma_m": 0.02, "initial_heading_known": False}, (0.02, 0.02, math.pi)),
    ],
)
def test_the_start_pose_counts_with_the_configured_sigmas(
    kw: dict[str, object], sigmas: tuple[float, float, float]
) -> None:
    agent = _team_agent(**kw)
    assert np.allclose(agent.pose.covariance, np.diag(np.square(sigmas)), rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    ("kw", "want"),
    [
        ({}, (0.01, 0.003, 1e-5)),  # a real Burger's priors
        (
            {"odom_scale_sigma": 0.0, "gyro_bias_sigma_radps": 0.0, "gyro_bias_walk_radps": 0.0},
            (0.0, 0.0, 0.0),
        ),
        ({"odom_scale_sigma": 0.002, "odom_heading": "wheels"}, (0.002, 0.003, 1e-5)),
    ],
)
def test_the_systematic_odometry_priors_reach_every_filter(
    kw: dict[str, object], want: tuple[float, float, float]
) -> None:
    agent = _team_agent(**kw)
    n = agent.localizer.odom_noise
    assert (n.scale_sigma, n.gyro_bias_sigma_radps, n.bias_walk_radps) == want
    assert n.heading == kw.get("odom_heading", "imu")
    # the joint filter a robot starts from the team state takes the same model
    assert agent.adopt_team_state(_state_msg(10.0))
    assert agent.team is not None
    assert agent.team.noise == n


def test_agent_adopts_the_newest_team_state_and_counts_bad_ones() -> None:
    agent = _team_agent()
    assert agent.adopt_team_state(_state_msg(10.0))
    # its own pose follows its block of the joint state
    assert (agent.pose.x_m, agent.pose.y_m, agent.pose.theta_rad) == pytest.approx((1, 0.5, 0.1))
    assert agent.pose.covariance[1, 1] == pytest.approx(4e-4)
    assert not agent.adopt_team_state(_state_msg(9.0))  # older: ignored, not counted
    nan_cov = np.eye(20)
    nan_cov[3, 3] = math.nan
    bad = _state_msg(11.0, cov=nan_cov.astype("<f8").tobytes())
    assert not agent.adopt_team_state(bad)
    asym = np.eye(20)
    asym[0, 1] = 0.5
    assert not agent.adopt_team_state(_state_msg(12.0, cov=asym.astype("<f8").tobytes()))
    assert not agent.adopt_team_state(_state_msg(13.0, ids=(0, 1, 2, 9)))  # robot 9: not ours
    c = agent.counters
    assert (c.team_states_adopted, c.team_states_bad) == (1, 3)
    assert agent.adopt_team_state(_state_msg(14.0))  # a good one still gets through
    assert agent.team is not None
    agent.team.update_ranges(1, [0, 2], [1.2, 1.2], [0.03, 0.03])
    assert agent.adopt_team_state(_state_msg(15.0))
    assert agent.team.counters["rounds"] == 1  # the filter's counters survive adoption


async def test_a_mover_waits_for_its_predecessors_state_and_grows_it_keeping_correlations() -> None:
    import asyncio

    from teamd.tdma_clock import Slot

    agent = _team_agent()
    clock = agent.clock
    agent.alive = {0, 1, 2, 3}
    assert agent.adopt_team_state(_state_msg(10.0, ids=(0, 1, 2)))
    held = agent.team
    assert held is not None
    held.P[0, 5] = held.P[5, 0] = 3e-5  # a correlation between robots 0 and 1 to keep
    assert agent.adopt_team_state(_state_msg(12.0, ids=(0, 1, 2)))  # newer, same robots
    agent.team.P[0, 5] = agent.team.P[5, 0] = 3e-5  # type: ignore[union-attr]
    agent.neighbours.update(_pose(3, 7.0, 0.5), 12.0)
    slot = Slot(owner=1, start_s=20.0, end_s=25.0, buffer_start_s=24.7, k=4)
    await clock.set(20.0)
    begin = asyncio.create_task(agent._team_begin(slot))
    await asyncio.wait_for(clock.wait_sleepers(1), 5.0)  # waiting for the hand-over
    assert not begin.done()
    # the predecessor's state of its window (after 15 s) arrives: the window begins
    assert agent.adopt_team_state(_state_msg(19.6, ids=(0, 1, 2)))
    agent.team.P[0, 5] = agent.team.P[5, 0] = 3e-5  # type: ignore[union-attr]
    await asyncio.wait_for(begin, 5.0)
    f = agent.team
    assert f is not None
    assert f.ids == (0, 1, 2, 3)
    assert f.pose(3).x_m == pytest.approx(7.0)
    assert f.P[0, 5] == 3e-5
    assert agent.counters.team_handover_late == 0
    assert agent.counters.team_rebuilds == 1
    agent._team_me = None
    # a predecessor that never publishes costs team_handover_wait_s (0.5 s), then it goes on
    slot2 = Slot(owner=1, start_s=40.0, end_s=45.0, buffer_start_s=44.7, k=8)
    await clock.set(40.0)
    begin = asyncio.create_task(agent._team_begin(slot2))
    await asyncio.wait_for(clock.wait_sleepers(1), 5.0)
    await clock.advance(0.6)
    await asyncio.wait_for(begin, 5.0)
    assert agent.counters.team_handover_late == 1
    assert agent.team is f


def test_a_state_that_missed_this_robots_window_does_not_move_it_back() -> None:
    agent = _team_agent()
    assert agent.adopt_team_state(_state_msg(10.0))  # robot 1 at (1, 0.5)
    # its own window took it to (2.1, 0.5); a sender that missed that window still says (1, 0.5)
    agent.localizer.reset((2.1, 0.5, 0.1), np.diag([1e-4, 1e-4, 1e-5]), 20.0, "fix")
    assert agent.adopt_team_state(_state_msg(21.0))
    assert agent.pose.x_m == pytest.approx(2.1)
    assert agent.team is not None
    assert agent.team.pose(1).x_m == pytest.approx(2.1)
    assert agent.counters.team_refreshed == 1
    # a state that agrees with it (within the covariance) is taken as it is
    agent.localizer.reset((1.0, 0.5, 0.1), np.diag([1e-4, 4e-4, 1e-5]), 22.0, "fix")
    assert agent.adopt_team_state(_state_msg(23.0))
    assert agent.counters.team_refreshed == 1


def _mover_in_its_window():  # type: ignore[no-untyped-def]
    """Robot 1 of a simulated corridor, holding an adopted joint state, in its own window,
    both filters latched at its odometry now."""
    from teamd.teamfilter import TeamMember

    agent = _team_agent()
    sim = agent.devices.base._sim
    assert agent.adopt_team_state(_state_msg(10.0))
    assert agent.team is not None
    agent._team_me = TeamMember(agent.team, 1)
    o0 = sim.odometry(1)
    agent._apply_odometry(o0)
    return agent, sim, o0


async def test_the_hand_over_holds_the_mover_where_it_came_to_rest() -> None:
    """The joint state is handed over with the odometry read once the base reports rest, not
    the odometry task's last prediction before the stop (which left every mover behind
    itself along its drive, and the team drifting with it)."""
    import asyncio

    agent, sim, o0 = _mover_in_its_window()
    clock = agent.clock
    assert agent.team is not None
    x0 = agent.team.pose(1).x_m
    sim.set_command(1, 0.2, 0.0)
    for _ in range(50):  # 1 s of driving; the odometry task predicted none of it
        sim.step()
    sim.set_command(1, 0.0, 0.0)  # the drive stops: the base still reports its last twist
    assert sim.odometry(1).v_mps > 0.1
    settle = asyncio.create_task(agent._team_settle(clock.now() + 0.6))
    await asyncio.wait_for(clock.wait_sleepers(1), 5.0)
    assert not settle.done()  # it waits for the base to report rest
    await _run_sim(settle, sim, clock)
    o1 = sim.odometry(1)
    assert abs(o1.v_mps) < 1e-3
    moved = math.hypot(o1.x_m - o0.x_m, o1.y_m - o0.y_m)
    assert moved == pytest.approx(0.2, abs=0.01)
    # the team pose moved by the odometry's full displacement (heading 0.1 rad in the team)
    assert agent.team.pose(1).x_m - x0 == pytest.approx(moved * math.cos(0.1), abs=2e-3)
    assert agent.counters.team_settle_late == 0
    # the robot's own filter took the same readings: taking the joint pose and then the next
    # reading at rest must not count the last motion twice
    agent._take_team_pose()
    x_rest = agent.pose.x_m
    assert x_rest == pytest.approx(agent.team.pose(1).x_m)
    sim.step()
    agent._apply_odometry(sim.odometry(1))
    assert agent.pose.x_m == pytest.approx(x_rest, abs=1e-6)
    # a base that never reports rest costs half the time left, counted
    sim.set_command(1, 0.2, 0.0)
    sim.step()
    t0 = clock.now()
    settle = asyncio.create_task(agent._team_settle(t0 + 0.2))
    await _run_sim(settle, sim, clock)
    assert agent.counters.team_settle_late == 1
    assert clock.now() - t0 == pytest.approx(0.1, abs=0.026)


async def _run_sim(task, sim, clock) -> None:  # type: ignore[no-untyped-def]
    import asyncio

    for _ in range(40):
        if task.done():
            break
        try:
            await asyncio.wait_for(clock.wait_sleepers(1), 0.5)
        except TimeoutError:
            continue
        sim.step()
        await clock.advance(0.025)
    await asyncio.wait_for(task, 5.0)


async def test_a_round_is_fused_at_the_odometry_instant_it_predicted_to() -> None:
    """_predict_now reads the base and predicts both filters to that reading: the round's
    ranges are brought to that instant, and the state they are fused into is there too."""
    agent, sim, o0 = _mover_in_its_window()
    assert agent.team is not None
    x_team, x_own = agent.team.pose(1).x_m, agent.pose.x_m
    sim.set_command(1, 0.2, 0.0)
    for _ in range(10):
        sim.step()
    stamp = await agent._predict_now()
    assert stamp == pytest.approx(sim.t_s)
    moved = sim.odometry(1).x_m - o0.x_m
    assert moved == pytest.approx(0.04, abs=0.005)
    assert agent.team.pose(1).x_m - x_team == pytest.approx(moved * math.cos(0.1), abs=1e-3)
    assert agent.pose.x_m - x_own == pytest.approx(moved, abs=1e-3)
    assert agent._odo_history.at(stamp, 0.0) is not None


def test_a_pose_report_carries_the_instant_of_its_estimate() -> None:
    # a moving anchor is placed at its report's stamp: stamped at the send time instead, its
    # position would be up to an odometry period old there (0.05 s x 0.22 m/s = 11 mm behind)
    agent = _team_agent()
    agent.localizer.predict((0.0, 0.0, 0.0), 3.00)
    agent.localizer.predict((0.011, 0.0, 0.0), 3.05)
    assert agent.clock.now() != pytest.approx(3.05)
    msg = agent.pose_msg()
    assert msg.t == pytest.approx(3.05)
    assert msg.x == pytest.approx(agent.pose.x_m)
    # a reset stamped ahead of the base's cached odometry must not send the reports back in
    # time (receivers keep the newest and would drop them)
    agent.localizer.reset((0.02, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-5]), 3.20, "fix")
    assert agent.pose_msg().t == pytest.approx(3.20)
    agent.localizer.reset((0.02, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-5]), 3.10, "fix")
    assert agent.pose_msg().t == pytest.approx(3.20)
