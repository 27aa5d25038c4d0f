"""The joint team filter (teamd.teamfilter) and the motion/range helpers it shares with the
Localizer: exact cases, weights, gating, hand-over, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teamd.errors import ConfigError, GeometryError
from teamd.localize import (
    OdomNoise,
    anchor_at_instant,
    burst_sigma,
    motion_step,
    odom_displacement,
)
from teamd.teamfilter import STATE, TeamFilter, TeamMember

finite = st.floats(-50.0, 50.0, allow_nan=False)


@given(finite, finite, finite, finite, finite, finite)
def test_virtual_anchor_is_exact(px: float, py: float, ax: float, ay: float, dx: float,
                                 dy: float) -> None:  # fmt: skip
    # r(t0) = ‖p(t1) − Δ − a‖ = ‖p(t1) − a'‖ for every geometry, not only to first order
    a2 = anchor_at_instant((ax, ay), (dx, dy))
    assert math.hypot(px - a2[0], py - a2[1]) == pytest.approx(
        math.hypot(px - dx - ax, py - dy - ay), abs=1e-9
    )


def test_odom_displacement_rotates_into_the_team_frame() -> None:
    # odometry frame rotated by -90° from the team frame: odometry +x is team +y
    d = odom_displacement((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), math.pi / 2)
    assert d == pytest.approx((0.0, 1.0), abs=1e-12)


def test_burst_sigma_floors_the_spread_at_the_radio_sigma() -> None:
    assert burst_sigma(0.01, 10, 0.1) == pytest.approx(0.1 / math.sqrt(10))
    assert burst_sigma(0.3, 9, 0.1) == pytest.approx(0.1)
    assert burst_sigma(0.05, 0, 0.1) == pytest.approx(0.1)  # n < 1 counts as one sample


@given(st.floats(-0.05, 0.05), st.floats(-3.0, 3.0))
def test_imu_heading_is_not_scaled_by_the_wheel_error(k: float, dth: float) -> None:
    x = np.array([0.0, 0.0, 0.2, 0.0, k])
    imu, _, _ = motion_step(x, 0.1, 0.0, dth, 0.1, OdomNoise())
    wheels, _, _ = motion_step(x, 0.1, 0.0, dth, 0.1, OdomNoise.wheels())
    assert imu[2] == pytest.approx(math.remainder(0.2 + dth, 2 * math.pi), abs=1e-9)
    assert wheels[2] == pytest.approx(math.remainder(0.2 + dth / (1 + k), 2 * math.pi), abs=1e-9)


def test_odom_noise_rejects_bad_values() -> None:
    with pytest.raises(ConfigError, match="heading"):
        OdomNoise(heading="compass")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="gyro_noise_radps"):
        OdomNoise(gyro_noise_radps=math.nan)


def _square(sigma0: float = 0.01) -> TeamFilter:
    poses = {0: (0.0, 0.0, 0.0), 1: (4.0, 0.0, 0.0), 2: (0.0, 4.0, 0.0), 3: (4.0, 4.0, 0.0)}
    covs = {r: np.diag([sigma0**2, sigma0**2, 1e-6]) for r in poses}
    return TeamFilter(poses, covs, OdomNoise())


def test_known_motion_and_exact_ranges_recover_the_truth() -> None:
    f = _square()
    f.set_pose(3, (3.0, 3.0, 0.0), np.diag([0.5**2, 0.5**2, 1e-6]))  # a poor prior
    truth = np.array([3.6, 3.2])
    peers = [0, 1, 2]
    r = [float(np.hypot(*(truth - np.asarray(p)))) for p in ((0, 0), (4, 0), (0, 4))]
    f.update_ranges(3, peers, r, [0.01] * 3)
    f.update_ranges(3, peers, r, [0.01] * 3)
    p = f.pose(3)
    assert np.hypot(p.x_m - truth[0], p.y_m - truth[1]) < 0.01
    # then a known straight 1 m drive along x and exact ranges again
    m = TeamMember(f, 3)
    for i in range(11):
        m.predict((0.1 * i, 0.0, 0.0), 0.1 * i)
    truth = truth + np.array([1.0, 0.0])
    r = [float(np.hypot(*(truth - np.asarray(q)))) for q in ((0, 0), (4, 0), (0, 4))]
    m.update_peers(peers, r, [0.01] * 3, 1.1)
    assert np.hypot(m.pose.x_m - truth[0], m.pose.y_m - truth[1]) < 0.01
    assert f.counters["predictions"] == 10


def test_an_uncertain_anchor_weighs_less_and_is_corrected_too() -> None:
    sure, unsure = _square(), _square()
    unsure.set_pose(1, (4.0, 0.0, 0.0), np.diag([0.3**2, 0.3**2, 1e-6]))
    for f in (sure, unsure):
        f.set_pose(3, (3.0, 3.0, 0.0), np.diag([0.5**2, 0.5**2, 1e-6]))
    # the range to robot 1 is 0.2 m long: it pulls robot 3 when robot 1 is trusted
    truth = np.array([3.0, 3.0])
    r = [float(np.hypot(*(truth - np.asarray(q)))) for q in ((0, 0), (4, 0), (0, 4))]
    r[1] += 0.2
    for f in (sure, unsure):
        f.update_ranges(3, [0, 1, 2], r, [0.02] * 3)
    err_sure = math.hypot(sure.pose(3).x_m - 3.0, sure.pose(3).y_m - 3.0)
    err_unsure = math.hypot(unsure.pose(3).x_m - 3.0, unsure.pose(3).y_m - 3.0)
    assert err_unsure < 0.25 * err_sure, (err_unsure, err_sure)
    # the uncertain anchor is the one that moves, and it is now correlated with robot 3
    assert math.hypot(unsure.pose(1).x_m - 4.0, unsure.pose(1).y_m) > 0.1
    assert np.abs(unsure.cross_cov(1, 3)[:2, :2]).max() > 3e-4  # measured 8.1e-4 m²


def test_an_nlos_biased_range_is_rejected_by_the_innovation_gate() -> None:
    f = _square()
    truth = np.array([2.0, 2.0])
    f.set_pose(3, (2.0, 2.0, 0.0), np.diag([0.02**2, 0.02**2, 1e-6]))
    r = [float(np.hypot(*(truth - np.asarray(q)))) for q in ((0, 0), (4, 0), (0, 4))]
    r[2] += 0.8  # a wall in the way
    res = f.update_ranges(3, [0, 1, 2], r, [0.03] * 3)
    assert (res.used, res.gated) == (2, 1)
    assert math.hypot(f.pose(3).x_m - 2.0, f.pose(3).y_m - 2.0) < 0.02


def test_bad_rows_are_dropped_and_unknown_robots_named() -> None:
    f = _square()
    res = f.update_ranges(3, [0, 1, 7], [math.nan, -1.0, 2.0], [0.03] * 3)
    assert (res.used, res.gated) == (0, 0)
    assert f.counters["dropped"] == 3
    assert np.isfinite(f.x).all()
    with pytest.raises(GeometryError, match="robot 9"):
        f.pose(9)
    with pytest.raises(GeometryError, match="one entry each"):
        f.update_ranges(3, [0, 1], [1.0], [0.1])
    with pytest.raises(ConfigError, match="same robots"):
        TeamFilter({0: (0.0, 0.0, 0.0)}, {1: np.eye(3)})


def test_standing_still_measures_the_gyro_bias() -> None:
    f = _square()
    m = TeamMember(f, 2)
    bias = 8.7e-4  # 0.05 °/s
    for i in range(201):  # 20 s standing, 10 Hz, heading creeping by the bias alone
        m.predict((0.0, 0.0, bias * 0.1 * i), 0.1 * i)
    assert f.bias(2) == pytest.approx(bias, abs=1e-4)
    assert f.counters["zupts"] == 200
    assert m.pose.theta_rad == pytest.approx(0.0, abs=1e-9)  # the bias does not turn it


def test_state_round_trips_and_bad_state_is_named() -> None:
    f = _square()
    f.update_ranges(3, [0, 1, 2], [5.0, 4.0, 4.0], [0.05] * 3)
    ids, x, P = f.state()
    g = TeamFilter.from_state(ids, x, P)
    assert np.allclose(g.x, f.x)
    assert np.allclose(g.P, f.P)
    assert g.P.shape == (STATE * 4, STATE * 4)
    with pytest.raises(GeometryError, match="needs"):
        TeamFilter.from_state(ids, x[:-1], P)
    bad = P.copy()
    bad[0, 1] += 1.0
    with pytest.raises(GeometryError, match="symmetric"):
        TeamFilter.from_state(ids, x, bad)
    with pytest.raises(GeometryError, match="non-finite"):
        TeamFilter.from_state(ids, np.full_like(x, math.nan), P)
    with pytest.raises(GeometryError, match="sorted"):
        TeamFilter.from_state((1, 0, 2, 3), x, P)


@given(
    st.floats(-20.0, 20.0), st.floats(-20.0, 20.0), st.floats(-math.pi, math.pi),
    st.floats(-0.5, 0.5), st.floats(-0.5, 0.5),
)  # fmt: skip
def test_a_moving_round_tells_nothing_about_the_team_rotation(
    mx: float, my: float, th: float, ox: float, oy: float
) -> None:
    """Ranges only fix the team up to a rigid motion. The virtual-anchor offset is the mover's
    displacement turned by its heading, so the range Jacobian has a heading term; without it
    (as before) a moving round claimed to observe the team's rotation and the filter drifted:
    with it, H times the rotation direction vanishes, and a round cannot change the gauge."""
    f = _square()
    f.set_pose(0, (mx, my, th), np.diag([1e-4, 1e-4, 1e-6]))
    cols = np.array([STATE * 1, STATE * 2, STATE * 3])
    off = np.array([[ox, oy]] * 3)
    Hs, _ = f._jacobian(f.x, 0, cols, off)
    # an infinitesimal rotation of the team about the origin, and a translation
    rot = np.concatenate([[-f.x[1], f.x[0], 1.0]] + [[-f.x[c + 1], f.x[c]] for c in cols])
    shift = np.concatenate([[1.0, 0.0, 0.0]] + [[1.0, 0.0]] * 3)
    scale = max(1.0, float(np.max(np.abs(rot))))
    assert np.max(np.abs(Hs @ rot)) <= 1e-9 * scale
    assert np.max(np.abs(Hs @ shift)) <= 1e-12


@given(
    st.floats(-5, 5), st.floats(-5, 5), st.floats(-3, 3),
    st.lists(st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)), min_size=3, max_size=3),
    st.lists(st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)), min_size=3, max_size=3),
)  # fmt: skip
def test_a_round_between_moving_robots_tells_nothing_about_the_team_rotation(
    mx: float,
    my: float,
    th: float,
    mine: list[tuple[float, float]],
    theirs: list[tuple[float, float]],
) -> None:
    """Concurrent mode: both ends drove during the range, each displacement turned by its
    own robot's heading. H on (mover x, y, θ, each peer's x, y, θ) times a rotation of the
    whole team (headings too) or a translation is zero: a round cannot move the gauge."""
    f = _square()
    f.set_pose(0, (mx, my, th), np.diag([1e-4, 1e-4, 1e-6]))
    cols = np.array([STATE * 1, STATE * 2, STATE * 3])
    poff = np.array(theirs)
    off = np.array(mine) - poff
    Hs, _ = f._jacobian_moving(f.x, 0, cols, off, poff)
    rot = np.concatenate([[-f.x[1], f.x[0], 1.0]] + [[-f.x[c + 1], f.x[c], 1.0] for c in cols])
    shift = np.concatenate([[1.0, 0.0, 0.0]] + [[1.0, 0.0, 0.0]] * 3)
    scale = max(1.0, float(np.max(np.abs(rot))))
    assert np.max(np.abs(Hs @ rot)) <= 1e-9 * scale
    assert np.max(np.abs(Hs @ shift)) <= 1e-12


def test_each_robots_heading_turns_its_own_displacement_in_a_moving_round() -> None:
    """The Jacobian against finite differences of the range model, where the mover's
    displacement turns with the mover's heading and each peer's with that peer's."""
    f = _square()
    cols = np.array([STATE * 1, STATE * 2, STATE * 3])
    mine0 = np.array([0.1, -0.05])
    theirs0 = np.array([[0.0, 0.2], [0.2, 0.0], [0.15, -0.1]])

    def rot(a: float, v: np.ndarray) -> np.ndarray:
        c, s_ = math.cos(a), math.sin(a)
        return np.array([c * v[0] - s_ * v[1], s_ * v[0] + c * v[1]])

    def ranges(x: np.ndarray) -> np.ndarray:
        out = []
        for j, c in enumerate(cols):
            me = rot(x[2] - f.x[2], mine0)
            them = rot(x[c + 2] - f.x[c + 2], theirs0[j])
            out.append(float(np.hypot(*(x[:2] - me - x[c : c + 2] + them))))
        return np.array(out)

    off = mine0[None, :] - theirs0
    Hs, d = f._jacobian_moving(f.x, 0, cols, off, theirs0)
    np.testing.assert_allclose(d, ranges(f.x), atol=1e-12)
    nz = np.concatenate(([0, 1, 2], (cols[:, None] + np.arange(3)).ravel()))
    h = 1e-6
    for k, col in enumerate(nz):
        dx = np.zeros_like(f.x)
        dx[col] = h
        num = (ranges(f.x + dx) - ranges(f.x - dx)) / (2 * h)
        np.testing.assert_allclose(Hs[:, k], num, atol=1e-7)


