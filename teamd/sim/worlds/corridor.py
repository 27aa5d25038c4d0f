"""The paper's "infinite corridor" (§V, Fig. "infinite"): long, straight, featureless.

Team frame: the corridor axis is +x along y = 0; free space is ``[0, LENGTH_M] x [-1.5, 1.5]``
with 0.5 m of rock around it (an end wall behind the start and at the far end).
"""

from __future__ import annotations

from typing import Final

from teamd.sim.world import BuiltWorld, RobotStart
from teamd.sim.worlds._raster import Canvas

RESOLUTION_M: Final = 0.05
WIDTH_M: Final = 3.0
LENGTH_M: Final = 150.0
WALL_M: Final = 0.5

# A 1 m square of four robots near the entrance: no three collinear, all facing +x.
STARTS_XY: Final = ((1.0, -0.5), (1.0, 0.5), (2.0, -0.5), (2.0, 0.5))


def build(seed: int) -> BuiltWorld:
    """The corridor; it has no procedural part, so ``seed`` changes nothing."""
    del seed
    half = WIDTH_M / 2
    canvas = Canvas(-WALL_M, -half - WALL_M, LENGTH_M + WALL_M, half + WALL_M, RESOLUTION_M)
    canvas.axis_box(0.0, -half, LENGTH_M, half, free=True)
    robots = tuple(
        RobotStart(robot_id=i, x_m=x, y_m=y, theta_rad=0.0, target_heading_rad=0.0)
        for i, (x, y) in enumerate(STARTS_XY)
    )
    return BuiltWorld(canvas.occupied, RESOLUTION_M, canvas.origin_xy, robots)
