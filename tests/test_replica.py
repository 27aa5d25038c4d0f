"""The concurrent-mode team filter replica (teamd.replica): pure numerics on made-up motion."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teamd.errors import ConfigError, GeometryError
from teamd.localize import OdomNoise
from teamd.replica import ReplicaRound, TeamReplica

# four robots driving constant twists (v m/s, w rad/s) from their starts, as in concurrent mode
STARTS = {0: (1.0, -0.5, 0.0), 1: (1.0, 0.5, 0.0), 2: (0.0, -0.5, 0.0), 3: (0.0, 0.5, 0.3)}
TWISTS = {0: (0.2, 0.0), 1: (0.2, 0.05), 2: (0.15, -0.04), 3: (0.18, 0.0)}
ODOM_HZ = 20.0
COV0 = np.diag([1e-6, 1e-6, 1e-8])


def arc(v: float, w: float, t: float) -> tuple[float, float, float]:
    """Pose after driving twist (v, w) for t from the origin."""
    if abs(w) < 1e-12:
        return (v * t, 0.0, 0.0)
    th = w * t
    return (v / w * math.sin(th), v / w * (1.0 - math.cos(th)), th)


def true_pose(rid: int, t: float) -> tuple[float, float, float]:
    x0, y0, th0 = STARTS[rid]
    dx, dy, dth = arc(*TWISTS[rid], t)
    c, s = math.cos(th0), math.sin(th0)
    return (x0 + c * dx - s * dy, y0 + s * dx + c * dy, th0 + dth)


def odometry(rid: int, t: float) -> tuple[float, float, float]:
    return arc(*TWISTS[rid], t)  # exact, in the robot's own odometry frame


def true_range(a: int, b: int, t: float) -> float:
    pa, pb = true_pose(a, t), true_pose(b, t)
    return math.hypot(pa[0] - pb[0], pa[1] - pb[1])


def make_rounds(t_end: float, period_s: float = 0.5, in_step: bool = False) -> list[ReplicaRound]:
    """Each robot in turn ranges to the other three (``in_step``: all four at each instant);
    each range's samples are centred 0.3 s before the round's instant, so the replica must
    move both ends by their odometry."""
    out = []
    t, k = 0.6, 0
    while t < t_end:
        for rid in STARTS if in_step else (k % 4,):
            peers = tuple(p for p in STARTS if p != rid)
            mids = tuple(t - 0.3 for _ in peers)
            rng = tuple(true_range(rid, p, m) for p, m in zip(peers, mids, strict=True))
            out.append(ReplicaRound(rid, t, peers, rng, (0.03,) * 3, mids))
        t += period_s
        k += 1
    return out


def new_replica(**kw: float) -> TeamReplica:
    rep = TeamReplica(OdomNoise(), min_range_m=0.0, **kw)  # type: ignore[arg-type]
    for rid, pose in STARTS.items():
        assert rep.add_robot(rid, pose, COV0, 0.0)
    return rep


def odometry_stream(t_end: float) -> list[tuple[float, int, tuple[float, float, float]]]:
    n = int(t_end * ODOM_HZ) + 1
    return [(k / ODOM_HZ, rid, odometry(rid, k / ODOM_HZ)) for k in range(n) for rid in STARTS]


@pytest.mark.parametrize("in_step", [False, True])
def test_with_exact_data_every_robot_is_where_it_truly_is(in_step: bool) -> None:
    """Everyone drives (curves included) while ranging: with exact odometry and ranges taken
    0.3 s before their round, the replica holds every robot at its true pose. Robots that
    range in step give rounds of one instant: each is fused (a tie once counted as late, and
    robots that started together lost half their rounds so)."""
    rep = new_replica()
    t_end = 60.0  # longer than the odometry history the replica keeps: fed as it comes
    rounds = make_rounds(t_end - 1.0, in_step=in_step)
    todo = list(rounds)
    for t, rid, q in odometry_stream(t_end):
        rep.add_odometry(rid, t, q)
        while todo and todo[0].t_s <= t:
            assert rep.add_round(todo.pop(0))
        rep.advance(t)
    rep.advance(t_end)
    assert rep.counters["rounds"] == len(rounds)
    assert rep.counters["late_rounds"] == rep.counters["ranges_gated"] == 0
    for rid in STARTS:
        p = rep.pose(rid)
        tx, ty, tth = true_pose(rid, rep.t_s)
        assert math.hypot(p.x_m - tx, p.y_m - ty) < 1e-6, rid
        assert abs(math.remainder(p.theta_rad - tth, math.tau)) < 1e-6, rid
        # and moved on to a later odometry reading
        q = odometry(rid, t_end)
        now = rep.pose_now(rid, q, t_end)
        tx, ty, _ = true_pose(rid, t_end)
        assert math.hypot(now.x_m - tx, now.y_m - ty) < 1e-6, rid


def test_a_round_waits_for_everyones_odometry_then_a_silent_robot_stops_holding_it() -> None:
    rep = new_replica(max_wait_s=1.0)
    for t, rid, q in odometry_stream(5.0):
        if rid != 3 or t <= 2.0:  # robot 3's odometry stops at 2 s
            rep.add_odometry(rid, t, q)
    rnd = ReplicaRound(0, 2.5, (1, 2, 3), (1.0, 1.0, 1.4), (0.03,) * 3, (2.2,) * 3)
    assert rep.add_round(rnd)
    # robot 3 was heard 0.6 s ago: the round waits for it
    assert rep.advance(2.6) == 0
    # 1.1 s since robot 3's last reading: it is silent, and the round goes on without waiting
    assert rep.advance(3.1) == 1
    assert rep.t_s == 2.5


def test_bad_input_is_counted_and_dropped() -> None:
    rep = new_replica()
    for t, rid, q in odometry_stream(3.0):
        rep.add_odometry(rid, t, q)
    c = rep.counters
    # odometry: NaN, not newer than the last, and one robot too many
    assert not rep.add_odometry(0, 3.5, (math.nan, 0.0, 0.0))
    assert not rep.add_odometry(0, 1.0, (0.0, 0.0, 0.0))
    assert c["stale_odometry"] == 2
    small = TeamReplica(OdomNoise(), max_robots=1)
    assert small.add_odometry(7, 0.0, (0.0, 0.0, 0.0))
    assert not small.add_odometry(8, 0.0, (0.0, 0.0, 0.0))
    assert small.counters["unknown_robot"] == 1
    # rounds: NaN range, lengths that disagree, an unknown sender
    nan = ReplicaRound(0, 1.0, (1,), (math.nan,), (0.03,), (0.9,))
    short = ReplicaRound(0, 1.0, (1, 2), (1.0,), (0.03,), (0.9,))
    assert not rep.add_round(nan)
    assert not rep.add_round(short)
    assert c["bad_rounds"] == 2
    assert not rep.add_round(ReplicaRound(9, 1.0, (1,), (1.0,), (0.03,), (0.9,)))
    assert c["unknown_robot"] == 1
    # a range to a robot the replica does not hold is dropped at fusion, the rest is used
    assert rep.add_round(ReplicaRound(0, 1.0, (1, 9), (1.0, 2.0), (0.03, 0.03), (0.9, 0.9)))
    assert rep.advance(3.0) == 1
    assert c["unknown_robot"] == 2
    assert c["ranges_used"] == 1
    # a round older than the state arrived too late
    assert not rep.add_round(ReplicaRound(1, 0.5, (0,), (1.0,), (0.03,), (0.4,)))
    assert c["late_rounds"] == 1
    # a robot joining with a NaN pose or a wrong covariance shape
    assert not rep.add_robot(5, (math.nan, 0.0, 0.0), COV0, 1.0)
    assert not rep.add_robot(5, (0.0, 0.0, 0.0), np.eye(2), 1.0)
    assert c["bad_robots"] == 2
    assert not rep.add_robot(0, (0.0, 0.0, 0.0), COV0, 1.0)  # already in


def test_short_ranges_and_overflow_are_counted() -> None:
    rep = TeamReplica(OdomNoise(), min_range_m=0.6, max_pending=2)
    for rid, pose in STARTS.items():
        rep.add_robot(rid, pose, COV0, 0.0)
    for t, rid, q in odometry_stream(3.0):
        rep.add_odometry(rid, t, q)
    for k in range(3):  # the third pushes out the first (the oldest)
        r02 = true_range(0, 2, 0.9 + k)
        rep.add_round(ReplicaRound(0, 1.0 + k, (1, 2), (0.4, r02), (0.03,) * 2, (0.9 + k,) * 2))
    assert rep.counters["overflow_rounds"] == 1
    assert rep.advance(10.0) == 2
    assert rep.counters["short_ranges"] == 2  # one 0.4 m range per fused round
    assert rep.counters["ranges_used"] == 2


def test_settings_and_an_empty_replica_are_refused_with_their_names() -> None:
    with pytest.raises(ConfigError, match="max_wait_s"):
        TeamReplica(OdomNoise(), max_wait_s=0.0)
    with pytest.raises(ConfigError, match="min_range_m"):
        TeamReplica(OdomNoise(), min_range_m=-1.0)
    with pytest.raises(GeometryError, match="no robot"):
        TeamReplica(OdomNoise()).pose(0)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_replicas_agree_whatever_order_the_messages_arrive_in(seed: int) -> None:
    """Two robots' replicas get the same messages, each with its own delays: odometry 50-150
    ms late per robot, rounds up to 50 ms late, in whatever interleaving that makes. Fused in
    time order once complete, they hold the same state to rounding."""
    rnd_gen = random.Random(seed)
    noise = np.random.default_rng(seed)
    t_end = 12.0
    rounds = [
        ReplicaRound(
            r.robot, r.t_s, r.peers,
            tuple(v + float(noise.normal(0.0, 0.03)) for v in r.ranges_m),
            r.sigmas_m, r.t_mid_s,
        )
        for r in make_rounds(t_end - 1.0)
    ]  # fmt: skip
    odo = odometry_stream(t_end)

    def deliver() -> TeamReplica:
        delay = {rid: rnd_gen.uniform(0.05, 0.15) for rid in STARTS}
        events: list[tuple[float, int, object]] = []
        for k, (t, rid, q) in enumerate(odo):
            events.append((t + delay[rid], k, ("odom", rid, t, q)))
        for k, r in enumerate(rounds):
            events.append((r.t_s + rnd_gen.uniform(0.0, 0.05), len(odo) + k, ("round", r)))
        events.sort()
        rep = new_replica()
        for now, _, ev in events:
            assert isinstance(ev, tuple)
            if ev[0] == "odom":
                rep.add_odometry(ev[1], ev[2], ev[3])
            else:
                assert rep.add_round(ev[1])
            rep.advance(now)
        rep.advance(t_end + 5.0)
        return rep

    a, b = deliver(), deliver()
    assert a.counters["late_rounds"] == b.counters["late_rounds"] == 0
    assert a.counters["rounds"] == b.counters["rounds"] == len(rounds)
    assert a.filter is not None
    assert b.filter is not None
    np.testing.assert_allclose(a.filter.x, b.filter.x, atol=1e-9)
    np.testing.assert_allclose(a.filter.P, b.filter.P, atol=1e-12)
