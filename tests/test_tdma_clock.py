"""TDMA schedule maths, its re-forming on membership change, the clocks and the timer."""

from __future__ import annotations

import asyncio
import itertools
import math
from collections.abc import Awaitable

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from teamd.errors import ConfigError, ScheduleError
from teamd.tdma_clock import (
    Clock,
    ManualClock,
    RealClock,
    ScaledClock,
    ScheduleLimits,
    Slot,
    TdmaSchedule,
    TdmaSettings,
    TdmaTimer,
)

EPS = 1e-6

member_lists = st.lists(st.integers(0, 200), min_size=1, max_size=8, unique=True)
windows = st.floats(0.6, 60.0)
origins = st.floats(-1e4, 1e4)


# -- the schedule ------------------------------------------------------------------------------


def test_rotation_over_sorted_member_ids() -> None:
    s = TdmaSchedule([9, 3, 7])
    assert s.members == (3, 7, 9)
    assert [s.owner_at(t) for t in (0.0, 4.99, 5.0, 10.0, 14.99, 15.0, -0.1)] == [
        3,
        3,
        7,
        9,
        9,
        3,
        9,
    ]
    assert s.slot_at(6.0) == Slot(owner=7, start_s=5.0, end_s=10.0, buffer_start_s=9.7, k=1)
    assert s.cycle_s == 15.0


def test_moving_stops_in_the_buffer_but_ranging_goes_on() -> None:
    s = TdmaSchedule([3, 7, 9])
    assert s.is_moving(3, 4.69)
    assert s.may_range(3, 4.69)
    assert not s.is_moving(3, 4.7)
    assert s.may_range(3, 4.7)
    assert not s.is_moving(3, 5.0)
    assert not s.may_range(3, 5.0)
    assert s.is_moving(7, 5.0)
    assert not s.may_range(9, 5.0)


def test_next_window_and_time_until() -> None:
    s = TdmaSchedule([3, 7, 9], t0_s=100.0)
    assert s.next_window(9, 101.0) == (110.0, 115.0)
    assert s.time_until_window(9, 101.0) == pytest.approx(9.0)
    assert s.next_window(3, 101.0) == (100.0, 105.0)  # inside: the current window
    assert s.time_until_window(3, 104.8) == 0.0
    assert s.next_window(3, 105.0) == (115.0, 120.0)


def test_non_member_never_moves_and_has_no_window() -> None:
    s = TdmaSchedule([3, 7, 9])
    assert not s.is_moving(4, 1.0)
    assert not s.may_range(4, 1.0)
    with pytest.raises(ScheduleError, match=r"robot 4 is not a member.*\[3, 7, 9\]"):
        s.next_window(4, 1.0)


@given(
    members=member_lists,
    window_s=windows,
    t0_s=origins,
    cycle=st.integers(-1000, 1000),
    data=st.data(),
)
def test_robot_i_owns_kn_plus_i(
    members: list[int], window_s: float, t0_s: float, cycle: int, data: st.DataObject
) -> None:
    """Spec: robot i of N owns [t0 + (kN + i)W, t0 + (kN + i + 1)W)."""
    s = TdmaSchedule(members, window_s=window_s, t0_s=t0_s)
    n = len(members)
    i = data.draw(st.integers(0, n - 1))
    start = t0_s + (cycle * n + i) * window_s
    slot = s.slot_at(start + 0.5 * window_s)
    assert slot.owner == sorted(members)[i]
    assert slot.start_s == pytest.approx(start, abs=1e-9 * max(1.0, abs(start)))
    assert slot.end_s - slot.start_s == pytest.approx(window_s)