def test_with_robots_keeps_the_correlations_of_the_robots_it_had() -> None:
    f = _square(0.05)
    f.update_ranges(0, [1, 2, 3], [4.02, 3.99, 5.66], [0.03] * 3)
    before = f.cross_cov(0, 1)
    assert np.max(np.abs(before)) > 1e-5  # the round correlated robots 0 and 1
    g = f.with_robots({7: (8.0, 0.0, 0.5)}, {7: np.diag([0.1, 0.2, 0.3])})
    assert g.ids == (0, 1, 2, 3, 7)
    np.testing.assert_array_equal(g.cross_cov(0, 1), before)
    np.testing.assert_array_equal(g.pose(3).covariance, f.pose(3).covariance)
    assert g.pose(7).x_m == 8.0
    assert g.pose(7).covariance[1, 1] == pytest.approx(0.2)
    assert np.max(np.abs(g.cross_cov(7, 0))) == 0.0  # the newcomer: uncorrelated
    assert g.counters is f.counters  # counting goes on
    with pytest.raises(ConfigError, match="covariance"):
        f.with_robots({8: (0.0, 0.0, 0.0)}, {})


def test_set_bias_replaces_the_bias_and_keeps_the_scale() -> None:
    f = _square()
    f.x[4] = 0.007
    f.P[4, 0] = f.P[0, 4] = 1e-6
    f.set_bias(0, 2e-3, 1e-8)
    assert (f.bias(0), f.scale(0), f.P[3, 3]) == (2e-3, 0.007, 1e-8)
    assert f.P[4, 0] == 1e-6
    assert np.all(f.P[3, np.arange(f.x.size) != 3] == 0.0)
    with pytest.raises(GeometryError, match="finite"):
        f.set_bias(0, math.nan, 1e-8)


