"""Simulated worlds: exact raycasts and line of sight, built-in worlds, scenario files."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import ndimage

from teamd.errors import ConfigError, GeometryError
from teamd.sim.world import (
    ROBOT_RADIUS_M,
    RobotStart,
    Scenario,
    World,
    builtin_worlds,
    load_world,
)
from teamd.sim.worlds import lavatube, ymaze

RES = 0.05


# --- a slow reference --------------------------------------------------------------------------


def reference_range(
    occupied: np.ndarray,
    res: float,
    origin: tuple[float, float],
    x: float,
    y: float,
    angle: float,
    max_range: float,
    tie_m: float = 0.0,
) -> float:
    """Cell-by-cell walk (Amanatides & Woo), one beam, plain Python: the definition of a hit.

    The beam is in the cell it moves into (half-open cells, taken in the beam's direction; a
    coordinate that does not change uses floor). Outside the grid is occupied. On a tie of
    both crossings (within ``tie_m``) the walk steps diagonally, so cells touched only at a
    corner are not hit.
    """
    h, w = occupied.shape
    c_dir, s_dir = math.cos(angle), math.sin(angle)
    # Coordinates in cells from one cell outside the grid, rounded as teamd rounds them.
    u = (x - origin[0]) / res + 1.0
    v = (y - origin[1]) / res + 1.0

    def start_cell(coord: float, d: float) -> int:
        f = math.floor(coord)
        return f - 1 if d < 0 and f == coord else f

    col, row = start_cell(u, c_dir), start_cell(v, s_dir)

    def blocked(r: int, c: int) -> bool:
        return not (1 <= r <= h and 1 <= c <= w) or bool(occupied[r - 1, c - 1])

    if blocked(row, col):
        return 0.0
    step_c = 1 if c_dir > 0 else -1
    step_r = 1 if s_dir > 0 else -1
    t_c = ((col + (c_dir > 0)) - u) * res / c_dir if c_dir != 0 else math.inf
    t_r = ((row + (s_dir > 0)) - v) * res / s_dir if s_dir != 0 else math.inf
    dt_c = res / abs(c_dir) if c_dir != 0 else math.inf
    dt_r = res / abs(s_dir) if s_dir != 0 else math.inf
    while True:
        t = min(t_c, t_r)
        if t >= max_range:
            return math.inf
        if abs(t_c - t_r) <= tie_m:
            col += step_c
            row += step_r
            t_c += dt_c
            t_r += dt_r
        elif t_c < t_r:
            col += step_c
            t_c += dt_c
        else:
            row += step_r
            t_r += dt_r
        if blocked(row, col):
            return t


def _world(
    occupied: np.ndarray, origin: tuple[float, float] = (-1.0, -0.75), name: str = "test"
) -> World:
    return World(name, occupied, RES, origin, Scenario(name, ()))


def _close(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    # inf (no hit) compares as a far sentinel so inf - inf never arises.
    return np.abs(np.nan_to_num(got, posinf=1e9) - np.nan_to_num(want, posinf=1e9)) <= 1e-6


def _assert_ranges_equal(got: np.ndarray, want: np.ndarray) -> None:
    bad = np.flatnonzero(~_close(got, want))
    assert bad.size == 0, f"beams {bad[:5]}: got {got[bad[:5]]}, want {want[bad[:5]]}"


def _assert_matches_reference(
    world: World, x: float, y: float, angles: np.ndarray, max_range: float, got: np.ndarray
) -> None:
    """``got`` is the reference walk, except where a beam passes within rounding of a cell
    corner: there either side of the corner, or through it, is right (a cell clipped by less
    than a nanometre may or may not count), so the walk with such ties taken diagonally, or
    with the beam turned by 1e-9 rad either way, may agree instead."""
    occ, origin = world.occupied, world.origin_xy
    for i, a in enumerate(angles):
        # A hit at max range, up to rounding, may be reported or not.
        at_limit = got[i] > max_range - 1e-6
        if (
            at_limit
            or _close(
                np.array([got[i]]),
                np.array([reference_range(occ, RES, origin, x, y, a, max_range)]),
            )[0]
        ):
            continue
        options = [reference_range(occ, RES, origin, x, y, a, max_range, tie_m=1e-9)]
        options += [
            reference_range(occ, RES, origin, x, y, a + d, max_range) for d in (1e-9, -1e-9)
        ]
        ok = _close(np.full(3, got[i]), np.array(options))
        ok |= np.isinf(got[i]) & (np.array(options) > max_range - 1e-6)
        assert ok.any(), f"beam {i} at {a!r} rad: got {got[i]!r}, reference {options}"


# Coordinates that like to sit on cell edges (multiples of 0.05 from the origin) or not.
_coord = st.one_of(
    st.floats(-1.3, 1.6, allow_nan=False),
    st.integers(-26, 32).map(lambda k: -1.0 + 0.05 * k),
)


@st.composite
def _small_world(draw: st.DrawFn) -> World:
    seed = draw(st.integers(0, 2**32 - 1))
    fill = draw(st.sampled_from([0.0, 0.05, 0.15, 0.3]))
    occ = np.random.default_rng(seed).random((30, 45)) < fill
    return _world(occ, name=f"random seed={seed} fill={fill}")  # the name shows in failures


# --- raycast ----------------------------------------------------------------------------------


@given(
    world=_small_world(),
    x=_coord,
    y=_coord,
    a0=st.one_of(st.just(0.0), st.floats(-7.0, 7.0)),
    n=st.sampled_from([8, 90, 360]),
    max_range=st.floats(0.05, 4.0),
)
def test_scan_agrees_with_reference_walk(
    world: World, x: float, y: float, a0: float, n: int, max_range: float
) -> None:
    angles = a0 + np.arange(n) * (2 * math.pi / n)  # a full revolution: the sweep path
    got = world.raycast(x, y, angles, max_range)
    _assert_matches_reference(world, x, y, angles, max_range, got)


@given(
    world=_small_world(),
    x=_coord,
    y=_coord,
    angles=st.lists(
        st.one_of(st.floats(-7.0, 7.0), st.sampled_from([0.0, math.pi / 2, math.pi, -math.pi / 4])),
        min_size=1,
        max_size=20,
    ),
    max_range=st.floats(0.05, 4.0),
)
def test_arbitrary_beams_agree_with_reference_walk(
    world: World, x: float, y: float, angles: list[float], max_range: float
) -> None:
    beams = np.array(angles)
    got = world.raycast(x, y, beams, max_range)  # not a revolution: marched
    _assert_matches_reference(world, x, y, beams, max_range, got)


@given(world=_small_world(), x=_coord, y=_coord, a0=st.floats(-4, 4), max_range=st.floats(0.01, 5))
def test_ranges_stay_within_zero_and_max_range(
    world: World, x: float, y: float, a0: float, max_range: float
) -> None:
    for angles in (a0 + np.arange(360) * (math.pi / 180), a0 + np.arange(7) * 0.9):
        r = world.raycast(x, y, angles, max_range)
        assert not np.isnan(r).any()
        finite = r[np.isfinite(r)]
        assert np.all(finite >= 0.0)
        assert np.all(finite < max_range)
        assert np.all(np.isposinf(r[~np.isfinite(r)]))


def test_sweep_and_march_agree_on_builtin_worlds() -> None:
    for name in builtin_worlds():
        world = load_world(name, n_robots=12)
        xs = np.array([r.x_m for r in world.scenario.robots])
        ys = np.array([r.y_m for r in world.scenario.robots])
        beams = np.arange(360) * (math.pi / 180)
        angles = 0.37 * np.arange(xs.size)[:, None] + beams[None, :]
        swept = world.raycast_many(xs, ys, angles, 8.0)
        # One beam dropped: no longer a revolution, so every beam is marched.
        marched = world.raycast_many(xs, ys, angles[:, :-1], 8.0)
        _assert_ranges_equal(swept[:, :-1].ravel(), marched.ravel())
        for i in (0, 5, 11):
            _assert_ranges_equal(world.raycast(xs[i], ys[i], angles[i], 8.0), swept[i])


def test_raycast_many_shared_angles_match_single_scans() -> None:
    world = load_world("ymaze")
    xs = np.array([1.0, 5.0, 12.0])
    ys = np.array([0.0, -1.5, 1.2])
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    many = world.raycast_many(xs, ys, angles, 3.5)
    assert many.shape == (3, 360)
    for i in range(3):
        _assert_ranges_equal(many[i], world.raycast(xs[i], ys[i], angles, 3.5))


def test_start_inside_a_wall_or_outside_the_map_reads_zero() -> None:
    world = load_world("corridor")
    angles = np.arange(360) * (math.pi / 180)
    assert np.all(world.raycast(10.0, 1.8, angles, 3.5) == 0.0)  # in the side wall
    assert np.all(world.raycast(-50.0, 0.0, angles, 3.5) == 0.0)  # off the map
    # Map edges count as walls even with no wall cells drawn.
    open_world = _world(np.zeros((20, 20), dtype=bool), origin=(0.0, 0.0))
    r = open_world.raycast(0.5, 0.5, np.array([0.0, math.pi / 2, math.pi]), 5.0)
    np.testing.assert_allclose(r, [0.5, 0.5, 0.5], atol=1e-9)


def test_bad_raycast_input_is_a_geometry_error() -> None:
    world = load_world("corridor")
    angles = np.zeros(4)
    with pytest.raises(GeometryError, match="non-finite"):
        world.raycast(math.nan, 0.0, angles, 3.5)
    with pytest.raises(GeometryError, match="non-finite"):
        world.raycast(1.0, 0.0, np.array([0.0, math.inf]), 3.5)
    with pytest.raises(GeometryError, match="max_range_m"):
        world.raycast(1.0, 0.0, angles, 0.0)
    with pytest.raises(GeometryError, match="max_range_m"):
        world.raycast_many([1.0], [0.0], angles, math.inf)
    with pytest.raises(GeometryError, match=r"\(2, n\)"):
        world.raycast_many([1.0, 2.0], [0.0, 0.0], np.zeros((3, 4)), 3.5)


# --- corridor ---------------------------------------------------------------------------------


def test_corridor_side_beams_read_half_the_width() -> None:
    world = load_world("corridor")
    assert world.resolution_m == RES
    xmin, _ymin, xmax, _ymax = world.extent
    assert xmax - xmin >= 100.0
    angles = np.arange(360) * (math.pi / 180)
    for x in (1.0, 17.3, 49.99, 100.0, 148.0):
        r = world.raycast(x, 0.0, angles, 3.5)
        assert abs(r[90] - 1.5) <= 0.01
        assert abs(r[270] - 1.5) <= 0.01
        if 5.0 < x < 140.0:  # oblique beams hit the side walls at 1.5 / |sin|, not the ends
            assert abs(r[30] - 3.0) <= 0.01
            assert abs(r[210] - 3.0) <= 0.01
    # Off-centre: the two sides add up to the width.
    r = world.raycast(20.0, 0.4, angles, 3.5)
    assert abs(r[90] - 1.1) <= 0.01
    assert abs(r[270] - 1.9) <= 0.01


def test_corridor_is_long_and_closed() -> None:
    world = load_world("corridor")
    far = world.raycast(1.0, 0.0, np.array([0.0]), 200.0)[0]
    assert 100.0 <= far < 200.0  # free for 100 m or more, then the end wall
    assert world.raycast(1.0, 0.0, np.array([math.pi]), 10.0)[0] == pytest.approx(1.0)
    assert world.free_space_clearance(50.0, 0.0) == pytest.approx(1.5, abs=0.04)


# --- line of sight ----------------------------------------------------------------------------


def _pairs_across(box: ymaze.Box, gap_m: float = 0.35) -> list[tuple[tuple[float, float], ...]]:
    """Point pairs just outside opposite faces of a box, in both of its directions."""
    along = box.length_m / 2 + gap_m
    across = box.width_m / 2 + gap_m
    pairs = []
    for t in (-0.3, 0.0, 0.3):
        pairs.append((box.point(-along, t * box.width_m), box.point(along, t * box.width_m)))
        pairs.append((box.point(t * box.length_m, -across), box.point(t * box.length_m, across)))
    return pairs


def test_ymaze_obstacles_block_line_of_sight() -> None:
    world = load_world("ymaze")
    checked = 0
    for box in ymaze.OBSTACLES:
        for p, q in _pairs_across(box):
            if world.is_free(*p, 0.0) and world.is_free(*q, 0.0):
                assert not world.line_of_sight(p, q), (box, p, q)
                assert not world.line_of_sight(q, p)
                checked += 1
    assert checked >= 3 * len(ymaze.OBSTACLES)  # every obstacle had free pairs around it


def test_ymaze_walls_between_branches_block_line_of_sight() -> None:
    world = load_world("ymaze")
    for along in (6.0, 12.0, 20.0, 24.0):
        for across in (-1.0, 0.0, 1.0):
            p = ymaze.arm_point(1, along, across)
            q = ymaze.arm_point(-1, along, across)
            assert not world.line_of_sight(p, q)
    # Stem start to arm ends: around the bend.
    assert not world.line_of_sight((1.0, 0.5), ymaze.arm_point(1, 23.0, 0.0))
    assert not world.line_of_sight((1.0, -0.5), ymaze.arm_point(-1, 23.0, 0.0))


def test_ymaze_points_in_one_open_region_see_each_other() -> None:
    world = load_world("ymaze")
    pairs = [
        ((0.5, -1.5), (6.5, 1.5)),  # stem, before the first baffle
        ((9.0, -1.5), (12.5, 1.5)),  # between the baffles
        (ymaze.arm_point(1, 3.5, -1.0), ymaze.arm_point(1, 8.5, 1.0)),  # arm, before its pillar
        (ymaze.arm_point(-1, 18.5, 0.0), ymaze.arm_point(-1, 24.0, -1.0)),  # past the baffle
        (JUNCTION := ymaze.JUNCTION_XY, ymaze.arm_point(1, 9.0, 0.0)),
    ]
    for p, q in pairs:
        assert world.line_of_sight(p, q), (p, q)
        assert world.line_of_sight(q, p)
    assert JUNCTION == (20.0, 0.0)


@given(world=_small_world(), px=_coord, py=_coord, qx=_coord, qy=_coord)
def test_line_of_sight_is_symmetric_and_matches_the_walk(
    world: World, px: float, py: float, qx: float, qy: float
) -> None:
    p, q = (px, py), (qx, qy)
    forward = world.line_of_sight(p, q)
    assert forward == world.line_of_sight(q, p)
    many = world.line_of_sight_many(np.array([p, q]), np.array([q, p]))
    assert list(many) == [forward, forward]
    # The definition, walked from the lexicographically smaller end.
    a, b = sorted([p, q])
    d = math.dist(a, b)
    if d > 0:
        hit = reference_range(
            world.occupied,
            RES,
            world.origin_xy,
            a[0],
            a[1],
            math.atan2(b[1] - a[1], b[0] - a[0]),
            d,
        )
        # Blocked iff the walk hits before q (a hit at q itself, up to rounding, is either).
        if math.isinf(hit) or hit < d - 1e-6:
            assert forward == math.isinf(hit)


@pytest.mark.parametrize("name", ["corridor", "ymaze", "lavatube"])
def test_line_of_sight_fast_path_agrees_with_the_exact_cast(name: str) -> None:
    """The sphere-traced fast path (World._surely_in_sight) only ever says "clear" where the
    exact cast does, and it decides most of the UWB-length segments between free points."""
    world = load_world(name)
    rng = np.random.default_rng(11)
    free = np.argwhere(~world.occupied)
    ij = free[rng.integers(0, free.shape[0], 3000)]
    ox, oy = world.origin_xy
    p = np.column_stack(
        [ox + (ij[:, 1] + rng.random(3000)) * RES, oy + (ij[:, 0] + rng.random(3000)) * RES]
    )
    q = p + rng.normal(0.0, 3.0, p.shape)  # robots a few metres apart
    exact = world.line_of_sight_many(p, q)
    fast = [world._surely_in_sight(*a, *b) for a, b in zip(p, q, strict=True)]
    # "clear" from the fast path is always right; undecided goes to the exact cast
    assert not any(f and not e for f, e in zip(fast, exact, strict=True))
    assert [world.line_of_sight(tuple(a), tuple(b)) for a, b in zip(p, q, strict=True)] == list(
        exact
    )
    assert sum(fast) >= 0.5 * int(exact.sum()), (sum(fast), int(exact.sum()))


def test_line_of_sight_many_shapes_and_errors() -> None:
    world = load_world("corridor")
    assert world.line_of_sight_many(np.zeros((0, 2)), np.zeros((0, 2))).shape == (0,)
    out = world.line_of_sight_many([[1.0, 0.0], [1.0, 0.0]], [[30.0, 1.0], [1.0, 5.0]])
    assert list(out) == [True, False]  # along the corridor; into the side wall
    assert world.line_of_sight((3.0, 0.2), (3.0, 0.2))
    assert not world.line_of_sight((3.0, 1.7), (3.0, 1.7))
    with pytest.raises(GeometryError, match=r"\(m, 2\)"):
        world.line_of_sight_many(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(GeometryError, match="non-finite"):
        world.line_of_sight((math.nan, 0.0), (1.0, 0.0))


# --- clearance and collisions -----------------------------------------------------------------


def test_clearance_and_is_free_in_the_corridor() -> None:
    world = load_world("corridor")
    for y in (-1.2, -0.5, 0.0, 0.9, 1.3):
        assert world.free_space_clearance(40.0, y) == pytest.approx(1.5 - abs(y), abs=1e-9)
    edge = 1.5 - ROBOT_RADIUS_M
    assert world.is_free(40.0, edge - 1e-6)
    assert not world.is_free(40.0, edge + 1e-6)
    assert not world.is_free(40.0, 1.6)
    assert world.free_space_clearance(40.0, 1.6) == 0.0
    with pytest.raises(GeometryError):
        world.is_free(40.0, 0.0, -1.0)


@given(world=_small_world(), x=_coord, y=_coord, radius=st.floats(0.0, 0.4))
def test_is_free_matches_brute_force_clearance(
    world: World, x: float, y: float, radius: float
) -> None:
    h, w = world.occupied.shape
    ox, oy = world.origin_xy
    rows, cols = np.nonzero(np.pad(world.occupied, 1, constant_values=True))
    x_lo = ox + (cols - 1) * RES
    y_lo = oy + (rows - 1) * RES
    gap_x = np.maximum(np.maximum(x_lo - x, x - (x_lo + RES)), 0.0)
    gap_y = np.maximum(np.maximum(y_lo - y, y - (y_lo + RES)), 0.0)
    exact = float(np.hypot(gap_x, gap_y).min())
    inside_map = ox <= x < ox + w * RES and oy <= y < oy + h * RES
    if inside_map and abs(exact - radius) > 1e-9:
        assert world.is_free(x, y, radius) == (exact > radius)
        assert bool(world.is_free_many(np.array([x]), np.array([y]), radius)[0]) == (exact > radius)
    clearance = world.free_space_clearance(x, y)
    if not inside_map:
        assert clearance == 0.0  # outside the map is solid
    elif exact < 1.5:
        assert clearance == pytest.approx(exact, abs=1e-9)
    else:
        assert abs(clearance - exact) <= RES


# --- built-in worlds --------------------------------------------------------------------------


def _triangle_area(a: RobotStart, b: RobotStart, c: RobotStart) -> float:
    return abs((b.x_m - a.x_m) * (c.y_m - a.y_m) - (c.x_m - a.x_m) * (b.y_m - a.y_m)) / 2


@pytest.mark.parametrize("name", ["corridor", "ymaze", "lavatube"])
def test_builtin_start_formation(name: str) -> None:
    world = load_world(name)
    robots = world.scenario.robots
    assert [r.robot_id for r in robots] == [0, 1, 2, 3]
    assert world.scenario.duration_s == 1500.0
    assert world.scenario.world_name == name
    for i, a in enumerate(robots):
        assert world.is_free(a.x_m, a.y_m, ROBOT_RADIUS_M + 0.2)
        assert math.cos(a.theta_rad) > 0.9  # facing into the world (+x)
        for b in robots[i + 1 :]:
            assert 0.9 <= math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) <= 1.6
    # No three collinear: trilateration from any three of them is well-posed.
    for i in range(4):
        trio = [r for j, r in enumerate(robots) if j != i]
        assert _triangle_area(*trio) >= 0.25


@pytest.mark.parametrize("name", ["ymaze", "lavatube"])
def test_routes_split_two_and_two_into_the_branches(name: str) -> None:
    world = load_world(name)
    robots = world.scenario.robots
    ends = [r.waypoints[-1] for r in robots]
    assert ends[0] == ends[2]
    assert ends[1] == ends[3]
    assert math.dist(ends[0], ends[1]) > 20.0
    assert not world.line_of_sight(ends[0], ends[1])
    for r in robots:
        legs = [(r.x_m, r.y_m), *r.waypoints]
        for p, q in itertools.pairwise(legs):
            assert world.line_of_sight(p, q), (r.robot_id, p, q)
        for p in r.waypoints:
            assert world.free_space_clearance(*p) >= 0.5, (r.robot_id, p)
        # The target heading points along the branch the route ends in.
        hx, hy = math.cos(r.target_heading_rad), math.sin(r.target_heading_rad)
        last = (legs[-1][0] - legs[-2][0], legs[-1][1] - legs[-2][1])
        assert (hx * last[0] + hy * last[1]) / math.hypot(*last) > 0.7


def test_ymaze_size_and_branches() -> None:
    world = load_world("ymaze")
    assert 20.0 <= ymaze.ARM_LENGTH_M <= 40.0
    assert 20.0 <= ymaze.STEM_LENGTH_M <= 40.0
    free_area = float((~world.occupied).sum()) * RES * RES
    # Stem + two arms (a little more at the junction), less the obstacles.
    nominal = 20.0 * 4.0 + 2 * 25.0 * 3.5
    assert 0.85 * nominal <= free_area <= 1.1 * nominal


def test_lavatube_is_seeded_bit_for_bit() -> None:
    a = load_world("lavatube", seed=3)
    b = load_world("lavatube", seed=3)
    assert a.occupied.tobytes() == b.occupied.tobytes()
    assert a.origin_xy == b.origin_xy
    assert a.scenario == b.scenario
    fresh = lavatube.build(3)  # not from the cache
    assert fresh.occupied.tobytes() == a.occupied.tobytes()
    c = load_world("lavatube", seed=4)
    assert c.occupied.shape != a.occupied.shape or c.occupied.tobytes() != a.occupied.tobytes()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lavatube_shape(seed: int) -> None:
    main, branch_a, branch_b = lavatube.tubes(seed)
    length = sum(float(t.s_m[-1]) for t in (main, branch_a, branch_b))
    assert 60.0 <= length <= 150.0
    for tube in (main, branch_a, branch_b):
        width = tube.half_left_m + tube.half_right_m
        assert width.min() >= 3.0 - 1e-9
        assert width.max() <= 8.0
    world = load_world("lavatube", seed=seed)
    # One connected tube: every waypoint is reachable from robot 0's start.
    labels, _ = ndimage.label(~world.occupied)
    ox, oy = world.origin_xy

    def label_at(x: float, y: float) -> int:
        return int(labels[int((y - oy) / RES), int((x - ox) / RES)])

    start = world.scenario.robots[0]
    home = label_at(start.x_m, start.y_m)
    assert all(label_at(*p) == home for r in world.scenario.robots for p in r.waypoints)
    # The two branches do not see each other 10 m past the fork.
    i_a = int(np.searchsorted(branch_a.s_m, 10.0))
    i_b = int(np.searchsorted(branch_b.s_m, 10.0))
    assert not world.line_of_sight(tuple(branch_a.points_xy[i_a]), tuple(branch_b.points_xy[i_b]))


@pytest.mark.parametrize("name", ["corridor", "ymaze", "lavatube"])
@pytest.mark.parametrize("count", [16, 64])
def test_extra_robots_in_a_collision_free_formation(name: str, count: int) -> None:
    world = load_world(name, n_robots=count)
    robots = world.scenario.robots
    assert len(robots) == count
    assert len({r.robot_id for r in robots}) == count
    assert robots[:4] == load_world(name).scenario.robots  # the given four come first
    xy = np.array([[r.x_m, r.y_m] for r in robots])
    gaps = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    gaps[np.diag_indices(count)] = np.inf
    assert gaps.min() >= 0.8 - 1e-9
    assert world.is_free_many(xy[:, 0], xy[:, 1], ROBOT_RADIUS_M + 0.2).all()
    assert load_world(name, n_robots=count).scenario == world.scenario  # deterministic
    assert [r.waypoints for r in robots[4:8]] == [r.waypoints for r in robots[:4]]


def test_fewer_robots_and_bad_counts() -> None:
    assert len(load_world("corridor", n_robots=2).scenario.robots) == 2
    with pytest.raises(ConfigError, match="n_robots"):
        load_world("corridor", n_robots=0)
    with pytest.raises(ConfigError, match="unknown world 'atlantis'"):
        load_world("atlantis")


# --- scenario files ---------------------------------------------------------------------------


def _write_map(tmp_path: Path, occupied: np.ndarray, origin: tuple[float, float]) -> Path:
    from teamd.mapio import write_map_server

    path = tmp_path / "building.yaml"
    write_map_server(path, np.where(occupied, 100, 0).astype(np.int8), RES, origin)
    return path


_SCENARIO = """map = "building.yaml"        # ROS map_server YAML, relative to this file
duration_s = 600

