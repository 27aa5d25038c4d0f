"""The paper's "simple drive control" (§III-C): follow a target direction, avoid obstacles.

Pure: one LiDAR scan and a heading error in, one twist ``(v_mps, w_radps)`` out. No state, no
clock, no devices, so real robots and the simulator run the same code and tests use hand-made
scans.

The controller is a small vector-field-histogram. Every candidate direction ``c`` (robot frame,
``n_candidates`` of them around the circle) gets a *corridor clearance*: how far the robot's
footprint (a strip of half-width ``robot_radius_m + side_margin_m``) could travel along ``c``
before touching a LiDAR return. Among the directions whose clearance is at least
``safety_distance_m`` the one closest to the target heading wins; the turn rate steers toward it
and the forward speed falls linearly from ``max_v_mps`` at ``slow_distance_m`` of clearance
straight ahead to zero at ``stop_distance_m``, and with ``cos`` of the remaining turn, so the robot
turns in place rather than sweeping its body into a wall. When no direction is clear the robot
turns in place toward the side with more room.

TDMA gating (stop outside the window and in its buffer) belongs to the caller: it simply
commands ``(0, 0)`` when ``TdmaSchedule.is_moving`` is false.
"""

from __future__ import annotations

import functools
import math
from typing import Annotated

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["DriveParams", "corridor_clearance", "drive_command", "drive_commands", "wrap_angle"]

FloatArray = npt.NDArray[np.float64]


class DriveParams(BaseModel):
    """Gains and distances of the simple drive control (TurtleBot3 Burger defaults)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_v_mps: Annotated[float, Field(gt=0)] = 0.22
    max_w_radps: Annotated[float, Field(gt=0)] = 2.84
    # Proportional heading gain; with a 5 Hz scan (0.2 s latency) 1.5/s keeps k·dt well below 1.
    heading_gain_per_s: Annotated[float, Field(gt=0)] = 1.5
    robot_radius_m: Annotated[float, Field(gt=0)] = 0.105
    side_margin_m: Annotated[float, Field(ge=0)] = 0.05
    # Clearance (beyond the robot's radius) below which the robot no longer moves forward.
    stop_distance_m: Annotated[float, Field(ge=0)] = 0.10
    # A direction counts as free when its corridor is clear for this far.
    safety_distance_m: Annotated[float, Field(gt=0)] = 0.45
    # Full speed only with this much clearance straight ahead.
    slow_distance_m: Annotated[float, Field(gt=0)] = 0.8
    n_candidates: Annotated[int, Field(ge=8, le=720)] = 72
    # Returns nearer than this are the sensor's dead zone or the robot itself: ignored.
    min_valid_range_m: Annotated[float, Field(ge=0)] = 0.05
    # Fraction of max_w_radps used to turn in place when boxed in.
    escape_turn_fraction: Annotated[float, Field(gt=0, le=1)] = 0.5

    @model_validator(mode="after")
    def _distances_ordered(self) -> DriveParams:
        if not self.stop_distance_m < self.slow_distance_m:
            raise ValueError(
                f"stop_distance_m ({self.stop_distance_m}) must be below "
                f"slow_distance_m ({self.slow_distance_m})"
            )
        return self


def wrap_angle(angle_rad: float) -> float:
    """Wrap to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def corridor_clearance(
    points_xy: FloatArray, directions_rad: FloatArray, half_width_m: float
) -> FloatArray:
    """Free travel (m, from the robot's centre) along each direction for a strip of half-width.

    ``points_xy`` (n, 2) obstacle points in the robot frame, ``directions_rad`` (c,). A point
    blocks direction ``c`` when it lies ahead (along > 0) within the strip (|across| <
    half_width); the clearance is the smallest such ``along``, ``inf`` when none blocks.
    """
    c = np.cos(directions_rad)[:, None]
    s = np.sin(directions_rad)[:, None]
    along = c * points_xy[None, :, 0] + s * points_xy[None, :, 1]
    across = -s * points_xy[None, :, 0] + c * points_xy[None, :, 1]
    blocked = (along > 0.0) & (np.abs(across) < half_width_m)
    out: FloatArray = np.where(blocked, along, np.inf).min(axis=1, initial=np.inf)
    return out