@given(
    members=member_lists,
    window_s=windows,
    buffer_frac=st.floats(0.0, 0.9),
    t0_s=origins,
    a_s=st.floats(-1e5, 1e5),
    span_cycles=st.floats(0.1, 4.0),
)
def test_windows_never_overlap_and_cover_the_timeline(
    members: list[int],
    window_s: float,
    buffer_frac: float,
    t0_s: float,
    a_s: float,
    span_cycles: float,
) -> None:
    s = TdmaSchedule(members, window_s=window_s, buffer_s=buffer_frac * window_s, t0_s=t0_s)
    b_s = a_s + span_cycles * s.cycle_s
    # Walk each robot's own windows with next_window; together they must tile [a, b).
    windows_seen: list[tuple[float, float, int]] = []
    for robot in members:
        t = a_s
        while t < b_s:
            start, end = s.next_window(robot, t)
            assert end > start
            assert end > t
            windows_seen.append((start, end, robot))
            t = end
    windows_seen.sort()
    first = windows_seen[0]
    assert first[0] <= a_s < first[1]
    for (_, end, _r), (start, _, _r2) in itertools.pairwise(windows_seen):
        assert start == end  # contiguous: no gap, no overlap, shared boundary value
    assert max(e for _, e, _ in windows_seen) >= b_s
    # Exactly one robot may range at any instant, and it is the slot's owner.
    for start, end, robot in windows_seen:
        for t in (start, 0.5 * (start + end), math.nextafter(end, -math.inf)):
            if a_s <= t < b_s:
                assert [r for r in members if s.may_range(r, t)] == [robot]
                assert s.owner_at(t) == robot


@given(window_s=windows, t0_s=origins, t_s=st.floats(-1e9, 1e9))
def test_slot_at_is_consistent_with_its_boundaries(
    window_s: float, t0_s: float, t_s: float
) -> None:
    s = TdmaSchedule([1, 2], window_s=window_s, t0_s=t0_s)
    slot = s.slot_at(t_s)
    assert slot.start_s <= t_s < slot.end_s
    assert s.slot_at(slot.end_s).start_s == slot.end_s
    assert s.slot_at(slot.start_s).k == slot.k
    assert slot.start_s < slot.buffer_start_s <= slot.end_s


def test_concurrent_mode_everyone_moves_but_stops_in_pseudo_buffers() -> None:
    s = TdmaSchedule([1, 2, 3], mode="concurrent")
    assert s.owner_at(3.0) is None
    assert all(s.may_range(r, t) for r in (1, 2, 3) for t in (0.0, 4.8, 123.4))
    assert all(s.is_moving(r, 4.69) for r in (1, 2, 3))
    assert not any(s.is_moving(r, 4.7) for r in (1, 2, 3))
    assert s.next_window(2, 7.0) == (5.0, 10.0)
    assert s.time_until_window(2, 7.0) == 0.0
    assert s.cycle_s == 5.0
    assert not s.may_range(4, 1.0)


def test_limits_reject_window_too_short_naming_the_numbers() -> None:
    with pytest.raises(ScheduleError, match=r"0\.5 s is too short.*0\.5 s.*10 ranges at 20 Hz"):
        TdmaSchedule([1, 2], window_s=0.5)
    limits = ScheduleLimits(range_samples=40, ranging_rate_hz=20.0)
    with pytest.raises(ScheduleError, match=r"1\.5 s is too short.*2 s.*40 ranges"):
        TdmaSchedule([1, 2], window_s=1.5, limits=limits)
    TdmaSchedule([1, 2], window_s=2.5, limits=limits)


def test_limits_reject_window_too_long_naming_the_numbers() -> None:
    with pytest.raises(ScheduleError, match=r"90 s is too long.*90 s.*19\.8 m at 0\.22 m/s"):
        TdmaSchedule([1, 2], window_s=90.0)
    TdmaSchedule([1, 2], window_s=89.0)
    limits = ScheduleLimits(comm_range_m=10.0, max_speed_mps=0.5)
    assert limits.max_window_s == pytest.approx(20.0)
    with pytest.raises(ScheduleError, match=r"25 s is too long.*20 s.*10 m at 0\.5 m/s"):
        TdmaSchedule([1, 2], window_s=25.0, limits=limits)
    with pytest.raises(ScheduleError, match="admit no window"):
        TdmaSchedule([1], window_s=1.0, limits=ScheduleLimits(comm_range_m=0.1))