[[robot]]
id = 0
start = [1.0, 1.5, 0.0]      # x_m, y_m, theta_rad
target_heading_deg = 90.0

[[robot]]
id = 7
start = [2.0, 1.0, 0.5]
target_heading_rad = 0.25
waypoints = [[2.5, 2.5], [4.0, 2.5]]

[[robot]]
id = 2
start = [2.0, 2.0, 1.0]
"""


def _building(tmp_path: Path, text: str = _SCENARIO) -> Path:
    occ = np.zeros((60, 100), dtype=bool)
    occ[0, :] = occ[-1, :] = True
    occ[:, 0] = occ[:, -1] = True
    occ[20:40, 60:62] = True  # an interior wall
    _write_map(tmp_path, occ, (0.0, 0.0))
    path = tmp_path / "building.toml"
    path.write_text(text)
    return path


def test_scenario_file_loads_map_and_robots(tmp_path: Path) -> None:
    world = load_world(_building(tmp_path))
    assert world.name == "building"
    assert world.occupied.shape == (60, 100)
    assert world.occupied[30, 60]
    assert not world.occupied[30, 59]
    assert world.scenario.duration_s == 600.0
    r0, r7, r2 = world.scenario.robots
    assert (r0.robot_id, r0.x_m, r0.y_m, r0.theta_rad) == (0, 1.0, 1.5, 0.0)
    assert r0.target_heading_rad == pytest.approx(math.pi / 2)
    assert r7.robot_id == 7
    assert r7.target_heading_rad == 0.25
    assert r7.waypoints == ((2.5, 2.5), (4.0, 2.5))
    assert r2.target_heading_rad == 1.0  # no target: the way it faces
    # The interior wall is where the map put it: x = 3.0 .. 3.1.
    assert world.raycast(2.0, 1.5, np.array([0.0]), 5.0)[0] == pytest.approx(1.0)
    grown = load_world(_building(tmp_path), n_robots=6).scenario.robots
    assert [r.robot_id for r in grown] == [0, 7, 2, 8, 9, 10]


@pytest.mark.parametrize("name", ["corridor", "ymaze"])
def test_saved_world_loads_back_identical(tmp_path: Path, name: str) -> None:
    world = load_world(name)
    path = world.save(tmp_path)
    again = load_world(path)
    assert again.name == name
    assert np.array_equal(again.occupied, world.occupied)
    assert again.origin_xy == pytest.approx(world.origin_xy)
    assert again.scenario == world.scenario
    assert (tmp_path / f"{name}.pgm").exists()


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("map = 'building.yaml'\n[[robot]]\nid = 0\nstart = [1.0, 1.5", "not valid TOML"),
        ("map = 'building.yaml'\nspeed = 3\n[[robot]]\nid = 0\nstart = [1, 1.5, 0]", "speed"),
        ("map = 'building.yaml'\n", "robot"),
        ("map = 'building.yaml'\n[[robot]]\nid = 0\nstart = [1.0, 1.5]", "start"),
        (
            "map = 'building.yaml'\n[[robot]]\nid = 0\nstart = [1, 1.5, 0]\n"
            "target_heading_deg = 1\ntarget_heading_rad = 1",
            "not both",
        ),
        (
            "map = 'building.yaml'\n[[robot]]\nid = 0\nstart = [1, 1.5, 0]\n"
            "[[robot]]\nid = 0\nstart = [2, 1.5, 0]",
            "unique",
        ),
        (
            "map = 'building.yaml'\nduration_s = -5\n[[robot]]\nid = 0\nstart = [1, 1.5, 0]",
            "duration_s",
        ),
        ("map = 'building.yaml'\n[[robot]]\nid = 0\nstart = [3.05, 1.5, 0]", "robot 0 start"),
        ("map = 'building.yaml'\n[[robot]]\nid = 0\nstart = [0.02, 1.5, 0]", "robot 0 start"),
        (
            "map = 'building.yaml'\n[[robot]]\nid = 3\nstart = [1, 1.5, 0]\n"
            "waypoints = [[3.05, 1.5]]",
            "robot 3 waypoint 0",
        ),
        ("map = 'nowhere.yaml'\n[[robot]]\nid = 0\nstart = [1, 1.5, 0]", "nowhere.yaml"),
    ],
)
def test_malformed_scenario_is_a_config_error_naming_the_file(
    tmp_path: Path, text: str, problem: str
) -> None:
    path = _building(tmp_path, text)
    with pytest.raises(ConfigError, match=problem) as info:
        load_world(path)
    assert str(path.name) in str(info.value) or "nowhere.yaml" in str(info.value)


@pytest.mark.parametrize(
    ("pgm", "problem"),
    [
        (b"P5\n100 60\n255\n" + bytes(10), "raster short"),
        (b"GIF89a", "not a PGM"),
        (b"P5\n100", "header"),
    ],
)
def test_broken_pgm_is_a_config_error_naming_the_image(
    tmp_path: Path, pgm: bytes, problem: str
) -> None:
    path = _building(tmp_path)
    (tmp_path / "building.pgm").write_bytes(pgm)
    with pytest.raises(ConfigError, match=problem) as info:
        load_world(path)
    assert "building.pgm" in str(info.value)


def test_missing_scenario_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read scenario"):
        load_world(tmp_path / "absent.toml")
