"""Team initialisation (paper §III-A), the pure part: what the agent's init phase computes.

- :class:`RangeMatrix` gathers the pairwise ranges every robot measures in its first window and
  turns them into the team frame with :func:`teamd.localize.initial_frame` (robot 0 at the
  origin, robot 1 on +y, robot 2 with x > 0). Every robot receives the same ranges, so every
  robot computes the same frame: ids are taken in sorted order.
- :func:`heading_and_handedness` reads a robot's heading, and the frame's handedness, off an
  L-shaped move (forward, a left turn by odometry, forward) trilaterated at its three corners.
  Ranges alone fix the frame only up to a reflection; a left turn that the fixes show turning
  right means the frame is mirrored (x -> -x) with respect to the robots' odometry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from teamd.errors import GeometryError
from teamd.localize import heading_from_motion, initial_frame

__all__ = ["RangeMatrix", "heading_and_handedness", "reflect_x"]

FloatArray = npt.NDArray[np.float64]


class RangeMatrix:
    """Directed pairwise ranges among ``members``; symmetric averaging happens in the frame."""

    def __init__(self, members: Sequence[int]) -> None:
        if len(set(members)) != len(members):
            raise GeometryError(f"duplicate robot ids in {list(members)}")
        self.members = sorted(members)
        self._idx = {rid: i for i, rid in enumerate(self.members)}
        n = len(self.members)
        self._sum = np.zeros((n, n))
        self._cnt = np.zeros((n, n), dtype=np.int64)

    def add(self, robot: int, peer: int, range_m: float) -> bool:
        """Add one averaged range; False (ignored) for unknown robots or invalid ranges."""
        i, j = self._idx.get(robot), self._idx.get(peer)
        if i is None or j is None or i == j or not (math.isfinite(range_m) and range_m > 0):
            return False
        self._sum[i, j] += range_m
        self._cnt[i, j] += 1
        return True

    def matrix(self) -> FloatArray:
        with np.errstate(invalid="ignore", divide="ignore"):
            m = np.where(self._cnt > 0, self._sum / np.maximum(self._cnt, 1), np.nan)
        np.fill_diagonal(m, 0.0)
        return m

    def measured_pairs(self) -> int:
        seen = (self._cnt > 0) | (self._cnt.T > 0)
        return int(np.triu(seen, 1).sum())

    def complete(self) -> bool:
        n = len(self.members)
        return self.measured_pairs() == n * (n - 1) // 2

    def frame(self) -> dict[int, tuple[float, float]]:
        """Team-frame positions of every member (raises GeometryError if under-determined)."""
        pos = initial_frame(self.matrix())
        return {rid: (float(pos[i, 0]), float(pos[i, 1])) for i, rid in enumerate(self.members)}


def reflect_x(xy: tuple[float, float]) -> tuple[float, float]:
    return (-xy[0], xy[1])


def heading_and_handedness(
    p0: Sequence[float], p1: Sequence[float], p2: Sequence[float], turn_rad: float
) -> tuple[float, bool]:
    """Heading at ``p2`` and whether the frame is mirrored, from an L-shaped move.

    The robot drove ``p0 -> p1``, turned ``turn_rad`` counter-clockwise by odometry (> 0), then
    drove ``p1 -> p2``. If the fixes show a clockwise turn, the frame is mirrored; the heading
    returned is then in the reflected frame. The heading is the circular mean of the second
    leg's direction and the first leg's direction plus the turn.
    """
    if not turn_rad > 0.2:
        raise GeometryError(f"the L-move needs a left turn of > 0.2 rad, got {turn_rad}")
    a = np.asarray(p0, dtype=np.float64)
    b = np.asarray(p1, dtype=np.float64)
    c = np.asarray(p2, dtype=np.float64)
    u, v = b - a, c - b
    cross = float(u[0] * v[1] - u[1] * v[0])
    mirrored = cross < 0.0
    if mirrored:
        a, b, c = (np.array([-q[0], q[1]]) for q in (a, b, c))
    h1 = heading_from_motion(a, b) + turn_rad
    h2 = heading_from_motion(b, c)
    heading = math.atan2(math.sin(h1) + math.sin(h2), math.cos(h1) + math.cos(h2))
    return heading, mirrored
