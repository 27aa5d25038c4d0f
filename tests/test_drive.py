"""The simple drive control: hand-made scans in, twists out (paper §III-C)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from teamd.drive import (
    DriveParams,
    corridor_clearance,
    drive_command,
    drive_commands,
    wrap_angle,
)

ANGLES = np.deg2rad(np.arange(360.0))
P = DriveParams()


def open_scan() -> np.ndarray:
    return np.full(360, np.inf)


def wall_ahead(distance_m: float, half_width_deg: int = 60) -> np.ndarray:
    """A flat wall across the robot's path at ``distance_m``, as a 1° LiDAR sees it."""
    r = open_scan()
    for deg in range(-half_width_deg, half_width_deg + 1):
        r[deg % 360] = distance_m / math.cos(math.radians(deg))
    return r


def test_open_space_drives_at_full_speed_toward_the_target() -> None:
    v, w = drive_command(open_scan(), ANGLES, 0.0, P)
    assert v == pytest.approx(0.22)
    assert w == 0.0


def test_heading_error_turns_proportionally_and_slows_with_cos() -> None:
    v, w = drive_command(open_scan(), ANGLES, 0.5, P)
    assert w == pytest.approx(1.5 * 0.5)
    assert v == pytest.approx(0.22 * math.cos(0.5))
    v, w = drive_command(open_scan(), ANGLES, -0.5, P)
    assert w == pytest.approx(-0.75)


def test_target_behind_turns_in_place_at_the_rate_limit() -> None:
    v, w = drive_command(open_scan(), ANGLES, 3.0, P)
    assert v == 0.0
    assert w == pytest.approx(min(1.5 * 3.0, 2.84))


def test_heading_error_is_wrapped() -> None:
    assert drive_command(open_scan(), ANGLES, 0.3 + 4 * math.pi, P) == pytest.approx(
        drive_command(open_scan(), ANGLES, 0.3, P)
    )


def test_wall_ahead_slows_and_turns_away() -> None:
    v_far, w_far = drive_command(wall_ahead(2.0), ANGLES, 0.0, P)
    assert v_far == pytest.approx(0.22)  # beyond the lookahead: ignored
    assert w_far == 0.0
    v, w = drive_command(wall_ahead(0.45), ANGLES, 0.0, P)
    assert v < 0.22 * 0.5
    assert abs(w) > 0.5  # steering to a free direction, away from straight ahead


def test_obstacle_close_ahead_stops_forward_motion() -> None:
    r = wall_ahead(0.2)  # 0.2 m from the centre: 9.5 cm from the bumper
    v, w = drive_command(r, ANGLES, 0.0, P)
    assert v == 0.0
    assert w != 0.0


def test_obstacle_on_the_left_of_the_path_turns_right() -> None:
    r = open_scan()
    r[0:35] = 0.5  # a block ahead-left, from 0° to 34°
    v, w = drive_command(r, ANGLES, 0.0, P)
    assert w < 0.0
    assert v < 0.22


def test_boxed_in_turns_in_place_toward_the_roomier_side() -> None:
    r = np.full(360, 0.25)
    r[30:150] = 0.45  # the left is a little roomier
    v, w = drive_command(r, ANGLES, 0.0, P)
    assert v == 0.0
    assert w == pytest.approx(0.5 * 2.84)
    r = np.full(360, 0.25)
    r[210:330] = 0.45
    v, w = drive_command(r, ANGLES, 0.0, P)
    assert (v, w) == (0.0, pytest.approx(-0.5 * 2.84))


def test_no_return_values_are_ignored() -> None:
    for junk in (np.nan, np.inf, 0.0, -1.0, 0.01):
        v, w = drive_command(np.full(360, junk), ANGLES, 0.0, P)
        assert (v, w) == (pytest.approx(0.22), 0.0), junk


def test_broken_angles_are_dropped_not_fatal() -> None:
    r = wall_ahead(0.3)
    a = ANGLES.copy()
    a[::2] = np.nan
    v, w = drive_command(r, a, 0.0, P)
    assert math.isfinite(v)
    assert math.isfinite(w)
    assert v < 0.1  # the remaining beams still show the wall


def test_bad_input_is_rejected_with_a_reason() -> None:
    with pytest.raises(ValueError, match="heading_error_rad"):
        drive_command(open_scan(), ANGLES, math.nan, P)
    with pytest.raises(ValueError, match="disagree in shape"):
        drive_command(np.ones(10), ANGLES, 0.0, P)


def test_params_forbid_unknown_keys_and_check_ordering() -> None:
    with pytest.raises(ValidationError, match="extra"):
        DriveParams(max_speed=1.0)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="stop_distance_m"):
        DriveParams(stop_distance_m=1.0, slow_distance_m=0.5)


