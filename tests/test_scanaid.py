"""The LiDAR aid (teamd.scanaid): recovery of known offsets, the directions it keeps, bad
input, and the honesty of its information (NEES)."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teamd.errors import ConfigError, GeometryError
from teamd.grid import OccupancyGrid
from teamd.scanaid import (
    DROP_REASONS,
    ScanAidSettings,
    ScanAligner,
    match_scan,
    without_along_track,
)
from teamd.sim.world import RobotStart, Scenario, World, load_world
from teamd.teamfilter import TeamFilter

FloatArray = npt.NDArray[np.float64]

MAX_R, MIN_R, BEAMS = 3.5, 0.12, 360
ANGLES = np.arange(BEAMS) * (2.0 * math.pi / BEAMS)


def _scan(world: World, pose: npt.ArrayLike, rng: np.random.Generator) -> FloatArray:
    p = np.asarray(pose, dtype=np.float64)
    r = world.raycast(p[0], p[1], ANGLES + p[2], MAX_R) + 0.01 * rng.standard_normal(BEAMS)
    r[~np.isfinite(r) | (r >= MAX_R)] = np.inf
    return r


def _map(
    world: World,
    poses: list[tuple[float, float, float]],
    seed: int,
    pose_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> OccupancyGrid:
    rng = np.random.default_rng(seed)
    grid = OccupancyGrid()
    for pose in poses:
        ranges = _scan(world, pose, rng)
        noisy = np.asarray(pose) + rng.normal(0.0, pose_sigma)
        grid.integrate_scan(tuple(noisy), ranges, ANGLES, MAX_R, MIN_R)
    return grid


def _corridor_route() -> list[tuple[float, float, float]]:
    return [(x, 0.4 * math.sin(x / 2.0), 0.1 * math.cos(x)) for x in np.arange(5.0, 35.0, 0.25)]


@lru_cache(maxsize=1)
def _corridor() -> tuple[World, OccupancyGrid]:
    world = load_world("corridor")
    return world, _map(world, _corridor_route(), seed=1)


def _room_world() -> World:
    """A closed 4 m × 3 m room with a pillar: every direction is seen."""
    res = 0.05
    occ = np.ones((80, 100), dtype=bool)  # 5 m × 4 m with 0.5 m rock around
    occ[10:70, 10:90] = False
    occ[30:36, 60:66] = True  # 0.3 m pillar at (3.0..3.3, 1.5..1.8)
    scenario = Scenario("room", (RobotStart(0, 1.5, 1.5, 0.0, 0.0),))
    return World("room", occ, res, (0.0, 0.0), scenario)


@lru_cache(maxsize=1)
def _room() -> tuple[World, OccupancyGrid]:
    world = _room_world()
    spots = [(1.2, 1.2), (2.5, 2.5), (3.8, 1.0), (1.0, 2.6), (2.4, 0.9), (3.8, 2.6)]
    poses = [(x, y, 0.5 * k) for k, (x, y) in enumerate(spots)]
    return world, _map(world, poses, seed=2)


def _err(pose: FloatArray, truth: npt.ArrayLike) -> FloatArray:
    e = pose - np.asarray(truth, dtype=np.float64)
    e[2] = (e[2] + math.pi) % (2.0 * math.pi) - math.pi
    return e


# --- settings ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("max_iterations", 0),
        ("max_iterations", 2.5),
        ("lidar_sigma_m", 0.0),
        ("lidar_sigma_m", math.nan),
        ("min_info", -1.0),
        ("beam_step", 0),
        ("huber_m", math.inf),
        ("min_points", 2),
        ("min_inlier_fraction", 1.5),
        ("map_sigma_m", -0.01),
        ("min_info_ratio", 1.0),
        ("max_window_cells", 4),
        ("correlation_length_m", "0.25"),
        ("max_correction_m", True),
    ],
)
def test_bad_settings_raise_config_error_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        ScanAidSettings(**{field: value})  # type: ignore[arg-type]


# --- corridor: cross-track and heading, not along-track ----------------------------------------


def test_corridor_recovers_cross_track_and_heading_and_leaves_along_track() -> None:
    world, grid = _corridor()
    rng = np.random.default_rng(3)
    truth = np.array([20.0, 0.3, 0.05])
    prior = truth + np.array([0.12, -0.08, 0.04])  # along +12 cm, cross -8 cm, heading +2.3°
    aligner = ScanAligner()
    got = aligner.match(grid, prior, _scan(world, truth, rng), ANGLES, MAX_R, MIN_R)
    assert got is not None, aligner.counters
    e = _err(got.pose, truth)
    assert abs(e[1]) < 0.02  # cross-track recovered to 2 cm (from 8 cm)
    assert abs(e[2]) < 0.005  # heading to 0.3° (from 2.3°)
    assert abs(got.pose[0] - prior[0]) < 0.01  # along-track stays at the prior
    assert got.rank == 2
    along = np.array([1.0, 0.0, 0.0])
    assert along @ got.info @ along < 1e-6 * np.linalg.eigvalsh(got.info)[-1]
    lam = np.linalg.eigvalsh(got.info)
    assert lam[0] == pytest.approx(0.0, abs=1e-6 * lam[-1])
    assert lam[1] > ScanAidSettings().min_info
    assert got.n_points >= 30
    assert 0.0 <= got.rms_m < 0.05
    assert aligner.counters["matched"] == 1


def test_corridor_constraint_fuses_in_team_filter_as_rank_two() -> None:
    world, grid = _corridor()
    rng = np.random.default_rng(4)
    truth = np.array([15.0, -0.2, -0.1])
    prior = truth + np.array([-0.1, 0.1, -0.04])
    got = match_scan(grid, prior, _scan(world, truth, rng), ANGLES, MAX_R, MIN_R)
    assert got is not None
    team = TeamFilter({0: tuple(prior)}, {0: np.diag([0.1**2, 0.1**2, 0.05**2])})
    assert team.update_pose_info(0, got.pose, got.info, ScanAidSettings().min_info) == 2
    after = _err(team.x[:3], truth)
    assert abs(after[1]) < 0.03
    assert abs(after[2]) < 0.01
    assert abs(after[0] - (prior[0] - truth[0])) < 0.02  # along-track untouched


# --- room: all three directions ----------------------------------------------------------------


def test_closed_room_keeps_all_three_directions() -> None:
    world, grid = _room()
    rng = np.random.default_rng(5)
    truth = np.array([2.0, 2.0, 0.4])
    prior = truth + np.array([0.08, -0.06, -0.03])  # 10 cm, 1.7°
    got = match_scan(grid, prior, _scan(world, truth, rng), ANGLES, MAX_R, MIN_R)
    assert got is not None
    e = _err(got.pose, truth)
    # From 10 cm and 1.7° off to within a cell's half-width in the lever arm: the walls of a
    # 0.05 m grid fix a point only to a cell, whence the tolerances.
    assert np.all(np.abs(e[:2]) < 0.03)
    assert abs(e[2]) < 0.015
    assert got.rank == 3
    assert e @ got.info @ e < 16.27  # χ²(3) 99.9 %: the error is one the information allows
    assert np.linalg.eigvalsh(got.info)[0] > ScanAidSettings().min_info


@settings(max_examples=40)
@given(
    dx=st.floats(-0.1, 0.1),
    dy=st.floats(-0.1, 0.1),
    dth=st.floats(-0.05, 0.05),
    where=st.sampled_from([(1.5, 1.5, 0.0), (2.5, 2.2, 1.0), (3.6, 1.0, -2.0)]),
)
def test_small_offsets_are_recovered_in_a_room(
    dx: float, dy: float, dth: float, where: tuple[float, float, float]
) -> None:
    world, grid = _room()
    truth = np.array(where)
    seed = int(1e6 * (dx + 2 * dy + 3 * dth)) % 2**32
    ranges = _scan(world, truth, np.random.default_rng(seed))
    got = match_scan(grid, truth + np.array([dx, dy, dth]), ranges, ANGLES, MAX_R, MIN_R)
    assert got is not None
    e = _err(got.pose, truth)
    assert math.hypot(e[0], e[1]) < 0.03
    assert abs(e[2]) < 0.015
    assert got.rank == 3
    assert e @ got.info @ e < 16.27  # χ²(3) 99.9 %


# --- bad input ---------------------------------------------------------------------------------


def test_bad_input_gives_none_or_a_clear_error() -> None:
    world, grid = _corridor()
    rng = np.random.default_rng(6)
    truth = (20.0, 0.0, 0.0)
    ranges = _scan(world, truth, rng)
    aligner = ScanAligner()

    assert aligner.match(grid, truth, np.full(BEAMS, np.nan), ANGLES, MAX_R, MIN_R) is None
    assert aligner.counters["too_few_points"] == 1
    assert aligner.match(OccupancyGrid(), truth, ranges, ANGLES, MAX_R, MIN_R) is None
    assert aligner.counters["no_walls"] == 1
    assert aligner.match(grid, (math.nan, 0.0, 0.0), ranges, ANGLES, MAX_R, MIN_R) is None
    assert aligner.match(grid, truth, ranges, ANGLES, math.inf, MIN_R) is None
    assert aligner.counters["non_finite"] == 2
    far = (80.0, 0.0, 0.0)  # corridor never mapped there
    assert aligner.match(grid, far, _scan(world, far, rng), ANGLES, MAX_R, MIN_R) is None
    assert aligner.counters["no_walls"] == 2
    assert aligner.counters["matched"] == 0
    assert set(aligner.counters) == {"matched", *DROP_REASONS}

    with pytest.raises(GeometryError, match="ranges"):
        aligner.match(grid, truth, ranges[:-1], ANGLES, MAX_R, MIN_R)
    with pytest.raises(GeometryError, match="ranges"):
        aligner.match(grid, truth, ranges.reshape(2, -1), ANGLES.reshape(2, -1), MAX_R, MIN_R)
    with pytest.raises(GeometryError, match="pose_prior"):
        aligner.match(grid, (1.0, 2.0), ranges, ANGLES, MAX_R, MIN_R)
    with pytest.raises(GeometryError, match="min_range"):
        aligner.match(grid, truth, ranges, ANGLES, 1.0, 2.0)


def test_some_garbage_beams_are_ignored() -> None:
    world, grid = _corridor()
    rng = np.random.default_rng(7)
    truth = np.array([22.0, 0.1, 0.02])
    ranges = _scan(world, truth, rng)
    angles = ANGLES.copy()
    ranges[::7] = np.nan
    ranges[1::11] = -1.0
    angles[2::13] = np.inf
    got = match_scan(grid, truth + np.array([0.0, 0.05, 0.02]), ranges, angles, MAX_R, MIN_R)
    assert got is not None
    e = _err(got.pose, truth)
    assert abs(e[1]) < 0.02
    assert abs(e[2]) < 0.005


def test_a_prior_too_far_off_is_refused_not_trusted() -> None:
    world, grid = _room()
    truth = np.array([2.0, 2.0, 0.0])
    ranges = _scan(world, truth, np.random.default_rng(8))
    aligner = ScanAligner(ScanAidSettings(max_correction_m=0.05))
    got = aligner.match(grid, truth + np.array([0.15, 0.0, 0.0]), ranges, ANGLES, MAX_R, MIN_R)
    assert got is None
    assert aligner.counters["too_far"] + aligner.counters["no_convergence"] == 1


# --- honesty ------------------------------------------------------------------------------------


def _nees(n_maps: int, n_trials: int, settings: ScanAidSettings) -> tuple[float, float, int]:
    """Mean NEES of the kept directions, mean rank and matches, over corridor maps drawn from
    true poses with 2 cm / 0.005 rad errors and priors off by (10 cm, 10 cm, 0.05 rad)."""
    world = load_world("corridor")
    route = _corridor_route()
    rng = np.random.default_rng(11)
    nees, ranks = [], []
    for m in range(n_maps):
        grid = _map(world, route, seed=100 + m, pose_sigma=(0.02, 0.02, 0.005))
        for _ in range(n_trials):
            base = np.array(route[rng.integers(20, len(route) - 20)])
            truth = base + np.array([*rng.normal(0.0, 0.15, 2), rng.normal(0.0, 0.2)])
            prior = truth + rng.normal(0.0, [0.1, 0.1, 0.05])
            got = match_scan(grid, prior, _scan(world, truth, rng), ANGLES, MAX_R, MIN_R, settings)
            if got is None:
                continue
            e = _err(got.pose, truth)
            nees.append(float(e @ got.info @ e))
            ranks.append(got.rank)
    return float(np.mean(nees)), float(np.mean(ranks)), len(nees)


def test_nees_of_kept_directions_is_near_their_rank() -> None:
    nees, rank, n = _nees(3, 25, ScanAidSettings())
    assert n >= 70
    assert rank == pytest.approx(2.0)
    # χ²(2) mean is 2; over ~75 samples anything in [0.4, 2.5] × rank is near, 100× is not.
    assert 0.4 * rank < nees < 2.5 * rank
    naive = ScanAidSettings(
        map_sigma_m=0.0,
        map_sigma_rad=0.0,
        residual_floor_cells=0.0,
        correlation_length_m=1e-4,
        min_patches=1.0,
    )
    naive_nees, _, _ = _nees(1, 25, naive)
    assert naive_nees > 10 * nees  # what the inflation is for


@settings(max_examples=50, deadline=None, derandomize=True)
@given(st.floats(-math.pi, math.pi), st.floats(0.1, 1e4), st.floats(0.1, 1e4), st.floats(0.1, 1e4))
def test_without_along_track_leaves_nothing_along_the_heading(
    th: float, a: float, b: float, c: float
) -> None:
    rng = np.random.default_rng(int(1e3 * (th + 4.0)))
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    info = Q @ np.diag([a, b, c]) @ Q.T
    out = without_along_track(info, th)
    along = np.array([math.cos(th), math.sin(th), 0.0])
    across = np.array([-math.sin(th), math.cos(th), 0.0])
    heading = np.array([0.0, 0.0, 1.0])
    scale = max(a, b, c)
    assert abs(along @ out @ along) <= 1e-9 * scale
    assert np.max(np.abs(out @ along)) <= 1e-9 * scale
    # across the track and in heading the information is the input's
    for u in (across, heading):
        assert u @ out @ u == pytest.approx(u @ info @ u, rel=1e-9, abs=1e-9 * scale)
    with pytest.raises(GeometryError, match="3, 3"):
        without_along_track(np.eye(2), th)