def test_paper_defaults() -> None:
    limits = ScheduleLimits()
    assert limits.min_window_s == pytest.approx(0.5)
    assert limits.max_window_s == pytest.approx(90.0)
    s = TdmaSchedule([0])
    assert (s.window_s, s.buffer_s, s.guard_s) == (5.0, 0.3, 0.5)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"members": []}, "at least one member"),
        ({"members": [1, 2, 2]}, r"duplicate robot ids \[2\]"),
        ({"members": [1, True]}, "must be integers"),
        ({"members": [1, 2.0]}, "must be integers"),
        ({"window_s": math.nan}, "finite"),
        ({"window_s": "five"}, "must be a number"),
        ({"buffer_s": 5.0}, "shorter than the window"),
        ({"buffer_s": -0.1}, "at least 0"),
        ({"t0_s": math.inf}, "finite"),
        ({"mode": "tdmaa"}, "'tdma' or 'concurrent'"),
        ({"guard_s": 2.5}, "under half the window"),
    ],
)
def test_bad_configuration_is_a_schedule_error(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {"members": [1, 2]} | kwargs
    with pytest.raises(ScheduleError, match=message):
        TdmaSchedule(**args)  # type: ignore[arg-type]


def test_bad_query_time_is_a_schedule_error() -> None:
    s = TdmaSchedule([1, 2])
    for bad in (math.nan, math.inf):
        with pytest.raises(ScheduleError, match="finite"):
            s.owner_at(bad)
        with pytest.raises(ScheduleError, match="finite"):
            s.may_range(1, bad)


def test_schedule_is_immutable_and_hashable() -> None:
    s = TdmaSchedule([1, 2])
    with pytest.raises(AttributeError, match="immutable"):
        s._members = (3,)
    assert s == TdmaSchedule([2, 1])
    assert hash(s) == hash(TdmaSchedule([2, 1]))
    assert s != TdmaSchedule([1, 2], window_s=6.0)


def test_settings_model() -> None:
    cfg = TdmaSettings.model_validate({"window_s": 4.0, "limits": {"range_samples": 20}})
    s = cfg.schedule([5, 6])
    assert (s.window_s, s.limits.min_window_s) == (4.0, 1.0)
    with pytest.raises(ValidationError, match="window_seconds"):
        TdmaSettings.model_validate({"window_seconds": 4.0})
    with pytest.raises(ValidationError, match=r"0\.4 s is too short"):
        TdmaSettings(window_s=0.4)
    with pytest.raises(ValidationError, match="comm_range"):
        ScheduleLimits.model_validate({"comm_range": 10.0})


# -- re-forming over a new membership ----------------------------------------------------------


def owners(s: TdmaSchedule, ks: range) -> list[int | None]:
    return [s.slot(k).owner for k in ks]


def test_reform_keeps_a_live_owner_and_rotates_over_survivors() -> None:
    s = TdmaSchedule([1, 2, 3, 4])
    r = s.reform([1, 2, 3], 7.0)  # 4 died, noticed mid-window of robot 2
    assert owners(r, range(8)) == [1, 2, 3, 1, 2, 3, 1, 2]
    assert r.members == (1, 2, 3)
    assert 4 not in owners(r, range(1, 200))


def test_reform_ends_a_dead_robots_slot_early() -> None:
    s = TdmaSchedule([1, 2, 3, 4])
    r = s.reform([1, 3, 4], 6.0)  # 2 died during its own window [5, 10)
    assert r.owner_at(6.0) == 3  # the rest of [5, 10) goes to the new rotation's owner
    assert r.is_moving(3, 6.0)
    assert r.time_until_window(3, 6.0) == 0.0
    assert r.next_window(3, 6.0) == (5.0, 10.0)
    assert owners(r, range(1, 8)) == [3, 4, 1, 3, 4, 1, 3]


def test_reform_near_a_boundary_leaves_a_contested_slot_idle() -> None:
    s = TdmaSchedule([1, 2, 3, 4, 5])
    r = s.reform([1, 2, 3, 4], 29.8)  # 5 died; noticed 0.2 s before the boundary at 30
    # Slot 6 is 2's in the old rotation and 3's in the new one: robots that noticed after 30
    # let 2 start it, robots that noticed before 29.5 give it to 3, so nobody gets it here.
    assert owners(r, range(4, 10)) == [5, 1, None, 4, 1, 2]
    assert r.owner_at(31.0) is None
    assert not r.may_range(2, 31.0)
    assert not r.may_range(3, 31.0)
    assert r.next_window(2, 30.0) == (45.0, 50.0)


def test_reform_to_the_same_members_is_a_no_op() -> None:
    s = TdmaSchedule([1, 2, 3])
    assert s.reform([3, 2, 1], 12.3) is s


def test_reform_rejects_bad_input() -> None:
    s = TdmaSchedule([1, 2, 3])
    with pytest.raises(ScheduleError, match="finite"):
        s.reform([1, 2], math.nan)
    with pytest.raises(ScheduleError, match="at least one member"):
        s.reform([], 1.0)


def test_reform_in_concurrent_mode_changes_membership_only() -> None:
    s = TdmaSchedule([1, 2, 3], mode="concurrent")
    r = s.reform([1, 3], 7.0)
    assert not r.may_range(2, 8.0)
    assert r.may_range(3, 8.0)
    assert r.owner_at(8.0) is None


def test_successive_reforms_converge_on_the_rotation() -> None:
    s = TdmaSchedule([1, 2, 3, 4, 5])
    r1 = s.reform([1, 2, 4, 5], 12.0)  # 3 dies in its own slot [10, 15): 4 takes the rest
    r2 = r1.reform([1, 4, 5], 12.5)  # 2 dies too, same slot: 4 keeps it
    r3 = r2.reform([1, 4, 5, 6], 40.0)  # 6 joins on the boundary at 40: slot 8 is contested
    assert owners(r1, range(2, 6)) == [4, 5, 1, 2]
    assert owners(r2, range(2, 9)) == [4, 1, 4, 5, 1, 4, 5]
    assert owners(r3, range(2, 14)) == [4, 1, 4, 5, 1, 4, None, 4, 5, 6, 1, 4]


@st.composite
def membership_changes(
    draw: st.DrawFn,
) -> tuple[TdmaSchedule, list[int], list[int], float]:
    members = sorted(draw(st.lists(st.integers(0, 50), min_size=1, max_size=7, unique=True)))
    window_s = draw(st.floats(1.0, 20.0))
    guard_s = draw(st.floats(0.0, 0.49)) * window_s
    t0_s = draw(st.floats(-100.0, 100.0))
    old = TdmaSchedule(members, window_s=window_s, buffer_s=0.3, t0_s=t0_s, guard_s=guard_s)
    dead = draw(st.sets(st.sampled_from(members), max_size=len(members)))
    joined = draw(st.sets(st.integers(51, 60), max_size=2))
    new = sorted((set(members) - dead) | joined)
    if not new:
        new = [members[0]]
    k = draw(st.integers(-3, 40))
    if draw(st.booleans()):
        # Just before a boundary, so that the notices straddle it: the hard case.
        t_change_s = old.slot(k).end_s - draw(st.floats(0.0, 1.0)) * guard_s
    else:
        t_change_s = old.slot(k).start_s + draw(st.floats(0.0, 1.0)) * window_s
    return old, members, new, t_change_s


@given(change=membership_changes(), data=st.data())
def test_reform_noticed_within_guard_never_conflicts_and_converges(
    change: tuple[TdmaSchedule, list[int], list[int], float], data: st.DataObject
) -> None:
    """Robots noticing within guard_s of each other never both own an instant."""
    old, before, after, t_change = change
    g = old.guard_s
    notice = {r: t_change + data.draw(st.floats(0.0, 1.0)) * g for r in after}
    # A joiner takes part in the same transition (reform from the old membership).
    reformed = {r: old.reform(after, t) for r, t in notice.items()}

    def believes_own(robot: int, t: float) -> bool:
        if t < notice[robot]:
            return robot in before and old.may_range(robot, t)
        return reformed[robot].may_range(robot, t)

    # Beliefs change only at slot boundaries and notice times: check at each and in between.
    k0 = old.slot_index(t_change) - 2
    points = {old.slot(k).start_s for k in range(k0, k0 + 7)} | set(notice.values())
    ts = sorted(points)
    probes = ts + [0.5 * (a + b) for a, b in itertools.pairwise(ts)]
    for t in probes:
        holders = [r for r in after if believes_own(r, t)]
        assert len(holders) <= 1, (t, holders, notice)

    # Everyone ends on the same rotation, and from its notice on nobody gives a non-member a slot.
    late = max(r.slot_index(notice[x]) for x, r in reformed.items()) + 2
    ref = next(iter(reformed.values()))
    for r, sched in reformed.items():
        assert owners(sched, range(late, late + 3 * len(after))) == owners(
            ref, range(late, late + 3 * len(after))
        )
        first = sched.slot_index(notice[r])
        assert set(owners(sched, range(first, late + 2 * len(after)))) <= {*after, None}


@given(change=membership_changes(), u=st.floats(0.0, 1.0), v=st.floats(0.0, 1.0))
def test_reform_is_identical_within_a_zone(
    change: tuple[TdmaSchedule, list[int], list[int], float], u: float, v: float
) -> None:
    """Noticing anywhere in the same zone gives equal schedules (deterministic agreement)."""
    old, _, after, t_change = change
    w, g = old.window_s, old.guard_s
    slot = old.slot_at(t_change)
    margin = 1e-6 * w
    # Inside a slot, away from its ends by more than the guard.
    lo, hi = slot.start_s + g + margin, slot.end_s - g - margin
    if hi > lo:
        a, b = lo + u * (hi - lo), lo + v * (hi - lo)
        assert old.reform(after, a) == old.reform(after, b)
    # Within the guard band around the slot's end boundary.
    a = slot.end_s + (2 * u - 1) * (g - margin)
    b = slot.end_s + (2 * v - 1) * (g - margin)
    if g > margin:
        assert old.reform(after, a) == old.reform(after, b)


# -- clocks -------------------------------------------------------------------------------------


class FakeTime:
    def __init__(self, wall_s: float, mono_s: float) -> None:
        self.wall_s, self.mono_s = wall_s, mono_s

    def wall(self) -> float:
        return self.wall_s

    def mono(self) -> float:
        return self.mono_s

    def tick(self, dt_s: float) -> None:
        self.wall_s += dt_s
        self.mono_s += dt_s


def test_real_clock_wall_step_does_not_move_team_time() -> None:
    ft = FakeTime(wall_s=1_000_000.0, mono_s=50.0)
    clock = RealClock(epoch_unix_s=999_900.0, wall=ft.wall, mono=ft.mono)
    assert clock.now() == pytest.approx(100.0)
    ft.tick(2.0)
    assert clock.now() == pytest.approx(102.0)
    ft.wall_s += 3600.0  # NTP or an operator steps the wall clock by +1 h
    assert clock.now() == pytest.approx(102.0)
    ft.wall_s -= 7200.0
    ft.tick(1.0)
    assert clock.now() == pytest.approx(103.0)
    assert clock.speedup == 1.0
    assert clock.real_s(2.0) == 2.0


def test_real_clock_resync_slews_continuously() -> None:
    ft = FakeTime(wall_s=5_000.0, mono_s=0.0)
    clock = RealClock(epoch_unix_s=0.0, wall=ft.wall, mono=ft.mono, max_slew=500e-6)
    ft.tick(10.0)
    ft.wall_s += 3600.0
    before = clock.now()
    err = clock.resync()
    assert err == pytest.approx(3600.0)
    assert clock.now() == pytest.approx(before)  # no jump
    ft.tick(100.0)
    assert clock.now() == pytest.approx(before + 100.0 + 0.05)  # 500 ppm of 100 s
    assert clock.slew_remaining_s == pytest.approx(3600.0 - 0.05)
    # A backward error slews down, but team time keeps increasing.
    ft.wall_s -= 7200.0
    clock.resync()
    t1 = clock.now()
    ft.tick(10.0)
    assert clock.now() == pytest.approx(t1 + 10.0 - 0.005)
    assert clock.resyncs == 2


def test_real_clock_small_error_is_slewed_away_completely() -> None:
    ft = FakeTime(wall_s=200.0, mono_s=7.0)
    clock = RealClock(epoch_unix_s=100.0, wall=ft.wall, mono=ft.mono, max_slew=0.01)
    ft.wall_s += 0.02
    assert clock.resync() == pytest.approx(0.02)
    ft.tick(10.0)  # 10 s at 1 % would correct 0.1 s; only 0.02 s was owed
    assert clock.now() == pytest.approx(ft.wall_s - 100.0)
    assert clock.slew_remaining_s == 0.0


def test_real_clock_step_and_default_epoch() -> None:
    ft = FakeTime(wall_s=1_700_000_000.0, mono_s=3.0)
    clock = RealClock(wall=ft.wall, mono=ft.mono)
    assert clock.now() == pytest.approx(1_700_000_000.0)  # epoch None: Unix time
    ft.wall_s += 50.0
    assert clock.step_to_wall() == pytest.approx(50.0)
    assert clock.now() == pytest.approx(1_700_000_050.0)


def test_clock_configuration_errors() -> None:
    with pytest.raises(ConfigError, match="max_slew"):
        RealClock(max_slew=1.5)
    with pytest.raises(ConfigError, match="epoch"):
        RealClock(epoch_unix_s=math.nan)
    for bad in (0.0, -2.0, math.inf, math.nan):
        with pytest.raises(ConfigError, match="speedup"):
            ScaledClock(bad)
    with pytest.raises(ConfigError, match="speedup"):
        ManualClock(speedup=0.0)


def test_scaled_clock_now_follows_mono_times_speedup() -> None:
    ft = FakeTime(wall_s=0.0, mono_s=10.0)
    clock = ScaledClock(50.0, start_s=1000.0, mono=ft.mono)
    ft.mono_s = 10.5
    assert clock.now() == pytest.approx(1025.0)
    assert clock.real_s(5.0) == pytest.approx(0.1)


async def test_real_clock_sleep_until_never_wakes_early() -> None:
    clock = RealClock()
    async with asyncio.timeout(10.0):
        target = clock.now() + 0.03
        await clock.sleep_until(target)
    assert clock.now() >= target


async def test_scaled_clock_sleep_runs_faster_than_real_time() -> None:
    clock = ScaledClock(1000.0)
    loop = asyncio.get_running_loop()
    real0 = loop.time()
    async with asyncio.timeout(10.0):
        target = clock.now() + 20.0  # 20 ms of real time
        await clock.sleep_until(target)
    assert clock.now() >= target
    assert loop.time() - real0 < 5.0  # generous: 250x less than 20 s of real time


async def test_bad_wait_times_raise() -> None:
    clock = ManualClock()
    with pytest.raises(ValueError, match="NaN"):
        await clock.sleep(math.nan)
    with pytest.raises(ValueError, match="cannot wait"):
        await clock.sleep_until(-math.inf)
    with pytest.raises(ValueError, match="finite"):
        await clock.advance(-1.0)
    await clock.advance(5.0)
    with pytest.raises(ValueError, match="forward"):
        await clock.set(4.0)


@given(delays=st.lists(st.sampled_from([0.5, 1.0, 2.5, 3.0, 5.0]), max_size=12))
def test_manual_clock_wakes_sleepers_in_time_order(delays: list[float]) -> None:
    async def run() -> list[tuple[int, float]]:
        clock = ManualClock(10.0)
        woke: list[tuple[int, float]] = []

        async def sleeper(i: int, d: float) -> None:
            await clock.sleep(d)
            woke.append((i, clock.now()))

        async with asyncio.timeout(10.0), asyncio.TaskGroup() as tg:
            for i, d in enumerate(delays):
                tg.create_task(sleeper(i, d))
            await clock.wait_sleepers(len(delays))
            await clock.advance(5.0)
        return woke

    expected = sorted(((i, 10.0 + d) for i, d in enumerate(delays)), key=lambda p: p[1])
    assert asyncio.run(run()) == expected  # in time order, ties in the order they slept


async def test_manual_clock_repeated_sleeps_within_one_advance() -> None:
    clock = ManualClock()
    ticks: list[float] = []

    async def ticker() -> None:
        for _ in range(10):
            await clock.sleep(1.0)
            ticks.append(clock.now())

    async with asyncio.timeout(10.0):
        task = asyncio.create_task(ticker())
        await clock.wait_sleepers(1)
        await clock.advance(10.0)
        await task
    assert ticks == [float(i) for i in range(1, 11)]
    assert clock.now() == 10.0
    assert clock.sleepers == 0


async def test_manual_clock_cancelled_sleeper_is_forgotten() -> None:
    clock = ManualClock()
    async with asyncio.timeout(10.0):
        task = asyncio.create_task(clock.sleep(3.0))
        await clock.wait_sleepers(1)
        assert clock.next_wakeup_s == 3.0
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert clock.sleepers == 0
        assert clock.next_wakeup_s is None
        await clock.advance(5.0)
    assert clock.now() == 5.0


async def test_wait_for_measures_the_deadline_on_the_clock() -> None:
    clock = ManualClock()
    never = asyncio.Event()
    async with asyncio.timeout(10.0):
        waiter = asyncio.create_task(clock.wait_for(never.wait(), 4.0))
        await clock.wait_sleepers(1)
        await clock.advance(3.9)
        assert not waiter.done()
        await clock.advance(0.2)
        with pytest.raises(TimeoutError, match="4 s of team time"):
            await waiter

        async def answer() -> int:
            await clock.sleep(1.0)
            return 42

        waiter2 = asyncio.create_task(clock.wait_for(answer(), 4.0))
        await clock.wait_sleepers(2)
        await clock.advance(1.0)
        assert await waiter2 == 42


# -- the timer ----------------------------------------------------------------------------------


async def _stamped(clock: Clock, aw: Awaitable[Slot]) -> tuple[Slot, float]:
    slot = await aw
    return slot, clock.now()


async def test_timer_waits_window_buffer_end() -> None:
    clock = ManualClock(1.0)
    timer = TdmaTimer(TdmaSchedule([1, 2, 3]), clock, robot_id=3)
    async with asyncio.timeout(10.0):
        task = asyncio.create_task(_stamped(clock, timer.wait_window()))
        await clock.wait_sleepers(1)
        await clock.advance(8.0)  # t = 9: not yet
        assert not task.done()
        await clock.advance(30.0)
        slot, woke_s = await task
        assert (slot.owner, slot.start_s, woke_s) == (3, 10.0, 10.0)

        clock2 = ManualClock(10.5)
        timer2 = TdmaTimer(TdmaSchedule([1, 2, 3]), clock2, robot_id=3)
        assert timer2.is_moving()
        assert timer2.may_range()
        assert timer2.time_until_window() == 0.0
        buf = asyncio.create_task(_stamped(clock2, timer2.wait_buffer()))
        end = asyncio.create_task(_stamped(clock2, timer2.wait_window_end()))
        await clock2.wait_sleepers(2)
        await clock2.advance(10.0)
        assert (await buf)[1] == pytest.approx(14.7)
        assert (await end)[1] == 15.0
        assert not timer2.may_range()
        assert timer2.time_until_window() == pytest.approx(4.5)
        # Already inside the window (even in its buffer): wait_window returns at once.
        await clock2.set(29.8)
        slot, woke_s = await _stamped(clock2, timer2.wait_window())
        assert (slot.start_s, woke_s) == (25.0, 29.8)


async def test_timer_takes_over_a_dead_robots_slot_on_notify() -> None:
    clock = ManualClock(1.0)
    holder = {"s": TdmaSchedule([1, 2, 3])}
    timer = TdmaTimer(lambda: holder["s"], clock, robot_id=3)
    async with asyncio.timeout(10.0):
        task = asyncio.create_task(_stamped(clock, timer.wait_window()))
        await clock.wait_sleepers(1)
        await clock.advance(5.0)  # t = 6, robot 2's window; robot 3 waits for 10
        assert not task.done()
        holder["s"] = holder["s"].reform([1, 3], clock.now())  # 2 is gone
        timer.notify_schedule_changed()
        slot, woke_s = await task
    assert (slot.owner, slot.start_s, slot.end_s, woke_s) == (3, 5.0, 10.0, 6.0)


async def test_timer_rereads_the_schedule_at_slot_boundaries_without_notify() -> None:
    clock = ManualClock(1.0)
    holder = {"s": TdmaSchedule([1, 2, 3, 4])}
    timer = TdmaTimer(lambda: holder["s"], clock, robot_id=4)
    async with asyncio.timeout(10.0):
        task = asyncio.create_task(_stamped(clock, timer.wait_window()))
        await clock.wait_sleepers(1)
        await clock.advance(1.0)  # t = 2: robot 4's window would be [15, 20)
        holder["s"] = holder["s"].reform([1, 4], 2.0)  # rotation [1, 4]: slot 1 is 4's
        await clock.advance(10.0)
        slot, woke_s = await task
    assert (slot.owner, slot.start_s, woke_s) == (4, 5.0, 5.0)


async def test_timer_in_concurrent_mode() -> None:
    clock = ManualClock(7.0)
    timer = TdmaTimer(TdmaSchedule([1, 2], mode="concurrent"), clock, robot_id=2)
    async with asyncio.timeout(10.0):
        slot = await timer.wait_window()
        assert (slot.owner, slot.start_s, clock.now()) == (None, 5.0, 7.0)
        task = asyncio.create_task(_stamped(clock, timer.wait_buffer()))
        await clock.wait_sleepers(1)
        await clock.advance(5.0)
        _, woke_s = await task
    assert woke_s == pytest.approx(9.7)


async def test_timer_for_a_non_member_raises() -> None:
    timer = TdmaTimer(TdmaSchedule([1, 2]), ManualClock(), robot_id=9)
    with pytest.raises(ScheduleError, match="robot 9 is not a member"):
        await timer.wait_window()


async def test_timer_follows_three_cycles_on_a_scaled_clock() -> None:
    clock = ScaledClock(50.0, start_s=0.0)  # a 5 s window lasts 100 ms
    timer = TdmaTimer(TdmaSchedule([1, 2]), clock, robot_id=2)
    sched = timer.schedule
    starts: list[float] = []
    async with asyncio.timeout(20.0):
        for _ in range(3):
            slot = await timer.wait_window()
            assert sched.may_range(2, clock.now())
            starts.append(slot.start_s)
            await timer.wait_buffer()
            assert clock.now() >= slot.buffer_start_s
            await timer.wait_window_end()
            assert clock.now() >= slot.end_s
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    # Each wait starts after the previous window ended; a stalled machine may skip a cycle.
    assert all(g > 0 and g % 10.0 == 0.0 for g in gaps), gaps
