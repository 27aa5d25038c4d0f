"""A lava-tube-like world (§V, Fig. "branches"): an irregular tube that forks into two branches.

Everything irregular is drawn from ``numpy.random.default_rng(seed)`` in a fixed order, so the
same seed gives the same grid bit for bit and another seed another tube of the same kind:

- main tube: 52 m from the entrance (the first 5 m straight along +x, so the start formation
  fits), meandering up to ±20°, 3.2–7.6 m wide with independent left/right walls;
- two branches leaving the main tube's end at ±35° (± a seeded few degrees), 40 m each,
  3–5.6 m wide, meandering up to ±12°;
- wall roughness of ±0.12 m at 0.5–2 m wavelengths, and a few free-standing boulders in the
  wide parts of the main tube, always 0.6 m or more off its centre line.

Robots 0 and 2 follow branch A (the left one), 1 and 3 branch B, by centre-line waypoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from teamd.sim.world import BuiltWorld, RobotStart
from teamd.sim.worlds._raster import Canvas, FloatArray, smooth_noise

RESOLUTION_M: Final = 0.05
MAIN_LENGTH_M: Final = 52.0
BRANCH_LENGTH_M: Final = 40.0
START_XY: Final = (-1.0, 0.0)  # where the main centre line begins (the rounded entrance)
STARTS_XY: Final = ((1.0, -0.5), (1.0, 0.5), (2.0, -0.5), (2.0, 0.5))
WAYPOINT_SPACING_M: Final = 4.0
_STRAIGHT_M: Final = 5.0  # no meander this close to the entrance
_SAMPLE_M: Final = RESOLUTION_M / 2
_ROUGH_M: Final = 0.12
_BOULDER_R_M: Final = 0.5


@dataclass(frozen=True)
class Tube:
    """A dense centre line (k, 2), its arc length (k,) and left/right half-widths (k,)."""

    points_xy: FloatArray
    s_m: FloatArray
    half_left_m: FloatArray
    half_right_m: FloatArray

    def heading_at_end(self) -> float:
        d = self.points_xy[-1] - self.points_xy[-6]
        return math.atan2(float(d[1]), float(d[0]))


def _centre_line(
    rng: np.random.Generator,
    start_xy: tuple[float, float],
    heading_rad: float,
    length_m: float,
    meander_rad: float,
    straight_m: float,
) -> tuple[FloatArray, FloatArray]:
    s = np.arange(0.0, length_m + _SAMPLE_M / 2, _SAMPLE_M)
    ramp = np.clip((s - straight_m) / 6.0, 0.0, 1.0)
    psi = heading_rad + ramp * smooth_noise(rng, s, (15.0, 45.0), meander_rad)
    # Integrate the heading (midpoint rule) into positions.
    mid = np.concatenate([[psi[0]], 0.5 * (psi[1:] + psi[:-1])])
    x = start_xy[0] + np.cumsum(np.cos(mid) * np.r_[0.0, np.diff(s)])
    y = start_xy[1] + np.cumsum(np.sin(mid) * np.r_[0.0, np.diff(s)])
    return np.stack([x, y], axis=1), s


def _walls(
    rng: np.random.Generator, s: FloatArray, mean_m: float, swing_m: float, lo_m: float
) -> tuple[FloatArray, FloatArray]:
    halves = []
    for _ in range(2):
        base = mean_m + smooth_noise(rng, s, (10.0, 30.0), swing_m)
        rough = smooth_noise(rng, s, (0.5, 2.0), _ROUGH_M, terms=6)
        halves.append(np.maximum(base, lo_m) + rough)
    return halves[0], halves[1]


def tubes(seed: int) -> tuple[Tube, Tube, Tube]:
    """The main tube and branches A (left) and B (right) for ``seed``."""
    rng = np.random.default_rng(seed)
    main_xy, main_s = _centre_line(rng, START_XY, 0.0, MAIN_LENGTH_M, math.radians(20), _STRAIGHT_M)
    left, right = _walls(rng, main_s, 2.7, 1.1, 1.6)
    near = main_s < _STRAIGHT_M + 2.0
    left[near] = np.maximum(left[near], 2.0)
    right[near] = np.maximum(right[near], 2.0)
    main = Tube(main_xy, main_s, left, right)
    end = (float(main_xy[-1, 0]), float(main_xy[-1, 1]))
    branches = []
    for side in (1, -1):
        spread = math.radians(35.0) + rng.uniform(-1.0, 1.0) * math.radians(5.0)
        xy, s = _centre_line(
            rng, end, main.heading_at_end() + side * spread, BRANCH_LENGTH_M, math.radians(12), 0.0
        )
        bl, br = _walls(rng, s, 2.1, 0.6, 1.5)
        branches.append(Tube(xy, s, bl, br))
    return main, branches[0], branches[1]


def _boulders(rng: np.random.Generator, main: Tube) -> list[tuple[float, float, float]]:
    """(x, y, r) of boulders in the main tube where a wall is far enough off the centre line."""
    out = []
    for s_nominal in (15.0, 28.0, 41.0):
        s_at = s_nominal + rng.uniform(-3.0, 3.0)
        i = int(np.searchsorted(main.s_m, s_at))
        side = 1 if rng.uniform() < 0.5 else -1
        half = float((main.half_left_m if side > 0 else main.half_right_m)[i])
        offset = half - _BOULDER_R_M - 0.7
        if offset - _BOULDER_R_M < 0.6:
            continue  # too narrow here: keep the passage
        t = main.points_xy[min(i + 1, len(main.s_m) - 1)] - main.points_xy[max(i - 1, 0)]
        t /= float(np.hypot(t[0], t[1]))
        nx, ny = -t[1] * side, t[0] * side
        px, py = main.points_xy[i]
        out.append((float(px + offset * nx), float(py + offset * ny), _BOULDER_R_M))
    return out


def _route(main: Tube, branch: Tube) -> tuple[tuple[float, float], ...]:
    pts = []
    for tube, s_from, s_to in ((main, 6.0, MAIN_LENGTH_M), (branch, 3.0, BRANCH_LENGTH_M - 2.0)):
        for s_at in np.arange(s_from, s_to, WAYPOINT_SPACING_M):
            i = int(np.searchsorted(tube.s_m, s_at))
            pts.append(
                (round(float(tube.points_xy[i, 0]), 3), round(float(tube.points_xy[i, 1]), 3))
            )
    end = branch.points_xy[int(np.searchsorted(branch.s_m, BRANCH_LENGTH_M - 2.0))]
    pts.append((round(float(end[0]), 3), round(float(end[1]), 3)))
    return tuple(pts)


def build(seed: int) -> BuiltWorld:
    """The lava tube for ``seed``."""
    main, branch_a, branch_b = tubes(seed)
    rng = np.random.default_rng([seed, 1])  # boulders: own stream, independent of the tubes
    all_xy = np.concatenate([main.points_xy, branch_a.points_xy, branch_b.points_xy])
    margin = 6.0
    lo = all_xy.min(axis=0) - margin
    hi = all_xy.max(axis=0) + margin
    canvas = Canvas(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), RESOLUTION_M)
    for tube in (main, branch_a, branch_b):
        canvas.tube(tube.points_xy, tube.half_left_m, tube.half_right_m)
    for bx, by, br in _boulders(rng, main):
        canvas.disc(bx, by, br, free=False)
    robots = []
    for i, (x, y) in enumerate(STARTS_XY):
        branch = branch_a if i % 2 == 0 else branch_b
        robots.append(
            RobotStart(
                robot_id=i,
                x_m=x,
                y_m=y,
                theta_rad=0.0,
                target_heading_rad=round(branch.heading_at_end(), 6),
                waypoints=_route(main, branch),
            )
        )
    return BuiltWorld(canvas.occupied, RESOLUTION_M, canvas.origin_xy, tuple(robots))