def drive_command(
    scan_ranges_m: npt.ArrayLike,
    scan_angles_rad: npt.ArrayLike,
    heading_error_rad: float,
    params: DriveParams | None = None,
) -> tuple[float, float]:
    """Twist toward the target heading that keeps clear of the LiDAR's returns.

    ``scan_ranges_m`` (n,) and ``scan_angles_rad`` (n,) in the robot frame (CCW, 0 = forward);
    NaN, inf, zero and negative ranges mean "no return". ``heading_error_rad`` is target heading
    minus current heading (any real; wrapped here). Returns ``(v_mps, w_radps)`` with
    ``0 <= v <= max_v_mps`` and ``|w| <= max_w_radps``; never NaN.
    """
    p = params if params is not None else DriveParams()
    if not math.isfinite(heading_error_rad):
        raise ValueError(f"heading_error_rad must be finite, got {heading_error_rad}")
    ranges = np.asarray(scan_ranges_m, dtype=np.float64).ravel()
    angles = np.asarray(scan_angles_rad, dtype=np.float64).ravel()
    if ranges.shape != angles.shape:
        raise ValueError(
            f"scan ranges and angles disagree in shape: {ranges.shape} vs {angles.shape}"
        )
    target = wrap_angle(heading_error_rad)

    # Only returns that could matter for this decision: nearer than the corridor we look down.
    lookahead_m = max(p.slow_distance_m, p.safety_distance_m) + p.robot_radius_m
    # NaN compares false and inf exceeds the lookahead, so no-return beams drop out here, and
    # so do beams with a broken angle: they cannot be placed, and a drive must not crash.
    near = (ranges >= p.min_valid_range_m) & (ranges <= lookahead_m) & np.isfinite(angles)
    r = ranges[near]
    a = angles[near]
    half_width = p.robot_radius_m + p.side_margin_m
    w_limit = p.max_w_radps

    steer = target
    front_free_m = math.inf
    if r.size:
        points = np.column_stack((r * np.cos(a), r * np.sin(a)))
        free_m = corridor_clearance(points, np.array([target, 0.0]), half_width)
        front_free_m = float(free_m[1]) - p.robot_radius_m
        if free_m[0] - p.robot_radius_m < p.safety_distance_m:
            choice = _best_free_direction(points, target, half_width, p)
            if choice is None:
                left_m, right_m = corridor_clearance(
                    points, np.array([math.pi / 2, -math.pi / 2]), half_width
                )
                # Ties turn left so the same scan always gives the same escape.
                sign = 1.0 if left_m >= right_m else -1.0
                return 0.0, sign * p.escape_turn_fraction * w_limit
            steer = choice

    w = min(max(p.heading_gain_per_s * steer, -w_limit), w_limit)
    span = p.slow_distance_m - p.stop_distance_m
    speed_frac = min(max((front_free_m - p.stop_distance_m) / span, 0.0), 1.0)
    v = p.max_v_mps * speed_frac * max(math.cos(steer), 0.0)
    return float(v), float(w)


@functools.lru_cache(maxsize=8)
def _offsets_by_preference(n_candidates: int) -> FloatArray:
    """Candidate offsets from the target, best first: smaller turns, then left before right."""
    step = 2.0 * math.pi / n_candidates
    offsets = np.arange(n_candidates, dtype=np.float64) * step
    offsets = np.where(offsets >= math.pi, offsets - 2.0 * math.pi, offsets)
    cost = np.abs(offsets) + 1e-9 * (offsets < 0)
    out: FloatArray = offsets[np.argsort(cost, kind="stable")]
    out.setflags(write=False)
    return out


