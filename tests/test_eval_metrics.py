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
