"""The evaluation metrics on hand-made cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teamd.errors import GeometryError
from teamd.eval import metrics as em
from teamd.grid import GridConfig, OccupancyGrid, TruthGrid, compare_maps

RES = 0.05
finite = st.floats(min_value=-50, max_value=50, allow_nan=False)
angle = st.floats(min_value=-math.pi, max_value=math.pi, allow_nan=False)


def _room_truth(h: int = 40, w: int = 60) -> TruthGrid:
    occ = np.zeros((h, w), dtype=bool)
    occ[0, :] = occ[-1, :] = True
    occ[:, 0] = occ[:, -1] = True
    return TruthGrid(occ, RES, (0.0, 0.0))


def _image_of(truth: TruthGrid) -> np.ndarray:
    """The truth as an MRPT-style image: row 0 at the top, 255 free, 0 occupied."""
    gray = np.where(truth.occupied, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(gray[::-1])


# --- localization -----------------------------------------------------------------------------


def test_constant_offset_gives_its_rmse_and_stats() -> None:
    t = np.linspace(0, 100, 201)
    true_xy = np.c_[0.1 * t, np.sin(t)]
    est_xy = true_xy + np.array([0.3, -0.4])  # 0.5 m everywhere
    e = em.position_errors(true_xy, est_xy)
    np.testing.assert_allclose(e, 0.5)
    s = em.error_stats(e)
    assert (s.n, s.dropped) == (201, 0)
    assert s.max_m == pytest.approx(0.5)
    assert s.mean_m == pytest.approx(0.5)
    assert s.p95_m == pytest.approx(0.5)
    assert s.rmse_m == pytest.approx(0.5)


def test_known_errors_give_known_rmse_p95_and_max() -> None:
    e = np.array([3.0, 4.0, 0.0, 0.0, math.nan])
    s = em.error_stats(e)
    assert s.dropped == 1
    assert s.n == 4
    assert s.rmse_m == pytest.approx(math.sqrt((9 + 16) / 4))
    assert s.mean_m == pytest.approx(7 / 4)
    assert s.max_m == 4.0
    # numpy's linear percentile of (0, 0, 3, 4) at 95 %: 3 + 0.85 * 1.
    assert s.p95_m == pytest.approx(3.85)


def test_no_finite_errors_is_an_error_not_zero() -> None:
    with pytest.raises(GeometryError, match="no finite errors"):
        em.error_stats([math.nan, math.inf])
    with pytest.raises(GeometryError):
        em.rmse([])


def test_binned_max_and_rms_per_bin() -> None:
    t = np.array([0.0, 1.0, 9.9, 10.0, 25.0, math.nan])
    v = np.array([1.0, 3.0, 2.0, 4.0, 5.0, 7.0])
    tb, vb = em.binned(t, v, 10.0, "max")
    np.testing.assert_allclose(tb, [0.0, 10.0, 20.0])
    np.testing.assert_allclose(vb, [3.0, 4.0, 5.0])
    _, rms = em.binned(t, v, 10.0, "rms")
    assert rms[0] == pytest.approx(math.sqrt((1 + 9 + 4) / 3))
    with pytest.raises(GeometryError, match="reduction"):
        em.binned(t, v, 10.0, "median")


@given(x=finite, y=finite, th=angle, lx=finite, ly=finite, lth=angle)
def test_compose_with_the_start_pose_is_a_rigid_motion(
    x: float, y: float, th: float, lx: float, ly: float, lth: float
) -> None:
    base = (x, y, th)
    local = np.array([[0.0, 0.0, 0.0], [lx, ly, lth]])
    team = em.compose_se2(base, local)
    np.testing.assert_allclose(team[0], [x, y, em.wrap_angle(th)], atol=1e-9)
    # Distances are kept, and the heading turns by the base heading.
    assert math.hypot(*(team[1, :2] - team[0, :2])) == pytest.approx(math.hypot(lx, ly), abs=1e-9)
    assert float(em.wrap_angle(team[1, 2] - th - lth)) == pytest.approx(0.0, abs=1e-9)


def test_compose_quarter_turn_by_hand() -> None:
    team = em.compose_se2((1.0, 2.0, math.pi / 2), [[1.0, 0.0, 0.0], [0.0, 1.0, math.pi / 2]])
    np.testing.assert_allclose(team, [[1.0, 3.0, math.pi / 2], [0.0, 2.0, math.pi]], atol=1e-12)


def test_interp_poses_takes_the_short_way_round() -> None:
    out = em.interp_poses([0.5, 2.0], [0.0, 1.0], [[0.0, 0.0, 3.0], [1.0, 2.0, -3.0]])
    # 3.0 → -3.0 rad is a 0.283 rad turn through π, not a 6 rad turn through 0.
    assert out[0, 0] == pytest.approx(0.5)
    assert out[0, 1] == pytest.approx(1.0)
    assert abs(out[0, 2]) == pytest.approx(math.pi, abs=1e-9)
    np.testing.assert_allclose(out[1, :2], [1.0, 2.0])  # held beyond the end
    with pytest.raises(GeometryError, match="non-decreasing"):
        em.interp_poses([0.0], [1.0, 0.0], [[0, 0, 0], [0, 0, 0]])


# --- Cramér–Rao bound -------------------------------------------------------------------------


def test_crlb_of_three_anchors_120_degrees_apart() -> None:
    # baselines.md §6.2: HᵀH = (3/2)I, RMSE ≥ σ·√(4/3) = 1.155σ.
    a = np.array([[math.cos(k * 2 * math.pi / 3), math.sin(k * 2 * math.pi / 3)] for k in range(3)])
    assert em.crlb_rmse_m(5 * a, (0.0, 0.0), 0.1) == pytest.approx(0.1 * math.sqrt(4 / 3))


def test_crlb_is_infinite_for_collinear_or_too_few_anchors() -> None:
    assert em.crlb_rmse_m([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], (5.0, 0.0), 0.1) == math.inf
    assert em.crlb_rmse_m([[0.0, 0.0]], (5.0, 1.0), 0.1) == math.inf


def test_crlb_series_needs_three_visible_anchors() -> None:
    anchors = np.array([[[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]] * 2)
    pos = np.array([[1.0, 1.0], [1.0, 1.0]])
    visible = np.array([[True, True, True], [True, False, True]])
    bound, valid = em.crlb_series(pos, anchors, visible, 0.1)
    assert valid.tolist() == [True, False]
    assert bound[1] == math.inf
    assert bound[0] == pytest.approx(em.crlb_rmse_m(anchors[0], pos[0], 0.1))
    assert 0.1 < bound[0] < 0.3


# --- maps -------------------------------------------------------------------------------------


def test_image_placed_at_the_true_start_pose_has_no_pixel_error() -> None:
    truth = _room_truth()
    # The image in the start-pose frame of a robot at (1.0, 0.5, 0): limits shift by -start.
    start = (1.0, 0.5, 0.0)
    limits = (-1.0, 3.0 - 1.0, -0.5, 2.0 - 0.5)
    grid = em.grid_from_probability_image(_image_of(truth), limits, start, GridConfig())
    err = compare_maps(grid, truth)
    assert err.absolute_pixel_error == 0


def test_known_offset_gives_known_pixel_error() -> None:
    # A 60 × 40-cell room whose map is placed one cell (5 cm) too far right.
    truth = _room_truth()
    limits = (RES, 3.0 + RES, 0.0, 2.0)
    grid = em.grid_from_probability_image(_image_of(truth), limits, (0.0, 0.0, 0.0))
    err = compare_maps(grid, truth)
    est = np.zeros_like(truth.occupied, dtype=np.int8)  # class per cell: 0 unknown 1 free 2 occ
    shifted = np.zeros_like(truth.occupied)
    shifted[:, 1:] = truth.occupied[:, :-1]
    est[:, 1:] = np.where(shifted[:, 1:], 2, 1)
    est[:, 0] = 0  # nothing of the image covers column 0
    ref = np.where(truth.occupied, 2, 1)
    expected = int(np.count_nonzero(est != ref))
    assert err.absolute_pixel_error == expected
    # By hand: column 0, 40 wall cells now unknown; column 1, 38 free cells now wall;
    # column 59, 38 wall cells now free (the corners stay wall: top and bottom rows).
    assert expected == 40 + 38 + 38
    assert err.normalised == pytest.approx(116 / (40 * 60))


def test_rotated_start_pose_places_a_pixel_where_expected() -> None:
    gray = np.full((20, 20), 255, dtype=np.uint8)
    # Local cell (x 0.5-0.55, y 0.25-0.3) → column 10, row from the top 20 - 1 - 5 = 14.
    gray[14, 10] = 0
    limits = (0.0, 1.0, 0.0, 1.0)
    start = (2.0, 1.0, math.pi / 2)  # local +x is team +y
    grid = em.grid_from_probability_image(gray, limits, start, GridConfig())
    occ, origin = grid.occupancy_dense()
    rows, cols = np.nonzero(occ == 100)
    assert len(rows) == 1
    x = origin[0] + (cols[0] + 0.5) * RES
    y = origin[1] + (rows[0] + 0.5) * RES
    # Local centre (0.525, 0.275) rotated by 90°: (2 - 0.275, 1 + 0.525).
    assert (x, y) == (pytest.approx(1.725, abs=RES), pytest.approx(1.525, abs=RES))


def test_unknown_grey_stays_unknown_and_bad_input_is_refused() -> None:
    gray = np.full((4, 4), 127, dtype=np.uint8)
    grid = em.grid_from_probability_image(gray, (0, 0.2, 0, 0.2), (0, 0, 0))
    assert grid.explored_area_m2() == 0.0
    with pytest.raises(GeometryError, match="limits"):
        em.grid_from_probability_image(gray, (0, 0, 0, 1), (0, 0, 0))
    with pytest.raises(GeometryError, match="image"):
        em.grid_from_probability_image(np.zeros((0, 3)), (0, 1, 0, 1), (0, 0, 0))


def test_replay_error_falls_as_the_room_is_seen_and_thinning_counts() -> None:
    truth = _room_truth()
    angles = np.arange(360) * math.pi / 180

    # Exact ranges from (1.5, 1.0) to the inner faces of the walls (0.05 .. 2.95, 0.05 .. 1.95).
    def ranges_from(x: float, y: float) -> np.ndarray:
        c, s = np.cos(angles), np.sin(angles)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 0, (2.95 - x) / c, np.where(c < 0, (0.05 - x) / c, np.inf))
            ty = np.where(s > 0, (1.95 - y) / s, np.where(s < 0, (0.05 - y) / s, np.inf))
        return np.minimum(tx, ty)

    replay = em.ScanReplay(truth, angles, 3.5, 0.0)
    poses = np.array([[1.5, 1.0, 0.0], [1.52, 1.0, 0.0], [0.8, 1.0, 0.0], [2.2, 1.0, 0.0]])
    scans = np.stack([ranges_from(p[0], p[1]) for p in poses])
    samples = replay.run([0, 1, 2, 3], [0, 0, 0, 1], poses, scans, [0.5, 3.5])
    assert replay.integrated == 3
    assert replay.skipped == 1  # moved 2 cm only
    assert samples[1].absolute_pixel_error < samples[0].absolute_pixel_error
    assert samples[1].explored_area_m2 > samples[0].explored_area_m2
    # Exact poses: what is mapped agrees with the truth up to the wall-face cells.
    assert samples[1].known_error < 0.05


def test_replay_rejects_a_non_finite_pose_by_counting() -> None:
    replay = em.ScanReplay(_room_truth(), np.zeros(1), 3.5)
    assert not replay.add(0, (math.nan, 0.0, 0.0), np.ones(1))
    assert replay.rejected == 1
    assert isinstance(replay.merged(), OccupancyGrid)


# --- truth images, throttling, the agents' rule -----------------------------------------------


def _thick_room() -> np.ndarray:
    """A 20 × 30-cell world: solid rock everywhere except a 10 × 20 room (rows 5-14, cols 5-24)
    and a sealed 2 × 2 pocket (rows 1-2, cols 1-2) no robot can reach."""
    occ = np.ones((20, 30), dtype=bool)
    occ[5:15, 5:25] = False
    occ[1:3, 1:3] = False
    return occ


def test_visible_truth_keeps_reachable_space_and_wall_faces_only() -> None:
    occ = _thick_room()
    # A robot at the centre of cell (row 10, col 10).
    truth = em.visible_truth(occ, RES, (0.0, 0.0), [(10.5 * RES, 10.5 * RES)])
    classes = truth.classes()
    assert int((classes == 0).sum()) == 10 * 20  # the room only, not the pocket
    # The one-cell face around the 10 × 20 room: 12 × 22 − 10 × 20 cells.
    assert int((classes == 100).sum()) == 12 * 22 - 10 * 20
    assert classes[0, 0] == -1  # rock interior
    assert classes[1, 1] == -1  # the sealed pocket
    two = em.visible_truth(occ, RES, (0.0, 0.0), [(10.5 * RES, 10.5 * RES)], wall_cells=2)
    assert int((two.classes() == 100).sum()) == 14 * 24 - 10 * 20


def test_visible_truth_refuses_seeds_in_rock_or_outside() -> None:
    occ = _thick_room()
    with pytest.raises(GeometryError, match="in a wall"):
        em.visible_truth(occ, RES, (0.0, 0.0), [(0.5 * RES, 0.5 * RES)])
    with pytest.raises(GeometryError, match="outside"):
        em.visible_truth(occ, RES, (0.0, 0.0), [(-1.0, 0.2)])


def test_map_of_a_rock_world_is_not_charged_for_the_rock() -> None:
    # A perfect map of the room: against the solid-rock truth every rock cell it cannot see
    # is an error; against the visible truth none is.
    occ = _thick_room()
    truth = em.visible_truth(occ, RES, (0.0, 0.0), [(10.5 * RES, 10.5 * RES)])
    cfg = GridConfig()
    dense = np.zeros(occ.shape, dtype=np.float32)
    classes = truth.classes()
    dense[classes == 0] = -2.0
    dense[classes == 100] = 2.0
    grid = OccupancyGrid.from_dense(dense, (0.0, 0.0), cfg)
    assert compare_maps(grid, truth).absolute_pixel_error == 0
    solid = compare_maps(grid, TruthGrid(occ, RES, (0.0, 0.0)))
    # Rock interior (all occupied minus the faces) and the pocket's 4 free cells.
    n_rock = int(occ.sum()) - (12 * 22 - 10 * 20)
    assert solid.absolute_pixel_error == n_rock + 4


def test_observed_region_restricts_the_truth_to_what_was_seen() -> None:
    occ = _thick_room()
    truth = em.visible_truth(occ, RES, (0.0, 0.0), [(10.5 * RES, 10.5 * RES)])
    dense = np.zeros(occ.shape, dtype=np.float32)
    dense[8:10, 8:12] = -2.0  # a 2 × 4 patch seen free
    grid = OccupancyGrid.from_dense(dense, (0.0, 0.0), GridConfig())
    region = em.observed_region(truth, grid, margin_cells=1)
    assert int(region.sum()) == 4 * 6  # the patch grown by one cell
    seen = em.restrict_truth(truth, region)
    assert int((seen.classes() != -1).sum()) == 4 * 6
    # The patch's own map is then perfect but for the margin ring it did not classify.
    assert compare_maps(grid, seen).absolute_pixel_error == 4 * 6 - 2 * 4
    with pytest.raises(GeometryError, match="region"):
        em.restrict_truth(truth, region[:-1])


def test_throttling_5_hz_to_0_1_hz_keeps_the_scans_at_10_s_steps() -> None:
    t = np.arange(1, 501) * 0.2  # a 5 Hz LiDAR for 100 s: 0.2, 0.4, ..., 100.0 (float noise)
    k = em.throttle_indices(t, 0.1)
    np.testing.assert_allclose(t[k], np.arange(1, 11) * 10.0)
    assert k.shape == (10,)
    assert em.throttle_indices(t, 5.0).shape == (500,)  # its own rate keeps every scan
    with pytest.raises(GeometryError, match="non-decreasing"):
        em.throttle_indices([1.0, 0.5], 0.1)


@given(
    rate=st.floats(min_value=0.05, max_value=2.0),
    dt=st.floats(min_value=0.05, max_value=0.5),
    n=st.integers(min_value=1, max_value=400),
)
def test_throttled_scans_are_one_per_period_and_first_in_it(rate: float, dt: float, n: int) -> None:
    t = np.arange(1, n + 1) * dt
    k = em.throttle_indices(t, rate)
    slots = np.floor(t * rate + 1e-6)
    assert np.unique(slots[k]).size == k.size  # at most one per period
    assert set(slots[k].tolist()) == set(slots[slots >= 1].tolist())  # every period served
    for i in k:
        assert i == 0 or slots[i - 1] < slots[i]  # the first scan of its period


def test_moving_flags_from_the_odometry_twist() -> None:
    odom_t = np.array([0.0, 1.0, 2.0, 3.0])
    twist = np.array([[0.0, 0.0], [0.2, 0.0], [0.0, 0.5], [0.0, 0.0]])
    got = em.moving_at([0.5, 1.5, 2.9, 3.0, 9.0], odom_t, twist)
    assert got.tolist() == [False, True, True, False, False]


def _room_ranges(angles: np.ndarray, x: float, y: float) -> np.ndarray:
    c, s = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (2.95 - x) / c, np.where(c < 0, (0.05 - x) / c, np.inf))
        ty = np.where(s > 0, (1.95 - y) / s, np.where(s < 0, (0.05 - y) / s, np.inf))
    return np.minimum(tx, ty)


def test_agent_rule_takes_every_driving_scan_and_one_per_stop() -> None:
    truth = _room_truth()
    angles = np.arange(360) * math.pi / 180
    # 5 Hz for 60 s: standing at x = 0.5 m for 20 s, driving 1.5 m in 20 s, standing again.
    t = np.arange(1, 301) * 0.2
    x = np.clip(0.5 + 0.075 * (t - 20.0), 0.5, 2.0)
    moving = (t > 20.0) & (t <= 40.0)
    poses = np.c_[x, np.full_like(t, 1.0), np.zeros_like(t)]
    scans = np.stack([_room_ranges(angles, float(p[0]), 1.0) for p in poses])
    who = np.zeros_like(t)

    agent = em.ScanReplay.agent_rule(truth, angles, 3.5)
    agent.run(t, who, poses, scans, [60.0], moving)
    # One scan for the first stop, all 100 driving scans, none more for the second stop
    # (the last driving scan was taken where the robot stopped).
    assert agent.integrated == 1 + 100
    assert agent.skipped == 300 - 101

    # The throttled replay at 0.1 Hz: scans at 10, 20, ..., 60 s; two of them while driving
    # (30 and 40 s), the one at 20 s is the end of the first stop (redundant after 10 s).
    k = em.throttle_indices(t, 0.1)
    lo = em.ScanReplay.agent_rule(truth, angles, 3.5)
    lo.run(t[k], who[k], poses[k], scans[k], [60.0], moving[k])
    assert t[k].tolist() == pytest.approx([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    assert lo.integrated == 3  # 10 s (first), 30 s and 40 s (driving)
    assert lo.skipped == 3


def test_crlb_with_one_sigma_per_anchor_by_hand() -> None:
    # Anchors on +x, +y and -x of the point: F = diag(1/σ₁² + 1/σ₃², 1/σ₂²).
    anchors = np.array([[[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0]]])
    pos = np.zeros((1, 2))
    sig = np.array([[0.1, 0.2, 0.1]])
    bound, valid = em.crlb_series(pos, anchors, np.ones((1, 3), bool), sig)
    assert valid.tolist() == [True]
    assert bound[0] == pytest.approx(math.sqrt(0.01 / 2 + 0.04))
    # One σ for all is the scalar case.
    same, _ = em.crlb_series(pos, anchors, np.ones((1, 3), bool), np.full((1, 3), 0.1))
    assert same[0] == pytest.approx(em.crlb_rmse_m(anchors[0], pos[0], 0.1))
    with pytest.raises(GeometryError, match="sigma"):
        em.crlb_series(pos, anchors, np.ones((1, 3), bool), np.array([[0.1, 0.0, 0.1]]))


@given(
    pts=st.lists(
        st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=5, max_size=5, unique=True
    ),
    sig=st.lists(st.floats(0.01, 1.0), min_size=4, max_size=4),
    vis=st.lists(st.booleans(), min_size=4, max_size=4),
)
def test_crlb_series_equals_the_bound_instant_by_instant(
    pts: list[tuple[float, float]], sig: list[float], vis: list[bool]
) -> None:
    # The vectorised series against teamd.localize.crlb, one instant at a time.
    p = np.array(pts[:1])
    anchors = np.array([pts[1:]])
    visible = np.array([vis])
    bound, valid = em.crlb_series(p, anchors, visible, np.array([sig]))
    sel = np.array(vis)
    want = em.crlb_rmse_m(anchors[0, sel], p[0], np.array(sig)[sel]) if sel.sum() >= 3 else math.inf
    if math.isfinite(want) and want < 1e4:
        assert bound[0] == pytest.approx(want, rel=1e-6)
    elif not math.isfinite(want):
        assert not valid[0]


# --- the bound with the anchors' own errors -------------------------------------------------


def test_second_moment_per_bin_by_hand() -> None:
    t = np.array([0.0, 10.0, 59.0, 60.0, 61.0])
    e = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0], [0.0, 2.0], [0.0, 2.0]])
    m = em.windowed_second_moment(t, e, 60.0)
    # Bin [0, 60): E[x²] = 2/3, E[xy] = 0, E[y²] = 0 (a bias counts, not just the spread).
    for k in (0, 1, 2):
        np.testing.assert_allclose(m[k], [[2 / 3, 0.0], [0.0, 0.0]])
    # Bin [60, 120): a constant 2 m offset in y is a second moment of 4 m².
    np.testing.assert_allclose(m[3], [[0.0, 0.0], [0.0, 4.0]])
    with pytest.raises(GeometryError, match="errors"):
        em.windowed_second_moment(t, e[:3], 60.0)
    with pytest.raises(GeometryError, match="bin_s"):
        em.windowed_second_moment(t, e, 0.0)


def test_anchor_error_counts_only_along_the_line_of_sight() -> None:
    pos = np.zeros((1, 2))
    anchors = np.array([[[5.0, 0.0], [0.0, 5.0]]])
    # Anchor 0 errs 0.3 m rms in x (along its line of sight) and 2 m in y (across it).
    moments = np.zeros((1, 2, 2, 2))
    moments[0, 0] = np.diag([0.09, 4.0])
    sig = em.anchor_range_sigma(pos, anchors, moments, 0.1)
    assert sig[0, 0] == pytest.approx(math.sqrt(0.01 + 0.09))
    assert sig[0, 1] == pytest.approx(0.1)  # a perfect anchor keeps the radio σ
    with pytest.raises(GeometryError, match="disagree"):
        em.anchor_range_sigma(pos, anchors, moments[:, :1], 0.1)


@given(
    pts=st.lists(
        st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=5, max_size=5, unique=True
    ),
    err=st.lists(st.floats(-2, 2), min_size=8, max_size=8),
)
def test_anchor_errors_never_lower_the_bound(
    pts: list[tuple[float, float]], err: list[float]
) -> None:
    p = np.array(pts[:1])
    anchors = np.array([pts[1:]])
    e = np.array(err).reshape(4, 2)
    moments = (e[:, :, None] * e[:, None, :])[None]
    sig = em.anchor_range_sigma(p, anchors, moments, 0.1)
    assert np.all(sig >= 0.1 - 1e-12)
    exact, ok = em.crlb_series(p, anchors, np.ones((1, 4), bool), 0.1)
    folded, ok_a = em.crlb_series(p, anchors, np.ones((1, 4), bool), sig)
    assert ok.tolist() == ok_a.tolist()
    if ok[0] and exact[0] < 1e4:
        assert folded[0] >= exact[0] * (1 - 1e-9)


# --- the curves' class figures --------------------------------------------------------------


def test_class_error_matches_compare_maps_on_a_partly_seen_room() -> None:
    truth = _room_truth()
    grid = OccupancyGrid(GridConfig(resolution_m=RES))
    rng = np.random.default_rng(3)
    angles = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    for _ in range(5):
        pose = (rng.uniform(0.5, 2.5), rng.uniform(0.5, 1.5), rng.uniform(-3, 3))
        grid.integrate_scan(pose, rng.uniform(0.3, 1.5, 90), angles, 3.5)
    want = compare_maps(grid, truth)
    got = em.class_error(truth.classes(), em.classes_on_truth(truth, grid))
    assert got["absolute_pixel_error"] == want.absolute_pixel_error
    assert got["normalised"] == pytest.approx(want.normalised)
    assert got["coverage"] == pytest.approx(want.coverage)
    assert got["known_error"] == pytest.approx(want.known_error)
    assert 0 < got["coverage"] < 1  # a partly seen room, not a trivial case
    with pytest.raises(GeometryError, match="class images"):
        em.class_error(truth.classes(), truth.classes()[:-1])