def _best_free_direction(
    points_xy: FloatArray, target_rad: float, half_width_m: float, p: DriveParams
) -> float | None:
    """The free direction (robot frame) closest to the target, None when none is free.

    Candidates sit on a grid anchored at the target, so "straight to target" is always one.
    Of two mirror-image offsets the left one wins, so the choice is the same from scan to
    scan (the controller keeps no state to hold it otherwise). They are tried best first in
    growing chunks: a robot usually needs only a small detour, and the first chunk holding a
    free direction holds the best one.
    """
    offsets = _offsets_by_preference(p.n_candidates)
    lo = 0
    for hi in (9, 33, offsets.size):
        chunk = (target_rad + offsets[lo:hi] + math.pi) % (2.0 * math.pi) - math.pi
        free_m = corridor_clearance(points_xy, chunk, half_width_m)
        clear = np.flatnonzero(free_m - p.robot_radius_m >= p.safety_distance_m)
        if clear.size:
            return float(chunk[clear[0]])
        lo = hi
    return None


def drive_commands(
    scan_ranges_m: npt.ArrayLike,
    scan_angles_rad: npt.ArrayLike,
    heading_errors_rad: npt.ArrayLike,
    params: DriveParams | None = None,
) -> tuple[FloatArray, FloatArray]:
    """:func:`drive_command` for ``b`` robots at once: ranges (b, n), angles (n,) or (b, n).

    Returns ``(v_mps, w_radps)``, each (b,), equal to the one-robot results (to rounding).
    The common case, a clear way toward the target, is done for all robots together; robots
    whose target direction is blocked take the one-robot path.
    """
    p = params if params is not None else DriveParams()
    ranges = np.asarray(scan_ranges_m, dtype=np.float64)
    if ranges.ndim != 2:
        raise ValueError(f"scan ranges must be (robots, beams), got shape {ranges.shape}")
    angles = np.broadcast_to(np.asarray(scan_angles_rad, dtype=np.float64), ranges.shape)
    errors = np.asarray(heading_errors_rad, dtype=np.float64).reshape(-1)
    if errors.shape[0] != ranges.shape[0]:
        raise ValueError(f"{ranges.shape[0]} scans but {errors.shape[0]} heading errors")
    if not np.isfinite(errors).all():
        raise ValueError("heading errors must be finite")
    target = (errors + math.pi) % (2.0 * math.pi) - math.pi
    lookahead_m = max(p.slow_distance_m, p.safety_distance_m) + p.robot_radius_m
    near = (ranges >= p.min_valid_range_m) & (ranges <= lookahead_m) & np.isfinite(angles)
    r = np.where(near, ranges, 0.0)
    x = r * np.cos(angles)
    y = r * np.sin(angles)
    half_width = p.robot_radius_m + p.side_margin_m
    c = np.cos(target)[:, None]
    s = np.sin(target)[:, None]
    along_t = c * x + s * y
    across_t = -s * x + c * y
    free_t = np.where(near & (along_t > 0.0) & (np.abs(across_t) < half_width), along_t, np.inf)
    free_0 = np.where(near & (x > 0.0) & (np.abs(y) < half_width), x, np.inf)
    target_free_m = free_t.min(axis=1) - p.robot_radius_m
    front_free_m = free_0.min(axis=1) - p.robot_radius_m

    w_limit = p.max_w_radps
    w = np.clip(p.heading_gain_per_s * target, -w_limit, w_limit)
    span = p.slow_distance_m - p.stop_distance_m
    speed_frac = np.clip((front_free_m - p.stop_distance_m) / span, 0.0, 1.0)
    v = p.max_v_mps * speed_frac * np.maximum(np.cos(target), 0.0)
    for b in np.flatnonzero(target_free_m < p.safety_distance_m):
        v[b], w[b] = drive_command(ranges[b], angles[b], float(errors[b]), p)
    return v, w