def test_a_corridor_scan_constraint_moves_only_what_it_constrains() -> None:
    # a corridor along x: the scan match fixes y and the heading, nothing along the corridor
    f = _square(0.1)
    x0 = f.pose(0)
    info = np.diag([0.0, 1.0 / 0.01**2, 1.0 / 0.002**2])
    z = (x0.x_m + 5.0, x0.y_m + 0.2, x0.theta_rad + 0.002)  # along-track garbage: ignored
    assert f.update_pose_info(0, z, info) == 2
    p = f.pose(0)
    assert p.x_m == pytest.approx(x0.x_m, abs=1e-6)
    assert p.y_m == pytest.approx(x0.y_m + 0.2, abs=0.002)
    # heading: prior σ 1 mrad against the scan's 2 mrad, weighted 4:1
    assert p.theta_rad == pytest.approx(x0.theta_rad + 0.002 / 5.0, abs=1e-6)
    assert p.covariance[1, 1] < 0.011**2
    assert p.covariance[0, 0] == pytest.approx(0.01)
    # far outside the claimed precision: gated, counted, nothing moves
    assert f.update_pose_info(0, (p.x_m, p.y_m + 3.0, p.theta_rad), info) == 0
    assert f.pose(0).y_m == p.y_m
    assert f.counters["gated"] == 1
    assert f.update_pose_info(0, (math.nan, 0.0, 0.0), info) == 0
    assert f.counters["dropped"] == 1
    assert f.counters["poses"] == 1
    assert f.update_pose_info(0, z, np.zeros((3, 3))) == 0  # nothing informative
    with pytest.raises(GeometryError, match="3, 3"):
        f.update_pose_info(0, z, np.eye(2))


