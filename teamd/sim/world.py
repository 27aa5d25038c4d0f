"""Simulated worlds: ground-truth occupancy, exact raycasts, line of sight, scenarios.

A :class:`World` is a boolean occupancy grid (the truth the LiDAR and UWB simulators see) plus
the scenario that runs in it: robot start poses, target directions and the run length. Worlds
come from :func:`load_world`: a built-in name (``corridor``, ``ymaze``, ``lavatube``; the three
environments of the paper's §V) or a scenario TOML that names a ROS map_server map.

Geometry conventions (team frame, metres, radians counter-clockwise from +x):

- ``occupied[r, c]`` covers ``[ox + c*res, ox + (c+1)*res) x [oy + r*res, oy + (r+1)*res)``
  with ``origin_xy = (ox, oy)``; row index is y. Everything outside the grid counts as occupied
  (closed worlds).
- A beam hits the first occupied cell whose interior it enters (or, for a beam running exactly
  along a cell edge, the cell that the half-open convention above gives). The range is the
  distance to that cell's boundary, exact up to floating point (about 1e-6 m). A beam that
  starts inside an occupied cell reads 0; one that hits nothing within ``max_range_m`` reads
  ``inf``.

Two exact raycasters, chosen per origin, give the same ranges:

- a *wall-face sweep* for a LiDAR revolution (a full circle of evenly spaced beams from a free
  cell): the occupied cells that touch free space near the robot are looked up in square
  tiles, each is intersected (slab method) with only the beams inside the angle it subtends,
  and every beam keeps its nearest entry. Cost follows the wall length in range, with a fixed
  number of numpy calls per batch, so ``raycast_many`` amortises them over many robots.
- *sphere tracing with an exact finish* for any other beam set (line of sight, odd scans): a
  beam moves to where it leaves its cell plus the smallest distance from any point of that
  cell to any occupied cell (:func:`_cell_clearance_m`, one distance transform). That is a
  long stride in the open and an exact cell-by-cell walk next to walls; no stride can pass
  through an occupied cell, which is what makes it exact rather than sampled.

A beam that clips a cell corner by less than about a nanometre may or may not count as
entering it (either is right within rounding).
"""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Final

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from scipy import ndimage

from teamd.errors import ConfigError, GeometryError

__all__ = [
    "BUILTIN_WORLDS",
    "ROBOT_RADIUS_M",
    "RobotStart",
    "Scenario",
    "World",
    "builtin_worlds",
    "load_world",
]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

BUILTIN_WORLDS: Final = ("corridor", "ymaze", "lavatube")
ROBOT_RADIUS_M: Final = 0.105  # TurtleBot3 Burger footprint (≈ 0.21 m across)
DEFAULT_DURATION_S: Final = 1500.0  # the paper's 25 simulated minutes (§V)

