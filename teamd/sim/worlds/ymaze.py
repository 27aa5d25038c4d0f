"""A Y-shaped maze (§V, Fig. "ymaze"): branches and obstacles that block line of sight.

Team frame: a 4 m wide stem runs 20 m along +x from the entrance wall at x = 0 to the junction
at (20, 0); two 3.5 m wide arms leave it at ±50° for 25 m. Two baffles make the stem a zig-zag,
and each arm has a free-standing pillar and a baffle. Robots 0 and 2 take the left arm (+50°),
1 and 3 the right one, weaving past the obstacles by waypoints.

The geometry is exported (``STEM``, ``ARMS``, ``OBSTACLES``) so tests can pick point pairs on
either side of every wall and obstacle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from teamd.sim.world import BuiltWorld, RobotStart
from teamd.sim.worlds._raster import Canvas

RESOLUTION_M: Final = 0.05
STEM_LENGTH_M: Final = 20.0
STEM_WIDTH_M: Final = 4.0
ARM_LENGTH_M: Final = 25.0
ARM_WIDTH_M: Final = 3.5
ARM_ANGLE_RAD: Final = math.radians(50.0)
JUNCTION_XY: Final = (STEM_LENGTH_M, 0.0)
JUNCTION_RADIUS_M: Final = 2.0


@dataclass(frozen=True)
class Box:
    """An oriented rectangle: centre, length along ``angle_rad``, width across it."""

    cx: float
    cy: float
    length_m: float
    width_m: float
    angle_rad: float = 0.0

    def point(self, along_m: float, across_m: float) -> tuple[float, float]:
        """A point in the box's own frame (along its length, across it) in the team frame."""
        ca, sa = math.cos(self.angle_rad), math.sin(self.angle_rad)
        return self.cx + along_m * ca - across_m * sa, self.cy + along_m * sa + across_m * ca


def arm_point(side: int, along_m: float, across_m: float) -> tuple[float, float]:
    """A point of arm ``side`` (+1 left, -1 right): distance from the junction, lateral offset.

    Positive ``across_m`` is towards the arm's outer wall (away from the other arm).
    """
    angle = side * ARM_ANGLE_RAD
    ca, sa = math.cos(angle), math.sin(angle)
    nx, ny = -sa * side, ca * side  # outward normal
    jx, jy = JUNCTION_XY
    return jx + along_m * ca + across_m * nx, jy + along_m * sa + across_m * ny


def _arm_box(side: int, along_m: float, across_m: float, length_m: float, width_m: float) -> Box:
    cx, cy = arm_point(side, along_m, across_m)
    return Box(cx, cy, length_m, width_m, side * ARM_ANGLE_RAD)


STEM: Final = Box(STEM_LENGTH_M / 2, 0.0, STEM_LENGTH_M, STEM_WIDTH_M)
ARMS: Final = tuple(
    _arm_box(side, ARM_LENGTH_M / 2, 0.0, ARM_LENGTH_M, ARM_WIDTH_M) for side in (1, -1)
)
_HALF_STEM = STEM_WIDTH_M / 2
_HALF_ARM = ARM_WIDTH_M / 2
OBSTACLES: Final = (
    # Stem baffles from alternate walls to the centre line: a zig-zag with no through view.
    Box(7.75, _HALF_STEM / 2, 1.5, _HALF_STEM),
    Box(13.75, -_HALF_STEM / 2, 1.5, _HALF_STEM),
    # Per arm: a free-standing pillar mid-way, then a baffle on the outer wall.
    *(_arm_box(side, 10.0, 0.0, 1.2, 1.2) for side in (1, -1)),
    *(_arm_box(side, 17.0, _HALF_ARM / 2, 1.5, _HALF_ARM) for side in (1, -1)),
)

# Four robots in a 1 m x 1.2 m rectangle behind the first baffle, facing +x.
STARTS_XY: Final = ((1.0, -0.6), (1.0, 0.6), (2.0, -0.6), (2.0, 0.6))


def route(side: int) -> tuple[tuple[float, float], ...]:
    """Waypoints from the entrance into arm ``side``: round both baffles, inside the pillar."""
    stem = ((5.0, -1.0), (7.75, -1.0), (10.75, 0.0), (13.75, 1.0), (17.5, 0.0), JUNCTION_XY)
    arm = (
        arm_point(side, 5.0, 0.0),
        arm_point(side, 10.0, -1.2),
        arm_point(side, 13.5, -0.6),
        arm_point(side, 17.0, -0.9),
        arm_point(side, ARM_LENGTH_M - 1.5, 0.0),
    )
    return stem + arm


def build(seed: int) -> BuiltWorld:
    """The Y maze; it has no procedural part, so ``seed`` changes nothing."""
    del seed
    far_x = JUNCTION_XY[0] + (ARM_LENGTH_M + 1.0) * math.cos(ARM_ANGLE_RAD) + _HALF_ARM
    far_y = (ARM_LENGTH_M + 1.0) * math.sin(ARM_ANGLE_RAD) + _HALF_ARM + 1.0
    canvas = Canvas(-1.0, -far_y, far_x + 1.0, far_y, RESOLUTION_M)
    canvas.axis_box(0.0, -_HALF_STEM, STEM_LENGTH_M, _HALF_STEM, free=True)
    canvas.disc(*JUNCTION_XY, JUNCTION_RADIUS_M, free=True)
    for arm in ARMS:
        canvas.oriented_box(arm.cx, arm.cy, arm.length_m, arm.width_m, arm.angle_rad, free=True)
    for box in OBSTACLES[:2]:
        canvas.axis_box(
            box.cx - box.length_m / 2,
            box.cy - box.width_m / 2,
            box.cx + box.length_m / 2,
            box.cy + box.width_m / 2,
            free=False,
        )
    for box in OBSTACLES[2:]:
        canvas.oriented_box(box.cx, box.cy, box.length_m, box.width_m, box.angle_rad, free=False)
    robots = []
    for i, (x, y) in enumerate(STARTS_XY):
        side = 1 if i % 2 == 0 else -1
        robots.append(
            RobotStart(
                robot_id=i,
                x_m=x,
                y_m=y,
                theta_rad=0.0,
                target_heading_rad=side * ARM_ANGLE_RAD,
                waypoints=route(side),
            )
        )
    return BuiltWorld(canvas.occupied, RESOLUTION_M, canvas.origin_xy, tuple(robots))