def test_limits_come_from_params() -> None:
    slow = DriveParams(max_v_mps=0.1, max_w_radps=0.5)
    v, w = drive_command(open_scan(), ANGLES, 2.0, slow)
    assert w == pytest.approx(0.5)
    v, w = drive_command(open_scan(), ANGLES, 0.0, slow)
    assert v == pytest.approx(0.1)


def test_corridor_clearance_counts_only_points_in_the_strip() -> None:
    pts = np.array([[1.0, 0.0], [0.5, 0.3], [-0.2, 0.0]])
    out = corridor_clearance(pts, np.array([0.0, math.pi / 2, math.pi]), 0.15)
    assert out[0] == pytest.approx(1.0)  # (0.5, 0.3) is outside the 0.15 m strip
    assert out[1] == math.inf
    assert out[2] == pytest.approx(0.2)


def test_wrap_angle_range() -> None:
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(-3 * math.pi / 2) == pytest.approx(math.pi / 2)


def random_scan(seed: int) -> np.ndarray:
    """A cluttered 1° scan: walls at random distances plus junk values (seeded)."""
    rng = np.random.default_rng(seed)
    r = np.full(360, np.inf)
    for _ in range(int(rng.integers(0, 6))):
        start, width = int(rng.integers(0, 360)), int(rng.integers(1, 120))
        idx = np.arange(start, start + width) % 360
        r[idx] = rng.uniform(0.05, 3.0) + rng.normal(0.0, 0.01, idx.size)
    junk = rng.random(360) < 0.05
    r[junk] = rng.choice([np.nan, np.inf, -1.0, 0.0], size=int(junk.sum()))
    return r


seeds = st.integers(min_value=0, max_value=2**32 - 1)
errors = st.floats(min_value=-20.0, max_value=20.0)


@given(seeds, errors)
def test_twist_is_bounded_finite_and_deterministic(seed: int, err: float) -> None:
    r = random_scan(seed)
    v, w = drive_command(r, ANGLES, err, P)
    assert 0.0 <= v <= P.max_v_mps
    assert abs(w) <= P.max_w_radps
    assert math.isfinite(v)
    assert math.isfinite(w)
    assert drive_command(r, ANGLES, err, P) == (v, w)


@given(seeds, errors)
def test_never_drives_forward_into_a_close_obstacle(seed: int, err: float) -> None:
    r = random_scan(seed)
    with np.errstate(invalid="ignore"):
        x = r * np.cos(ANGLES)
        y = r * np.sin(ANGLES)
        valid = np.isfinite(r) & (r >= P.min_valid_range_m)
    strip = P.robot_radius_m + P.side_margin_m
    blocking = valid & (x > 0) & (np.abs(y) < strip) & (x - P.robot_radius_m <= P.stop_distance_m)
    v, _ = drive_command(r, ANGLES, err, P)
    if blocking.any():
        assert v == 0.0


@given(st.lists(st.tuples(seeds, errors), min_size=1, max_size=6))
def test_batch_equals_one_robot_at_a_time(cases: list[tuple[int, float]]) -> None:
    ranges = np.stack([random_scan(seed) for seed, _ in cases])
    errs = np.array([err for _, err in cases])
    v, w = drive_commands(ranges, ANGLES, errs, P)
    for b, (_, err) in enumerate(cases):
        one = drive_command(ranges[b], ANGLES, err, P)
        assert (v[b], w[b]) == pytest.approx(one, abs=1e-12)


def test_batch_rejects_mismatched_input() -> None:
    with pytest.raises(ValueError, match="heading errors"):
        drive_commands(np.ones((2, 360)), ANGLES, [0.0], P)
    with pytest.raises(ValueError, match="robots, beams"):
        drive_commands(np.ones(360), ANGLES, [0.0], P)


@given(seeds, errors)
def test_detour_is_the_clear_candidate_nearest_the_target(seed: int, err: float) -> None:
    # Brute force over every candidate direction against the chunked search.
    from teamd.drive import _best_free_direction

    r = random_scan(seed)
    ok = (r >= P.min_valid_range_m) & (r <= 1.0)
    pts = np.column_stack((r[ok] * np.cos(ANGLES[ok]), r[ok] * np.sin(ANGLES[ok])))
    target = wrap_angle(err)
    offsets = np.arange(P.n_candidates) * 2 * math.pi / P.n_candidates
    offsets = np.where(offsets >= math.pi, offsets - 2 * math.pi, offsets)
    cands = (target + offsets + math.pi) % (2 * math.pi) - math.pi
    half = P.robot_radius_m + P.side_margin_m
    clear = corridor_clearance(pts, cands, half) - P.robot_radius_m >= P.safety_distance_m
    got = _best_free_direction(pts, target, half, P)
    if not clear.any():
        assert got is None
    else:
        cost = np.where(clear, np.abs(offsets) + 1e-9 * (offsets < 0), np.inf)
        assert got == pytest.approx(cands[int(np.argmin(cost))], abs=1e-12)