# Beam state is nudged this far past a cell boundary so that truncation lands in the next cell;
# hits report the un-nudged distance.
_NUDGE_M: Final = 1e-9
# Larger than the rounding of a cell coordinate (ulp of 65536 is 1.5e-11), far below a cell.
_EDGE_BIAS_CELLS: Final = 1e-8
# Clearances are stored as float32; shaving this keeps every stride conservative.
_CLEARANCE_SHAVE_M: Final = 1e-6
# Scan sweep: tile side in cells, the range beyond which marching is cheaper, and how far beam
# angles may stray from an even spacing for a scan to count as one.
_TILE_CELLS: Final = 8
_SWEEP_MAX_RANGE_CELLS: Final = 400
_SWEEP_ANGLE_TOL_RAD: Final = 1e-9
_TILE_MARGIN: Final = -(-(_SWEEP_MAX_RANGE_CELLS + 1) // _TILE_CELLS) + 2
# Direction components below this are flat (no division blows up); the sweep stands in a tiny
# positive slope for them, which gives the same half-open rule as the march.
_FLAT_COMPONENT: Final = 1e-200
_FLAT_SLOPE: Final = 1e-300
_HALF_DIAG: Final = math.sqrt(0.5) * (1.0 + 1e-9)  # a cell's circumradius, in cells, rounded up
# Extra robots (n_robots > scenario) keep this much from walls and from each other.
_FORMATION_SPACING_M: Final = 0.8
_FORMATION_WALL_MARGIN_M: Final = 0.25
# Beyond this many cells from the nearest wall, free_space_clearance answers from the table
# rather than an exact local search (error bound documented there).
_EXACT_CLEARANCE_WINDOW_CELLS: Final = 40


@dataclass(frozen=True)
class RobotStart:
    """One robot of a scenario: start pose and where the simple drive control should head.

    ``waypoints`` (optional) is a route in the team frame; the robot visits them in order and
    then keeps driving along ``target_heading_rad``. Empty means: follow the heading from the
    start.
    """

    robot_id: int
    x_m: float
    y_m: float
    theta_rad: float
    target_heading_rad: float
    waypoints: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Scenario:
    """The robots that run in a world and for how long (paper default 25 min = 1500 s)."""

    world_name: str
    robots: tuple[RobotStart, ...]
    duration_s: float = DEFAULT_DURATION_S


@dataclass(frozen=True)
class _Beams:
    """Per-beam inputs of the core raycaster, all (k,)."""

    x_m: FloatArray
    y_m: FloatArray
    cos: FloatArray
    sin: FloatArray
    max_range_m: FloatArray


class World:
    """Ground truth of one simulated environment and the scenario that runs in it.

    Attributes:
        name: world name (built-in name or the scenario's).
        occupied: bool (H, W), read-only; row = y, column = x (see the module docstring).
        resolution_m: cell side (0.05 m for the built-ins).
        origin_xy: team-frame coordinates of the lower-left corner of cell (0, 0).
        scenario: robots, their targets and the run length.
        seed: the seed the world was generated with (procedural walls).
    """

    def __init__(
        self,
        name: str,
        occupied: npt.ArrayLike,
        resolution_m: float,
        origin_xy: tuple[float, float],
        scenario: Scenario,
        seed: int = 0,
    ) -> None:
        occ = np.array(occupied, dtype=np.bool_, copy=True)
        if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
            raise ConfigError(f"world {name!r}: occupancy must be a non-empty (H, W) array")
        if not (math.isfinite(resolution_m) and resolution_m > 0):
            raise ConfigError(f"world {name!r}: resolution_m must be finite and > 0")
        ox, oy = float(origin_xy[0]), float(origin_xy[1])
        if not (math.isfinite(ox) and math.isfinite(oy)):
            raise ConfigError(f"world {name!r}: origin_xy must be finite, got {origin_xy!r}")
        occ.setflags(write=False)
        self.name = name
        self.occupied: BoolArray = occ
        self.resolution_m = float(resolution_m)
        self.origin_xy = (ox, oy)
        self.scenario = scenario
        self.seed = seed

        # Padded by one occupied cell on every side, so beams stop at the map edge and every
        # lookup of a beam still inside the world is in bounds.
        padded = np.ones((occ.shape[0] + 2, occ.shape[1] + 2), dtype=np.bool_)
        padded[1:-1, 1:-1] = occ
        self._padded = padded
        self._wp = padded.shape[1]
        clearance = _cell_clearance_m(padded, self.resolution_m)
        self._clearance_m = clearance  # float64 (H+2, W+2), 0 on occupied cells
        # Stride table: clearance (shaved, plus the nudge) on free cells, -1 on occupied ones.
        stride = np.where(
            padded, -1.0, np.maximum(clearance - _CLEARANCE_SHAVE_M, 0.0) + _NUDGE_M
        ).astype(np.float32)
        self._stride_flat = stride.ravel()

        # Wall-face cells (occupied with a free 8-neighbour: the only cells a beam coming from
        # free space can enter first), bucketed into square tiles so a scan visits only the
        # faces near its robot. Stored as lower-left corners in padded cells, sorted by tile.
        face = padded & ndimage.binary_dilation(~padded, structure=np.ones((3, 3), dtype=bool))
        face_r, face_c = np.nonzero(face)
        # A margin of empty tiles lets a scan's tile window run off the map unchecked.
        self._n_tile_c = self._wp // _TILE_CELLS + 1 + 2 * _TILE_MARGIN
        self._n_tile_r = padded.shape[0] // _TILE_CELLS + 1 + 2 * _TILE_MARGIN
        tile = (face_r // _TILE_CELLS + _TILE_MARGIN) * self._n_tile_c + (
            face_c // _TILE_CELLS + _TILE_MARGIN
        )
        order = np.argsort(tile, kind="stable")
        self._face_c = face_c[order].astype(np.float64)
        self._face_r = face_r[order].astype(np.float64)
        self._tile_start = np.searchsorted(
            tile[order], np.arange(self._n_tile_c * self._n_tile_r + 1)
        )

    def __repr__(self) -> str:
        h, w = self.occupied.shape
        return (
            f"World({self.name!r}, {w}x{h} cells at {self.resolution_m} m, "
            f"origin={self.origin_xy}, robots={len(self.scenario.robots)}, seed={self.seed})"
        )

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the grid in metres."""
        h, w = self.occupied.shape
        ox, oy = self.origin_xy
        return ox, oy, ox + w * self.resolution_m, oy + h * self.resolution_m

    # --- raycasting -------------------------------------------------------------------------

    def raycast(
        self, x: float, y: float, angles_rad: npt.ArrayLike, max_range_m: float
    ) -> FloatArray:
        """Ranges (n,) from ``(x, y)`` along world-frame ``angles_rad`` (n,).

        Each range is the distance to the first occupied cell, ``inf`` where nothing is hit
        within ``max_range_m``, and 0 when ``(x, y)`` is inside an occupied cell or outside the
        map. Raises :class:`GeometryError` on non-finite input or ``max_range_m <= 0``.
        """
        angles = np.asarray(angles_rad, dtype=np.float64)
        if angles.ndim != 1:
            raise GeometryError(f"raycast: angles_rad must be 1-D, got shape {angles.shape}")
        x, y, max_r = float(x), float(y), float(max_range_m)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise GeometryError(f"raycast: non-finite origin ({x}, {y})")
        n = angles.shape[0]
        # The common case, one LiDAR revolution, goes straight to the sweep with scalar checks.
        if n >= 8 and max_r / self.resolution_m <= _SWEEP_MAX_RANGE_CELLS and math.isfinite(max_r):
            u = (x - self.origin_xy[0]) / self.resolution_m + 1.0
            v = (y - self.origin_xy[1]) / self.resolution_m + 1.0
            a0 = float(angles[0])
            step = (float(angles[-1]) - a0) / (n - 1)
            hp, wp = self._padded.shape
            if (
                max_r > 0
                and 0 <= u < wp
                and 0 <= v < hp
                and not self._padded[int(v), int(u)]
                and abs(step * n - 2 * math.pi) <= _SWEEP_ANGLE_TOL_RAD * n
                and float(np.abs(angles - (a0 + step * _arange(n))).max()) <= _SWEEP_ANGLE_TOL_RAD
            ):
                rows = angles[None, :]
                scan: FloatArray = self._sweep(
                    np.array([u]), np.array([v]), np.array([a0]), np.cos(rows), np.sin(rows), max_r
                )[0]
                return scan
        marched: FloatArray = self.raycast_many(
            np.array([x]), np.array([y]), angles[None, :], max_r
        )[0]
        return marched

    def raycast_many(
        self,
        xs: npt.ArrayLike,
        ys: npt.ArrayLike,
        angles_rad: npt.ArrayLike,
        max_range_m: float,
    ) -> FloatArray:
        """Ranges (m, n) for m origins ``xs`` (m,), ``ys`` (m,) at once.

        ``angles_rad`` is world-frame, either (n,) shared by all origins or (m, n) per origin
        (typically ``theta[:, None] + beam_angles[None, :]``). Semantics as :meth:`raycast`.
        A full circle of evenly spaced counter-clockwise beams (a LiDAR revolution) takes the
        fast wall-face sweep; any other beam set is marched. Both are exact.
        """
        x = np.asarray(xs, dtype=np.float64)
        y = np.asarray(ys, dtype=np.float64)
        a = np.asarray(angles_rad, dtype=np.float64)
        if x.ndim != 1 or y.shape != x.shape:
            raise GeometryError(
                f"raycast_many: xs and ys must be equal-length 1-D, got {x.shape}, {y.shape}"
            )
        m = x.shape[0]
        if a.ndim == 1:
            a = np.broadcast_to(a, (m, a.shape[0]))
        elif a.ndim != 2 or a.shape[0] != m:
            raise GeometryError(
                f"raycast_many: angles_rad must be (n,) or ({m}, n), got shape {a.shape}"
            )
        if not (_all_finite(x) and _all_finite(y)):
            raise GeometryError("raycast_many: non-finite origin coordinate")
        if not _all_finite(a):
            raise GeometryError("raycast_many: non-finite beam angle")
        max_r = float(max_range_m)
        if not (math.isfinite(max_r) and max_r > 0):
            raise GeometryError(f"raycast_many: max_range_m must be finite and > 0, got {max_r}")
        n = a.shape[1]
        if m == 0 or n == 0:
            return np.empty((m, n), dtype=np.float64)
        cos = np.cos(a)
        sin = np.sin(a)
        res = self.resolution_m
        u = (x - self.origin_xy[0]) / res + 1.0  # padded-grid coordinates, in cells
        v = (y - self.origin_xy[1]) / res + 1.0
        sweep = self._sweepable(u, v, a, max_r)
        if sweep.all():
            return self._sweep(u, v, a[:, 0], cos, sin, max_r)
        out = np.empty((m, n))
        if sweep.any():
            out[sweep] = self._sweep(u[sweep], v[sweep], a[sweep, 0], cos[sweep], sin[sweep], max_r)
        rest = ~sweep
        k = int(np.count_nonzero(rest))
        beams = _Beams(
            x_m=np.repeat(x[rest], n),
            y_m=np.repeat(y[rest], n),
            cos=cos[rest].ravel(),
            sin=sin[rest].ravel(),
            max_range_m=np.full(k * n, max_r),
        )
        out[rest] = self._cast(beams).reshape(k, n)
        return out

    def _sweepable(self, u: FloatArray, v: FloatArray, a: FloatArray, max_r: float) -> BoolArray:
        """Origins (padded cells) whose scan :meth:`_sweep` takes: a full circle of evenly
        spaced counter-clockwise beams from a free cell, within the range tiles pay off for."""
        m, n = a.shape
        if n < 8 or max_r / self.resolution_m > _SWEEP_MAX_RANGE_CELLS:
            return np.zeros(m, dtype=np.bool_)
        step = (a[:, -1:] - a[:, :1]) / (n - 1)  # (m, 1)
        spread = np.maximum.reduce(np.abs(a - a[:, :1] - step * _arange(n)), axis=None)
        closure = np.maximum.reduce(np.abs(step * n - 2 * math.pi), axis=None)
        if not (spread <= _SWEEP_ANGLE_TOL_RAD and closure <= _SWEEP_ANGLE_TOL_RAD * n):
            return np.zeros(m, dtype=np.bool_)
        hp, wp = self._padded.shape
        inside = (u >= 0) & (u < wp) & (v >= 0) & (v < hp)
        flat = np.where(inside, v.astype(np.intp) * wp + u.astype(np.intp), 0)
        free: BoolArray = inside & (self._stride_flat[flat] >= 0)
        return free

    def _sweep(
        self,
        u: FloatArray,
        v: FloatArray,
        a0: FloatArray,
        cos: FloatArray,
        sin: FloatArray,
        max_r: float,
    ) -> FloatArray:
        """Exact ranges (m, n) of full evenly spaced scans from (u, v) (padded cells, free).

        Instead of marching beams, every wall-face cell near a robot is intersected (slab
        method) with just the beams inside the angle it subtends, and each beam keeps its
        nearest entry. Work scales with the wall length in range, not with how beams graze
        walls. ``a0`` (m,) is each scan's first angle; ``cos``/``sin`` (m, n) its beams.
        """
        res = self.resolution_m
        m, n = cos.shape
        tile = _TILE_CELLS
        reach = max_r / res + 1.0  # covers the far corner of a cell whose near edge is in range
        oc, orow = _tile_offsets(reach, tile)
        window = orow * self._n_tile_c + oc  # (q,) tile-id offsets around the robot's tile
        base = ((v // tile).astype(np.intp) + _TILE_MARGIN) * self._n_tile_c + (
            (u // tile).astype(np.intp) + _TILE_MARGIN
        )
        tiles = (base[:, None] + window).ravel()
        first = self._tile_start[tiles]
        count = self._tile_start[tiles + 1] - first
        face = _concat_ranges(first, count)
        if m == 1:  # one scan: plain scalars instead of per-candidate gathers
            robot = np.zeros(0, dtype=np.intp)
            ru, rv, ra = float(u[0]), float(v[0]), float(a0[0])
            lx = self._face_c[face] - ru  # face cell's lower-left corner, relative, in cells
            ly = self._face_r[face] - rv
            cx, cy = lx + 0.5, ly + 0.5
            bearing = np.arctan2(cy, cx) - ra
        else:
            robot = np.repeat(np.arange(m).repeat(window.size), count)
            lx = self._face_c[face] - u[robot]
            ly = self._face_r[face] - v[robot]
            cx, cy = lx + 0.5, ly + 0.5
            bearing = np.arctan2(cy, cx) - a0[robot]
        bearing %= 2 * math.pi
        dist2 = cx * cx + cy * cy

        # Beams within the angle of the cell's circumscribed circle, asin(h/d) <= h/sqrt(d²-h²)
        # (all of them when the robot is inside that circle), widened by the spacing tolerance.
        delta = 2 * math.pi / n
        h2 = _HALF_DIAG * _HALF_DIAG
        half = np.where(dist2 > 2 * h2, _HALF_DIAG / np.sqrt(np.maximum(dist2 - h2, h2)), math.pi)
        half += 2 * _SWEEP_ANGLE_TOL_RAD
        k_lo = np.ceil((bearing - half) * (1.0 / delta))
        k_n = np.floor((bearing + half) * (1.0 / delta)) - k_lo + 1.0
        k_n = np.minimum(np.maximum(k_n, 0.0), n).astype(np.intp)
        source = np.repeat(np.arange(k_n.size), k_n)
        beam = _concat_ranges(k_lo.astype(np.intp), k_n) % n
        if m > 1:
            beam += robot[source] * n

        # Slab intersection with the cell [lx, lx+1) x [ly, ly+1), t in metres. A beam that
        # does not move along an axis gets a tiny positive slope there instead, which
        # reproduces the half-open rule on its fixed coordinate exactly.
        cos_f = cos.ravel()
        sin_f = sin.ravel()
        mx = res / np.where(np.abs(cos_f) < _FLAT_COMPONENT, _FLAT_SLOPE, cos_f)  # m per cell
        my = res / np.where(np.abs(sin_f) < _FLAT_COMPONENT, _FLAT_SLOPE, sin_f)
        sx = mx[beam]
        sy = my[beam]
        tx_a = lx[source] * sx
        tx_b = tx_a + sx
        ty_a = ly[source] * sy
        ty_b = ty_a + sy
        t_in = np.maximum(np.minimum(tx_a, tx_b), np.minimum(ty_a, ty_b))
        t_in = np.maximum(t_in, 0.0)
        t_out = np.minimum(np.maximum(tx_a, tx_b), np.maximum(ty_a, ty_b))
        ok = (t_out > t_in) & (t_in < max_r)
        out = np.full(m * n, np.inf)
        np.minimum.at(out, beam[ok], t_in[ok])
        return out.reshape(m, n)

    def _cast(self, b: _Beams) -> FloatArray:
        """Exact first-hit distance per beam; see the module docstring for the method."""
        res = self.resolution_m
        ox, oy = self.origin_xy
        hp, wp = self._padded.shape
        k = b.x_m.shape[0]
        out = np.full(k, np.inf)

        u0 = (b.x_m - ox) / res + 1.0  # padded-grid coordinates, in cells
        v0 = (b.y_m - oy) / res + 1.0
        # Components too small to divide by are flat: the beam never leaves that row/column.
        cos = np.where(np.abs(b.cos) < _FLAT_COMPONENT, 0.0, b.cos)
        sin = np.where(np.abs(b.sin) < _FLAT_COMPONENT, 0.0, b.sin)
        cu = cos / res
        cv = sin / res
        # Exit distance from column c along the beam: (c + w0x) * ax, w0x = [cos > 0] - u0.
        moving_x = cos != 0
        moving_y = sin != 0
        ax = res / np.where(moving_x, cos, 1.0)
        ay = res / np.where(moving_y, sin, 1.0)
        w0x = np.where(moving_x, (cos > 0) - u0, np.inf)
        w0y = np.where(moving_y, (sin > 0) - v0, np.inf)
        # Cells are found by truncating a position biased a hair along the beam, so a beam on a
        # cell edge belongs to the cell it moves into (the half-open rule taken in the beam's
        # direction) however little its position changes in floating point.
        ub0 = u0 + np.sign(cu) * _EDGE_BIAS_CELLS
        vb0 = v0 + np.sign(cv) * _EDGE_BIAS_CELLS

        # Live-beam state, compacted as beams finish: one row per quantity.
        state = np.stack([np.arange(k, dtype=np.float64), np.zeros(k), ub0, vb0, cu, cv])
        state = np.concatenate([state, np.stack([w0x, w0y, ax, ay, b.max_range_m])])
        # The start cell by the exact rule (the bias is for later steps, whose positions may
        # sit on an edge only up to rounding); starts outside the map clip onto the border ring.
        c0 = np.floor(np.clip(u0, -1.0, wp))
        r0 = np.floor(np.clip(v0, -1.0, hp))
        c0 -= (cu < 0) & (c0 == u0)
        r0 -= (cv < 0) & (r0 == v0)
        cells = np.stack([np.clip(c0, 0, wp - 1), np.clip(r0, 0, hp - 1)]).astype(np.intp)
        stride_flat = self._stride_flat
        # Each step crosses at least one cell edge, so this bound is never reached by a beam that
        # is advancing; it only guards against an arithmetic surprise looping forever.
        for step in range(2 * (hp + wp) + 8):
            idx, t, uv0, cuv, w0, axy, max_t = (
                state[0],
                state[1],
                state[2:4],
                state[4:6],
                state[6:8],
                state[8:10],
                state[10],
            )
            if step:
                cells = (uv0 + t * cuv).astype(np.intp)  # coordinates are >= 0: trunc = floor
            stride = stride_flat[cells[1] * wp + cells[0]]
            hit = stride < 0
            if hit.any():
                out[idx[hit].astype(np.intp)] = np.maximum(t[hit] - _NUDGE_M, 0.0)
            t_exit = ((cells + w0) * axy).min(axis=0)
            t_next = t_exit + stride
            # Free up to t_next - nudge: past max range means no hit within it.
            alive = (t_next - _NUDGE_M < max_t) & ~hit
            if not alive.any():
                return out
            state = state[:, alive]
            state[1] = t_next[alive]
        log.error("raycast: %d beams did not converge; reporting their progress", state.shape[1])
        out[state[0].astype(np.intp)] = state[1]
        return out

    # --- line of sight ----------------------------------------------------------------------

    def line_of_sight(self, p: tuple[float, float], q: tuple[float, float]) -> bool:
        """Whether the segment p–q crosses no occupied cell (UWB line of sight, paper eq. (1)).

        Symmetric by construction. Endpoints inside an occupied cell or outside the map see
        nothing; ``p == q`` sees itself iff its cell is free.
        """
        if self._surely_in_sight(float(p[0]), float(p[1]), float(q[0]), float(q[1])):
            return True
        out = self.line_of_sight_many(
            np.array([p], dtype=np.float64), np.array([q], dtype=np.float64)
        )
        return bool(out[0])

    def _surely_in_sight(self, px: float, py: float, qx: float, qy: float) -> bool:
        """True when sphere tracing in plain floats proves p–q clear; False: undecided (the
        exact cast decides). A UWB sample asks about one pair at a time, and the cast's numpy
        calls per cell cost ~0.35 ms for that; here a few lookups of the cell clearance
        (:func:`_cell_clearance_m`, a lower bound from any point of a cell to any occupied
        cell) cover the open stretches of a tube in ~10 µs. Near a wall (clearance under a
        cell), at the map's edge, or for a non-finite or zero-length segment it declines."""
        length = math.hypot(qx - px, qy - py)
        if not length > 0.0 or not math.isfinite(length):
            return False
        res = self.resolution_m
        ox, oy = self.origin_xy
        hp, wp = self._padded.shape
        table = self._clearance_m
        ux, uy = (qx - px) / length, (qy - py) / length
        t = 0.0
        while True:
            u = (px + t * ux - ox) / res + 1.0  # padded-grid cell coordinates
            v = (py + t * uy - oy) / res + 1.0
            if not (0.0 <= u < wp and 0.0 <= v < hp):
                return False
            step = float(table[int(v), int(u)])
            if step < res:
                return False
            if t + step >= length:
                return True
            t += step

    def line_of_sight_many(self, ps: npt.ArrayLike, qs: npt.ArrayLike) -> BoolArray:
        """Line of sight for m pairs at once: ``ps`` (m, 2), ``qs`` (m, 2) -> (m,) bool."""
        p = np.asarray(ps, dtype=np.float64)
        q = np.asarray(qs, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or q.shape != p.shape:
            raise GeometryError(
                f"line_of_sight_many: ps and qs must both be (m, 2), got {p.shape}, {q.shape}"
            )
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            raise GeometryError("line_of_sight_many: non-finite point")
        if p.shape[0] == 0:
            return np.zeros(0, dtype=np.bool_)
        # Cast from the lexicographically smaller endpoint so (p, q) and (q, p) are one query.
        swap = (q[:, 0] < p[:, 0]) | ((q[:, 0] == p[:, 0]) & (q[:, 1] < p[:, 1]))
        a = np.where(swap[:, None], q, p)
        e = np.where(swap[:, None], p, q)
        d = e - a
        dist = np.hypot(d[:, 0], d[:, 1])
        same = dist == 0
        safe = np.where(same, 1.0, dist)
        beams = _Beams(
            x_m=a[:, 0].copy(),
            y_m=a[:, 1].copy(),
            cos=np.where(same, 1.0, d[:, 0] / safe),
            sin=np.where(same, 0.0, d[:, 1] / safe),
            max_range_m=np.where(same, self.resolution_m * 1e-6, dist),
        )
        hit = self._cast(beams)
        # A cell entered exactly at the far endpoint is not on the segment.
        visible: BoolArray = hit >= beams.max_range_m
        visible[same] = self._cell_free(a[same, 0], a[same, 1])
        return visible

    # --- clearance and collision ------------------------------------------------------------

    def free_space_clearance(self, x: float, y: float) -> float:
        """Distance (m) from ``(x, y)`` to the nearest occupied cell; 0 inside a wall.

        Exact (a search of the occupied cells around the point) within
        ``_EXACT_CLEARANCE_WINDOW_CELLS`` cells of a wall; farther out it is the cell's
        distance-transform clearance plus half a cell diagonal, within ``res / sqrt(2)`` of the
        truth (the map edge counts as a wall).
        """
        if not (math.isfinite(x) and math.isfinite(y)):
            raise GeometryError(f"free_space_clearance: non-finite point ({x}, {y})")
        c, r = self._padded_cell(x, y)
        if self._padded[r, c]:
            return 0.0
        lower = float(self._clearance_m[r, c])
        res = self.resolution_m
        half = math.ceil((lower + res * math.sqrt(2.0)) / res) + 1
        if half > _EXACT_CLEARANCE_WINDOW_CELLS:
            return lower + res / math.sqrt(2.0)
        return self._exact_clearance(x, y, c, r, half)

    def is_free(self, x: float, y: float, radius_m: float = ROBOT_RADIUS_M) -> bool:
        """Whether a disc of ``radius_m`` at ``(x, y)`` touches no occupied cell (collisions)."""
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(radius_m)):
            raise GeometryError(f"is_free: non-finite input ({x}, {y}, {radius_m})")
        if radius_m < 0:
            raise GeometryError(f"is_free: radius_m must be >= 0, got {radius_m}")
        c, r = self._padded_cell(x, y)
        if self._padded[r, c]:
            return False
        lower = float(self._clearance_m[r, c])
        res = self.resolution_m
        # The cell's clearance bounds the point's clearance to [lower, lower + res*sqrt(2)].
        if lower > radius_m:
            return True
        if lower + res * math.sqrt(2.0) <= radius_m:
            return False
        half = math.ceil(radius_m / res) + 2
        return self._exact_clearance(x, y, c, r, half) > radius_m

    def is_free_many(
        self, xs: npt.ArrayLike, ys: npt.ArrayLike, radius_m: float = ROBOT_RADIUS_M
    ) -> BoolArray:
        """:meth:`is_free` for (m,) points at once (the physics step's collision test)."""
        x = np.asarray(xs, dtype=np.float64)
        y = np.asarray(ys, dtype=np.float64)
        if x.ndim != 1 or y.shape != x.shape:
            raise GeometryError("is_free_many: xs and ys must be equal-length 1-D")
        if not (np.isfinite(x).all() and np.isfinite(y).all() and math.isfinite(radius_m)):
            raise GeometryError("is_free_many: non-finite input")
        if radius_m < 0:
            raise GeometryError(f"is_free_many: radius_m must be >= 0, got {radius_m}")
        c, r = self._padded_cells(x, y)
        lower = self._clearance_m[r, c]
        occupied = self._padded[r, c]
        out: BoolArray = (lower > radius_m) & ~occupied
        unsure = ~occupied & ~out & (lower + self.resolution_m * math.sqrt(2.0) > radius_m)
        for i in np.flatnonzero(unsure):
            out[i] = self.is_free(float(x[i]), float(y[i]), radius_m)
        return out

    def _padded_cell(self, x: float, y: float) -> tuple[int, int]:
        c, r = self._padded_cells(np.array([x]), np.array([y]))
        return int(c[0]), int(r[0])

    def _padded_cells(
        self, x: FloatArray, y: FloatArray
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        hp, wp = self._padded.shape
        res = self.resolution_m
        u = np.clip((x - self.origin_xy[0]) / res + 1.0, 0.0, wp - 1)
        v = np.clip((y - self.origin_xy[1]) / res + 1.0, 0.0, hp - 1)
        return np.floor(u).astype(np.intp), np.floor(v).astype(np.intp)

    def _cell_free(self, x: FloatArray, y: FloatArray) -> BoolArray:
        c, r = self._padded_cells(x, y)
        free: BoolArray = ~self._padded[r, c]
        return free

    def _exact_clearance(self, x: float, y: float, c: int, r: int, half: int) -> float:
        """Point-to-square distance to every occupied cell within ``half`` cells of (c, r)."""
        hp, wp = self._padded.shape
        r_lo, r_hi = max(r - half, 0), min(r + half + 1, hp)
        c_lo, c_hi = max(c - half, 0), min(c + half + 1, wp)
        rows, cols = np.nonzero(self._padded[r_lo:r_hi, c_lo:c_hi])
        if rows.size == 0:
            return math.inf
        res = self.resolution_m
        x_lo = self.origin_xy[0] + (cols + c_lo - 1) * res
        y_lo = self.origin_xy[1] + (rows + r_lo - 1) * res
        gap_x = np.maximum(np.maximum(x_lo - x, x - (x_lo + res)), 0.0)
        gap_y = np.maximum(np.maximum(y_lo - y, y - (y_lo + res)), 0.0)
        return float(np.sqrt(gap_x * gap_x + gap_y * gap_y).min())

    # --- export -----------------------------------------------------------------------------

    def save(self, directory: Path | str) -> Path:
        """Write this world as ``<name>.yaml`` + ``.pgm`` (map_server) and ``<name>.toml``.

        The TOML is a scenario file that :func:`load_world` reads back to an identical world
        (same grid, same robots). Returns the TOML path.
        """
        from teamd.mapio import write_map_server

        out_dir = Path(directory)
        out_dir.mkdir(parents=True, exist_ok=True)
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in self.name) or "world"
        occ = np.where(self.occupied, 100, 0).astype(np.int8)
        write_map_server(out_dir / f"{stem}.yaml", occ, self.resolution_m, self.origin_xy)
        lines = [
            f"name = {_toml_str(self.name)}",
            f"map = {_toml_str(stem + '.yaml')}",
            f"duration_s = {float(self.scenario.duration_s)!r}",
            f"seed = {int(self.seed)}",
        ]
        for robot in self.scenario.robots:
            lines += [
                "",
                "[[robot]]",
                f"id = {robot.robot_id}",
                f"start = [{robot.x_m!r}, {robot.y_m!r}, {robot.theta_rad!r}]",
                f"target_heading_rad = {robot.target_heading_rad!r}",
            ]
            if robot.waypoints:
                pts = ", ".join(f"[{wx!r}, {wy!r}]" for wx, wy in robot.waypoints)
                lines.append(f"waypoints = [{pts}]")
        path = out_dir / f"{stem}.toml"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return path


def _cell_clearance_m(occupied: BoolArray, resolution_m: float) -> FloatArray:
    """Smallest distance from any point of each cell to any occupied cell, (H, W) metres.

    Between axis-aligned cells the square-to-square distance is
    ``res * hypot(max(|dc| - 1, 0), max(|dr| - 1, 0))``, which is exactly the centre-to-centre
    Euclidean distance to the occupied set grown by its 8-neighbourhood. So: dilate by 3x3,
    then one Euclidean distance transform. Occupied cells and their neighbours get 0.
    """
    grown = ndimage.binary_dilation(occupied, structure=np.ones((3, 3), dtype=bool))
    if grown.all():
        return np.zeros(occupied.shape)
    edt: FloatArray = ndimage.distance_transform_edt(~grown)
    return edt * resolution_m


def _all_finite(arr: FloatArray) -> bool:
    return bool(np.logical_and.reduce(np.isfinite(arr), axis=None))


@lru_cache(maxsize=8)
def _arange(n: int) -> FloatArray:
    out = np.arange(n, dtype=np.float64)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _tile_offsets(
    reach_cells: float, tile_cells: int
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Column and row offsets (q,) of the tiles that can hold a cell within ``reach_cells`` of
    a point anywhere in the central tile."""
    k = math.ceil(reach_cells / tile_cells) + 1
    oc, orow = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1))
    gap = np.hypot(np.maximum(np.abs(oc) - 1, 0), np.maximum(np.abs(orow) - 1, 0))
    keep = gap * tile_cells < reach_cells
    cols, rows = oc[keep].astype(np.intp), orow[keep].astype(np.intp)
    cols.setflags(write=False)
    rows.setflags(write=False)
    return cols, rows


def _concat_ranges(
    first: npt.NDArray[np.intp], count: npt.NDArray[np.intp]
) -> npt.NDArray[np.intp]:
    """``concatenate([arange(f, f + c) for f, c in zip(first, count)])`` without the loop."""
    total = int(np.add.reduce(count))
    if total == 0:
        return np.zeros(0, dtype=np.intp)
    ends = np.cumsum(count)
    return np.arange(total, dtype=np.intp) - np.repeat(ends - count - first, count)


def _toml_str(text: str) -> str:
    escaped = text.replace("\\", "\\\\").replace('"', '\\"')
    return f'"{escaped}"'


# --- loading ----------------------------------------------------------------------------------


def builtin_worlds() -> list[str]:
    """Names :func:`load_world` accepts besides a scenario path."""
    return list(BUILTIN_WORLDS)


def load_world(name_or_path: str | Path, *, seed: int = 0, n_robots: int | None = None) -> World:
    """A built-in world by name, or a scenario TOML (which names its map YAML relative to itself).

    ``seed`` drives procedural walls (``lavatube``): the same seed gives the same grid, bit for
    bit. ``n_robots`` asks for more (or fewer) robots than the scenario lists; extra starts are
    placed deterministically in a collision-free staggered formation near the given ones and
    share their routes round-robin.

    Raises:
        ConfigError: unknown name, or a malformed scenario / map file (naming the file and the
            problem), or a start pose inside a wall.
    """
    if n_robots is not None and n_robots < 1:
        raise ConfigError(f"load_world: n_robots must be >= 1, got {n_robots}")
    text = str(name_or_path)
    if isinstance(name_or_path, str) and text in BUILTIN_WORLDS:
        from teamd.sim.worlds import build_builtin

        built = build_builtin(text, seed)
        world = World(
            text,
            built.occupied,
            built.resolution_m,
            built.origin_xy,
            Scenario(text, built.robots, built.duration_s),
            seed=seed,
        )
        source = f"built-in world {text!r}"
    else:
        path = Path(name_or_path)
        if path.suffix.lower() != ".toml" and not path.exists():
            names = ", ".join(BUILTIN_WORLDS)
            raise ConfigError(
                f"unknown world {text!r}: expected one of {names} or a scenario .toml"
            )
        world = _load_scenario_file(path, seed)
        source = str(path)
    _check_starts(world, source)
    if n_robots is not None:
        world.scenario = _with_robot_count(world, n_robots, source)
    log.debug("loaded %r", world)
    return world


class _RobotEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: Annotated[int, Field(ge=0, le=65535)]
    start: tuple[float, float, float]
    target_heading_deg: float | None = None
    target_heading_rad: float | None = None
    waypoints: tuple[tuple[float, float], ...] = ()

    @model_validator(mode="after")
    def _one_heading(self) -> _RobotEntry:
        if self.target_heading_deg is not None and self.target_heading_rad is not None:
            raise ValueError("give target_heading_deg or target_heading_rad, not both")
        values = [*self.start, *(v for p in self.waypoints for v in p)]
        values += [h for h in (self.target_heading_deg, self.target_heading_rad) if h is not None]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("start, heading and waypoints must be finite numbers")
        return self

    def heading_rad(self) -> float:
        if self.target_heading_rad is not None:
            return self.target_heading_rad
        if self.target_heading_deg is not None:
            return math.radians(self.target_heading_deg)
        return self.start[2]  # no target given: drive the way the robot faces


class _ScenarioFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    map: Annotated[str, Field(min_length=1)]
    name: str | None = None
    duration_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = DEFAULT_DURATION_S
    seed: int | None = None
    robot: Annotated[list[_RobotEntry], Field(min_length=1)]

    @model_validator(mode="after")
    def _unique_ids(self) -> _ScenarioFile:
        ids = [r.id for r in self.robot]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise ValueError(f"robot ids must be unique, repeated: {dupes}")
        return self


def _load_scenario_file(path: Path, seed: int) -> World:
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read scenario: {exc}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        spec = _ScenarioFile.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{path}: invalid scenario: {_describe(exc)}") from exc

    from teamd.mapio import OCCUPIED, read_map_server

    map_path = Path(spec.map)
    if not map_path.is_absolute():
        map_path = path.parent / map_path
    image = read_map_server(map_path)
    if image.origin[2] != 0.0:
        raise ConfigError(
            f"{map_path}: origin yaw {image.origin[2]!r} is not supported (rotate the image)"
        )
    # Unknown cells are outside the surveyed building: solid for the simulator.
    occupied = (image.occupancy == OCCUPIED) | (image.occupancy < 0)
    name = spec.name or path.stem
    robots = tuple(
        RobotStart(
            robot_id=r.id,
            x_m=r.start[0],
            y_m=r.start[1],
            theta_rad=r.start[2],
            target_heading_rad=r.heading_rad(),
            waypoints=r.waypoints,
        )
        for r in spec.robot
    )
    return World(
        name,
        occupied,
        image.resolution_m,
        (image.origin[0], image.origin[1]),
        Scenario(name, robots, spec.duration_s),
        seed=spec.seed if spec.seed is not None else seed,
    )


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        parts.append(f"{where}: {err['msg']}")
    return "; ".join(parts)


def _check_starts(world: World, source: str) -> None:
    for robot in world.scenario.robots:
        if not world.is_free(robot.x_m, robot.y_m, ROBOT_RADIUS_M):
            raise ConfigError(
                f"{source}: robot {robot.robot_id} start ({robot.x_m}, {robot.y_m}) is inside or "
                f"within {ROBOT_RADIUS_M} m of a wall"
            )
        for i, (wx, wy) in enumerate(robot.waypoints):
            if not world.is_free(wx, wy, 0.0):
                raise ConfigError(
                    f"{source}: robot {robot.robot_id} waypoint {i} ({wx}, {wy}) is in a wall"
                )


def _with_robot_count(world: World, n_robots: int, source: str) -> Scenario:
    given = world.scenario.robots
    if n_robots <= len(given):
        return Scenario(world.scenario.world_name, given[:n_robots], world.scenario.duration_s)
    extra = _formation(world, given, n_robots - len(given))
    if len(extra) < n_robots - len(given):
        raise ConfigError(
            f"{source}: room for only {len(given) + len(extra)} robots near the start, "
            f"asked for {n_robots}"
        )
    next_id = max(r.robot_id for r in given) + 1
    robots = list(given)
    for i, (x, y) in enumerate(extra):
        template = given[i % len(given)]  # extras share the given robots' routes round-robin
        robots.append(
            RobotStart(
                robot_id=next_id + i,
                x_m=x,
                y_m=y,
                theta_rad=template.theta_rad,
                target_heading_rad=template.target_heading_rad,
                waypoints=template.waypoints,
            )
        )
    return Scenario(world.scenario.world_name, tuple(robots), world.scenario.duration_s)


def _formation(world: World, given: Sequence[RobotStart], count: int) -> list[tuple[float, float]]:
    """``count`` start positions on a staggered lattice around the given starts.

    The lattice is aligned with the first robot's heading, rows offset by half a spacing so no
    three neighbours are collinear along the rows' normal. Candidates are taken nearest-first
    (ties by angle, then by coordinates, so the choice is deterministic); each must keep
    ``_FORMATION_SPACING_M`` from every robot, clear walls by the robot radius plus a margin,
    and lie in the same free region as robot 0 (reachable).
    """
    cx = float(np.mean([r.x_m for r in given]))
    cy = float(np.mean([r.y_m for r in given]))
    heading = given[0].theta_rad
    s = _FORMATION_SPACING_M
    row_pitch = s * math.sqrt(3.0) / 2.0
    reach = s * (math.sqrt(count + len(given)) + 4.0) * 3.0
    n_side = int(reach / s) + 1
    i, j = np.meshgrid(np.arange(-n_side, n_side + 1), np.arange(-n_side, n_side + 1))
    along = (i + 0.5 * (j % 2)) * s
    across = j * row_pitch
    ch, sh = math.cos(heading), math.sin(heading)
    xs = (cx + along * ch - across * sh).ravel()
    ys = (cy + along * sh + across * ch).ravel()
    dist = np.hypot(xs - cx, ys - cy)
    ang = np.arctan2(ys - cy, xs - cx)
    order = np.lexsort((ys, xs, ang, np.round(dist, 9)))

    reachable = _free_region_of(world, given[0].x_m, given[0].y_m)
    placed = [(r.x_m, r.y_m) for r in given]
    chosen: list[tuple[float, float]] = []
    need = ROBOT_RADIUS_M + _FORMATION_WALL_MARGIN_M
    for k in order:
        x, y = float(xs[k]), float(ys[k])
        if any(math.hypot(x - px, y - py) < s - 1e-9 for px, py in placed):
            continue
        c, r = world._padded_cell(x, y)
        if not reachable[r, c] or not world.is_free(x, y, need):
            continue
        placed.append((x, y))
        chosen.append((x, y))
        if len(chosen) == count:
            break
    return chosen


def _free_region_of(world: World, x: float, y: float) -> BoolArray:
    """Padded-grid mask of the free cells a robot at (x, y) can reach (4-connected)."""
    labels, _ = ndimage.label(~world._padded)
    c, r = world._padded_cell(x, y)
    mask: BoolArray = labels == labels[r, c]
    return mask


@dataclass(frozen=True)
class BuiltWorld:
    """What a built-in world generator returns (see :mod:`teamd.sim.worlds`)."""

    occupied: BoolArray
    resolution_m: float
    origin_xy: tuple[float, float]
    robots: tuple[RobotStart, ...]
    duration_s: float = DEFAULT_DURATION_S