def test_refresh_replaces_a_stale_robot_and_keeps_an_agreeing_one() -> None:
    f = _square()
    f.update_ranges(0, [1, 2, 3], [4.0, 4.0, 5.657], [0.03] * 3)
    before = f.cross_cov(1, 0)
    # robot 1's own report agrees within its covariance: the correlated state stays
    assert not f.refresh(1, (4.01, 0.0, 0.3), np.diag([1e-4, 1e-4, 1e-4]), keep_heading=True)
    np.testing.assert_array_equal(f.cross_cov(1, 0), before)
    # robot 1 drove 1.2 m in a window this state missed: replaced, uncorrelated, heading kept
    th = f.pose(1).theta_rad
    assert f.refresh(1, (5.2, 0.1, 0.3), np.diag([4e-4, 4e-4, 1e-4]), keep_heading=True)
    p = f.pose(1)
    assert (p.x_m, p.y_m, p.theta_rad) == (5.2, 0.1, th)
    assert p.covariance[0, 0] == 4e-4
    assert np.max(np.abs(f.cross_cov(1, 0))) == 0.0
    assert f.counters["refreshed"] == 1
    # its own heading too when the report knows it (a robot refreshing itself)
    assert f.refresh(2, (0.0, 5.0, 1.0), np.diag([1e-4, 1e-4, 1e-4]))
    assert f.pose(2).theta_rad == 1.0
    with pytest.raises(GeometryError, match="finite"):
        f.refresh(2, (math.nan, 0.0, 0.0), np.eye(3))
