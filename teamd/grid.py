"""Occupancy grid in log-odds on sparse square tiles: scan integration, tile wire format,
multi-robot merge, map_server/PNG export and map comparison (paper §III-C "Mapping").

Frames and indices
------------------
The grid lives in the team frame (metres). Cell ``(ci, cj)`` covers
``[ci * res, (ci + 1) * res) × [cj * res, (cj + 1) * res)``, so the lattice is anchored at the
world origin and every robot's grid shares it (which is what makes tile-wise merging exact).
Tile ``(tx, ty)`` holds cells ``ci = tx * T + c``, ``cj = ty * T + r`` as ``tile[r, c]``: **row
index is y** (row 0 = lowest y), the simulator's convention, also used by every dense array
here. Negative indices are ordinary tiles; the map grows in any direction by adding tiles.

Log-odds lattice
----------------
Cells hold log-odds ``l = log(p / (1 - p))`` clamped to ``[l_min, l_max]``. Every stored value
is an integer multiple of ``log_odds_step`` (a power of two, 1/16 by default) with at most 127
steps of magnitude, so float32 arithmetic on them is exact, a tile quantises to int8 without
loss, and encode → decode → encode is bit-identical. Log-odds 0 (p = 0.5) is "unknown".

Scan model (Amanatides & Woo 1987 traversal, one update per cell per scan)
-------------------------------------------------------------------------
Each beam is traced exactly through the cells it crosses. A cell crossed by any beam of the
scan gets ``l_free`` once; a cell holding a beam's endpoint gets ``l_occ`` once instead
("occupied wins", as OctoMap and Cartographer do), so the robot's own cell, crossed by all
360 beams, is not driven to ``l_min`` by one scan and grazing beams cannot erase a wall hit by
another beam of the same scan. Readings:

* ``min_range <= r < max_range`` (finite, > 0): a hit; free up to, occupied at the endpoint.
* ``r >= max_range``, ``+inf`` or NaN (no return, REP 117 and ``teamd.io.base.Scan``): free
  space is cleared out to ``max_range``; nothing is marked occupied.
* ``r < min_range`` (or below 1 µm), zero, negative, ``-inf``, or a non-finite angle: skipped
  and counted in :attr:`OccupancyGrid.beam_counts` (garbage must not clear space).

Because the per-scan sets are unions over beams, tracing parts of a scan and applying the
union of the parts is identical to integrating the whole scan (:meth:`ScanCells.union`).
"""

from __future__ import annotations

import logging
import math
import struct
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from teamd import fastcore, mapio, png
from teamd.errors import ConfigError, GeometryError, WireError

__all__ = [
    "TILE_FORMAT_VERSION",
    "BeamCounts",
    "GridConfig",
    "MapError",
    "MergedGrid",
    "OccupancyGrid",
    "ScanCells",
    "TileKey",
    "TruthGrid",
    "classify_log_odds",
    "compare_maps",
    "decode_tile",
    "encode_tile",
    "iter_tiles",
    "log_odds_to_probability",
    "merge",
    "probability_to_log_odds",
    "trace_scan",
]

_log = logging.getLogger(__name__)

TileKey = tuple[int, int]
FloatArray = npt.NDArray[np.float64]
LogOddsArray = npt.NDArray[np.float32]
BoolArray = npt.NDArray[np.bool_]

TILE_FORMAT_VERSION = 1
_TILE_MAGIC = b"TG"
_TILE_HEADER = struct.Struct(">2sBBH")  # magic, format version, step exponent, tile_cells
_ZLIB_LEVEL = 6
_MAX_WINDOW_CELLS = 1 << 26  # one scan's bounding box; beyond this the caller's ranges are absurd

CODE_FREE = 1  # ScanCells codes
CODE_OCCUPIED = 2

UNKNOWN = mapio.UNKNOWN
FREE = mapio.FREE
OCCUPIED = mapio.OCCUPIED


_MIN_HIT_M = 1e-6


def log_odds_to_probability(log_odds: npt.ArrayLike) -> FloatArray:
    """``p = 1 / (1 + exp(-l))`` elementwise."""
    return np.asarray(1.0 / (1.0 + np.exp(-np.asarray(log_odds, dtype=np.float64))))


def probability_to_log_odds(probability: npt.ArrayLike) -> FloatArray:
    """``l = log(p / (1 - p))``; ``p`` is clipped to [1e-6, 1 - 1e-6] so the result is finite."""
    p = np.clip(np.asarray(probability, dtype=np.float64), 1e-6, 1.0 - 1e-6)
    return np.asarray(np.log(p / (1.0 - p)))


@dataclass(frozen=True, slots=True)
class GridConfig:
    """Grid parameters. Log-odds values are snapped to the ``log_odds_step`` lattice.

    Defaults: 0.05 m cells (the paper's and GMapping's delta), 64×64-cell tiles (3.2 m), step
    1/16; ``l_free = -0.375`` (p 0.41) and ``l_occ = +0.875`` (p 0.71) are the lattice points
    nearest the customary -0.4 / +0.85; clamping at ±4 (p 0.018 / 0.982) bounds confidence so
    a cell can change after a handful of contrary scans. A cell classifies as occupied when
    ``p > occupied_probability`` (map_saver's 0.65) and free when ``p < free_probability``
    (0.41), otherwise unknown.

    0.41 lets one free observation (p 0.407) classify a cell free, as one hit (p 0.71)
    classifies it occupied. Below 0.407 a cell needs two, and a 0.1 Hz LiDAR sees most cells
    only once: with the symmetric 0.35 the throttled maps kept seen cells unknown (README,
    "Occupancy grid"). Only the classification changes; the log-odds, and with them the walls
    and the LiDAR aid's field, are the same.
    """

    resolution_m: float = 0.05
    tile_cells: int = 64
    l_free: float = -0.375
    l_occ: float = 0.875
    l_min: float = -4.0
    l_max: float = 4.0
    log_odds_step: float = 0.0625
    occupied_probability: float = 0.65
    free_probability: float = 0.41

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ConfigError(f"grid resolution_m must be finite and > 0, got {self.resolution_m}")
        if not 4 <= self.tile_cells <= 1024:
            raise ConfigError(f"grid tile_cells must be within 4..1024, got {self.tile_cells}")
        step = self.log_odds_step
        mantissa, exponent = math.frexp(step) if math.isfinite(step) and step > 0 else (0.0, 0)
        if mantissa != 0.5 or not 0 <= 1 - exponent <= 15:
            raise ConfigError(f"log_odds_step must be 2**-k for k in 0..15, got {step}")
        for name in ("l_free", "l_occ", "l_min", "l_max"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ConfigError(f"grid {name} must be finite, got {value}")
            snapped = round(value / step) * step
            if abs(snapped / step) > 127:
                raise ConfigError(
                    f"grid {name}={value} exceeds 127 steps of {step} (int8 tiles); "
                    "use a larger log_odds_step"
                )
            object.__setattr__(self, name, float(snapped))
        if not self.l_min < 0 < self.l_max:
            raise ConfigError(f"grid needs l_min < 0 < l_max, got {self.l_min}, {self.l_max}")
        if not self.l_min <= self.l_free < 0 < self.l_occ <= self.l_max:
            raise ConfigError(
                f"grid needs l_min <= l_free < 0 < l_occ <= l_max after snapping to the "
                f"{step} lattice, got l_free={self.l_free}, l_occ={self.l_occ}"
            )
        if not 0.5 < self.occupied_probability < 1.0 or not 0.0 < self.free_probability < 0.5:
            raise ConfigError(
                "grid needs 0.5 < occupied_probability < 1 and 0 < free_probability < 0.5"
            )

    @property
    def step_exponent(self) -> int:
        """``k`` with ``log_odds_step == 2**-k``."""
        return 1 - math.frexp(self.log_odds_step)[1]

    @property
    def occupied_log_odds(self) -> float:
        return float(probability_to_log_odds(self.occupied_probability))

    @property
    def free_log_odds(self) -> float:
        return float(probability_to_log_odds(self.free_probability))


def classify_log_odds(log_odds: npt.ArrayLike, config: GridConfig) -> npt.NDArray[np.int8]:
    """OccupancyGrid values: 100 where ``p > occupied_probability``, 0 where
    ``p < free_probability``, -1 otherwise (including never-observed cells)."""
    values = np.asarray(log_odds)
    out = np.full(values.shape, UNKNOWN, dtype=np.int8)
    out[values > config.occupied_log_odds] = OCCUPIED
    out[values < config.free_log_odds] = FREE
    return out


# --- scan tracing -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BeamCounts:
    """How the beams of one or more scans were used."""

    hits: int = 0
    no_return: int = 0
    skipped: int = 0

    def __add__(self, other: BeamCounts) -> BeamCounts:
        return BeamCounts(
            self.hits + other.hits, self.no_return + other.no_return, self.skipped + other.skipped
        )


@dataclass(frozen=True, slots=True)
class ScanCells:
    """The cells one scan (or a union of scan parts) marks, as a dense window of codes.

    ``codes[r, c]`` is global cell ``(ci0 + c, cj0 + r)``: 0 untouched, 1 free (crossed by a
    beam), 2 occupied (a hit endpoint). Codes are ordered so that union is ``max``: occupied
    wins over free, and both win over untouched.
    """

    origin_cell: tuple[int, int]  # (ci0, cj0) of window element [0, 0]
    codes: npt.NDArray[np.uint8]  # (h, w) in {0, 1, 2}
    counts: BeamCounts = field(default_factory=BeamCounts)

    @property
    def free(self) -> BoolArray:
        return np.asarray(self.codes == CODE_FREE)

    @property
    def occupied(self) -> BoolArray:
        return np.asarray(self.codes == CODE_OCCUPIED)

    @property
    def n_cells(self) -> int:
        return int(np.count_nonzero(self.codes))

    @classmethod
    def empty(cls, counts: BeamCounts | None = None) -> ScanCells:
        return cls((0, 0), np.zeros((0, 0), dtype=np.uint8), counts or BeamCounts())

    def union(self, other: ScanCells) -> ScanCells:
        """The cells of both parts of one scan, exactly as if they had been traced together."""
        counts = self.counts + other.counts
        if self.codes.size == 0:
            return ScanCells(other.origin_cell, other.codes, counts)
        if other.codes.size == 0:
            return ScanCells(self.origin_cell, self.codes, counts)
        (ai, aj), (bi, bj) = self.origin_cell, other.origin_cell
        ci0, cj0 = min(ai, bi), min(aj, bj)
        ci1 = max(ai + self.codes.shape[1], bi + other.codes.shape[1])
        cj1 = max(aj + self.codes.shape[0], bj + other.codes.shape[0])
        codes = np.zeros((cj1 - cj0, ci1 - ci0), dtype=np.uint8)
        for part in (self, other):
            r0, c0 = part.origin_cell[1] - cj0, part.origin_cell[0] - ci0
            h, w = part.codes.shape
            np.maximum(
                codes[r0 : r0 + h, c0 : c0 + w], part.codes, out=codes[r0 : r0 + h, c0 : c0 + w]
            )
        return ScanCells((ci0, cj0), codes, counts)


def trace_scan(
    pose: tuple[float, float, float],
    ranges_m: npt.ArrayLike,
    angles_rad: npt.ArrayLike,
    *,
    resolution_m: float,
    max_range_m: float,
    min_range_m: float = 0.0,
) -> ScanCells:
    """Exact cell traversal of every beam of a scan, vectorised over beams (no per-cell loop).

    A segment enters a new cell exactly where it crosses a grid line, and the cell it enters
    there is known from that crossing alone: crossing the vertical line ``x = k`` going +x
    enters column ``k`` (going -x, column ``k - 1``) at row ``floor(y(t))``, and likewise for
    horizontal lines. So the set of cells a beam visits is its start cell plus one cell per
    crossing, which numpy computes for all crossings of all beams at once, in cell units
    relative to the start cell (small numbers, so float64 keeps them exact to ~1e-13 cells).
    This is the cell set of Amanatides–Woo's traversal without its sequential stepping; a beam
    passing within rounding of a lattice corner may pick either of the two corner cells.

    ``pose = (x_m, y_m, theta_rad)`` is the sensor pose in the team frame; ``angles_rad`` (n,)
    are in the sensor frame; ``ranges_m`` (n,). See the module docstring for how readings
    count. Raises :class:`GeometryError` for a non-finite pose, mismatched shapes or bad
    ranges limits.
    """
    x_m, y_m, theta_rad = (float(v) for v in pose)
    if not (math.isfinite(x_m) and math.isfinite(y_m) and math.isfinite(theta_rad)):
        raise GeometryError(f"scan pose must be finite, got {pose!r}")
    if not (math.isfinite(max_range_m) and max_range_m > 0):
        raise GeometryError(f"max_range must be finite and > 0, got {max_range_m!r}")
    if not (math.isfinite(min_range_m) and 0 <= min_range_m < max_range_m):
        raise GeometryError(f"min_range must be within [0, max_range), got {min_range_m!r}")
    ranges = np.asarray(ranges_m, dtype=np.float64)
    angles = np.asarray(angles_rad, dtype=np.float64)
    if ranges.ndim != 1 or ranges.shape != angles.shape:
        raise GeometryError(
            f"ranges (n,) and angles (n,) must match, got {ranges.shape} and {angles.shape}"
        )
    if max_range_m / resolution_m * 2 + 3 > math.isqrt(_MAX_WINDOW_CELLS):
        raise GeometryError(f"max_range {max_range_m} m spans too many {resolution_m} m cells")

    # Comparisons with NaN are False, so NaN lands in neither class below without a warning.
    # A hit closer than a micrometre is no LiDAR reading, and its slopes would overflow the
    # scan window: such beams are skipped like r < min_range.
    hit = (ranges >= max(min_range_m, _MIN_HIT_M)) & (ranges < max_range_m)
    no_return = np.isnan(ranges) | (ranges >= max_range_m)
    if not np.isfinite(angles).all():
        good_angle = np.isfinite(angles)
        hit &= good_angle
        no_return &= good_angle
    n_hit, n_none = int(np.count_nonzero(hit)), int(np.count_nonzero(no_return))
    counts = BeamCounts(hits=n_hit, no_return=n_none, skipped=ranges.size - n_hit - n_none)
    if n_hit + n_none == 0:
        return ScanCells.empty(counts)
    if n_hit + n_none < ranges.size:
        used = hit | no_return
        hit, ranges, angles = hit[used], ranges[used], angles[used]
    hit_used = hit
    length_cells = np.where(hit, ranges, max_range_m) * (1.0 / resolution_m)
    phi = angles + theta_rad
    du = length_cells * np.cos(phi)
    dv = length_cells * np.sin(phi)

    gx, gy = x_m / resolution_m, y_m / resolution_m
    ci0, cj0 = math.floor(gx), math.floor(gy)
    u0, v0 = gx - ci0, gy - cj0  # start within its cell, in [0, 1)
    fast = fastcore.trace_cells(u0, v0, du, dv, hit_used)  # the same cells, in C
    if fast is not None:
        return ScanCells((ci0 + fast[0], cj0 + fast[1]), fast[2], counts)
    col1 = np.floor(u0 + du).astype(np.int64)
    row1 = np.floor(v0 + dv).astype(np.int64)

    # One spare cell on each side absorbs a floor() that rounding pushed past an endpoint.
    cmin = min(0, int(col1.min())) - 1
    rmin = min(0, int(row1.min())) - 1
    width = max(0, int(col1.max())) + 2 - cmin
    height = max(0, int(row1.max())) + 2 - rmin
    offset = -rmin * width - cmin
    codes = np.zeros(height * width, dtype=np.uint8)
    codes[offset] = CODE_FREE  # the start cell
    codes[_crossings(u0, v0, du, dv, col1, row1, width, offset)] = CODE_FREE
    # Written last, so a cell that is one beam's endpoint is occupied even if others crossed it.
    codes[row1[hit_used] * width + col1[hit_used] + offset] = CODE_OCCUPIED
    return ScanCells((ci0 + cmin, cj0 + rmin), codes.reshape(height, width), counts)


def _crossings(
    u0: float,
    v0: float,
    du: FloatArray,
    dv: FloatArray,
    col1: npt.NDArray[np.int64],
    row1: npt.NDArray[np.int64],
    width: int,
    offset: int,
) -> npt.NDArray[np.intp]:
    """Flat window indices of the cells entered at every grid-line crossing of every beam.

    Beams start at ``(u0, v0)`` in cell units (start cell (0, 0)) and end at ``(u0 + du,
    v0 + dv)`` in cells ``(col1, row1)``. Along one axis ``a`` (the other is ``b``), the k-th
    crossing (k = 1 .. |end|) lies ``k - a0`` (going +a) or ``k - 1 + a0`` (going -a) from the
    start, enters cell ``±k`` along ``a`` and ``floor(b)`` along ``b`` there. Vertical-line
    crossings of all beams, then horizontal-line ones, are concatenated (ragged), so the work
    is one numpy pass over all crossings, not beams times the longest beam. Cell (c, r) is
    window element ``r * width + c + offset``.
    """
    n_cross = np.concatenate([np.abs(col1), np.abs(row1)])
    total = int(n_cross.sum())
    if total == 0:
        return np.zeros(0, dtype=np.intp)
    n_vertical = int(n_cross[: col1.size].sum())
    da = np.concatenate([du, dv])
    db = np.concatenate([dv, du])
    a0 = np.concatenate([np.full(col1.size, u0), np.full(row1.size, v0)])
    b0 = np.concatenate([np.full(col1.size, v0), np.full(row1.size, u0)])
    forward = da > 0
    slope = np.divide(db, np.abs(da), out=np.zeros_like(db), where=n_cross > 0)
    b_start = b0 - np.where(forward, a0, 1.0 - a0) * slope  # b where the a-line k = 0 is
    step_a = np.where(forward, 1.0, -1.0)
    step_a[col1.size :] *= width
    first = (np.cumsum(n_cross) - n_cross).astype(np.float64)
    k = np.arange(1.0, total + 1.0) - np.repeat(first, n_cross)
    flat = np.repeat(slope, n_cross) * k
    flat += np.repeat(b_start, n_cross)
    np.floor(flat, out=flat)
    flat[:n_vertical] *= width  # b is the row for vertical-line crossings
    flat += np.repeat(step_a, n_cross) * k
    flat += offset
    index: npt.NDArray[np.intp] = flat.astype(np.intp)
    return index


# --- tile wire format -------------------------------------------------------------------------


def encode_tile(log_odds: LogOddsArray, step_exponent: int = 4) -> bytes:
    """Tile bytes: a 6-byte header then zlib of the int8 lattice units (row-major, row = y).

    Header (big-endian): ``b"TG"``, format version (1), ``k`` with step ``2**-k``, tile_cells
    (u16). Raises ValueError (GeometryError) if a value is off the lattice or out of int8.
    """
    tile = np.asarray(log_odds)
    if tile.ndim != 2 or tile.shape[0] != tile.shape[1]:
        raise GeometryError(f"tile must be square (T, T), got {tile.shape}")
    scale = float(2**step_exponent)
    scaled = tile.astype(np.float64) * scale
    units = scaled.astype(np.int8)
    if not np.array_equal(units, scaled):
        raise GeometryError("tile values are off the log-odds lattice or exceed 127 steps")
    header = _TILE_HEADER.pack(_TILE_MAGIC, TILE_FORMAT_VERSION, step_exponent, tile.shape[0])
    return header + zlib.compress(units.tobytes(), _ZLIB_LEVEL)


def decode_tile_units(
    data: bytes | bytearray | memoryview, tile_cells: int = 64
) -> tuple[npt.NDArray[np.int8], int]:
    """The int8 lattice units (T, T) and step exponent of tile bytes; see :func:`decode_tile`."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"tile payload must be bytes, got {type(data).__name__}")
    n_cells = tile_cells * tile_cells
    # Deflate never expands by more than ~0.03 % plus a few bytes; anything larger is not ours.
    limit = _TILE_HEADER.size + n_cells + n_cells // 1000 + 64
    if len(data) > limit:
        raise WireError(f"tile payload oversized: {len(data)} bytes, limit {limit}")
    if len(data) < _TILE_HEADER.size:
        raise WireError(f"tile payload truncated: {len(data)} bytes, header needs 6")
    magic, version, exponent, cells = _TILE_HEADER.unpack_from(data)
    if magic != _TILE_MAGIC:
        raise WireError(f"tile payload has magic {magic!r}, expected {_TILE_MAGIC!r}")
    if version != TILE_FORMAT_VERSION:
        raise WireError(f"tile format version {version} unsupported (expected 1)")
    if cells != tile_cells:
        raise WireError(f"tile has {cells} cells a side, expected {tile_cells}")
    if exponent > 15:
        raise WireError(f"tile log-odds step exponent {exponent} out of range 0..15")
    inflater = zlib.decompressobj()
    try:
        # max_length bounds the output, so a deflate bomb costs at most one tile of memory.
        raw = inflater.decompress(memoryview(data)[_TILE_HEADER.size :], n_cells + 1)
    except zlib.error as exc:
        raise WireError(f"tile payload corrupt: {exc}") from exc
    if len(raw) != n_cells or not inflater.eof or inflater.unused_data:
        raise WireError(
            f"tile payload corrupt: inflated to {len(raw)} bytes (want {n_cells}), "
            f"complete={inflater.eof}, trailing={len(inflater.unused_data)}"
        )
    if b"\x80" in raw:
        raise WireError("tile payload holds -128, outside the symmetric int8 lattice")
    return np.frombuffer(raw, dtype=np.int8).reshape(tile_cells, tile_cells), exponent


def decode_tile(data: bytes, tile_cells: int = 64) -> LogOddsArray:
    """float32 (T, T) log-odds of tile bytes: the exact inverse of :func:`encode_tile`.

    Raises :class:`WireError` naming the problem for oversized, truncated or corrupt bytes,
    a wrong magic, version or size.
    """
    units, exponent = decode_tile_units(data, tile_cells)
    return units.astype(np.float32) * np.float32(2.0**-exponent)


# --- the grid ---------------------------------------------------------------------------------


class OccupancyGrid:
    """One robot's map: float32 log-odds tiles keyed by ``(tx, ty)``, with versions and a
    dirty set for delta publication (see the module docstring for frames and the model)."""

    def __init__(self, config: GridConfig | None = None) -> None:
        self._config = config or GridConfig()
        self._tiles: dict[TileKey, LogOddsArray] = {}
        self._versions: dict[TileKey, int] = {}
        self._dirty: set[TileKey] = set()
        self._beam_counts = BeamCounts()
        self._code_delta = np.array(
            [0.0, self._config.l_free, self._config.l_occ], dtype=np.float32
        )

    # -- inspection --

    @property
    def config(self) -> GridConfig:
        return self._config

    @property
    def tiles(self) -> Mapping[TileKey, LogOddsArray]:
        """Read-only view of the tiles (float32 (T, T) log-odds, ``tile[r, c]``, row = y).
        Do not write into the arrays: use :meth:`set_tile` so versions stay right."""
        return MappingProxyType(self._tiles)

    @property
    def beam_counts(self) -> BeamCounts:
        """Beams used as hits, as no-return clears, and skipped, over all scans so far."""
        return self._beam_counts

    def version(self, key: TileKey) -> int:
        """How many times tile ``key`` changed (0: never)."""
        return self._versions.get(key, 0)

    def versions(self) -> dict[TileKey, int]:
        return dict(self._versions)

    def pop_dirty(self) -> set[TileKey]:
        """Keys of tiles changed since the last call."""
        dirty, self._dirty = self._dirty, set()
        return dirty

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """Global cell ``(ci, cj)`` containing the point."""
        res = self._config.resolution_m
        return math.floor(x_m / res), math.floor(y_m / res)

    def log_odds_at(self, points_xy: npt.ArrayLike) -> LogOddsArray:
        """Log-odds (n,) of the cells containing ``points_xy`` (n, 2) m; 0 where unmapped."""
        pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        out = np.zeros(len(pts), dtype=np.float32)
        finite = np.all(np.isfinite(pts), axis=1)
        cells = np.zeros((len(pts), 2), dtype=np.int64)
        cells[finite] = np.floor(pts[finite] / self._config.resolution_m).astype(np.int64)
        t = self._config.tile_cells
        tiles_ij = cells // t
        local = cells - tiles_ij * t
        for key in {(int(a), int(b)) for a, b in tiles_ij[finite]}:
            tile = self._tiles.get(key)
            if tile is None:
                continue
            sel = finite & (tiles_ij[:, 0] == key[0]) & (tiles_ij[:, 1] == key[1])
            out[sel] = tile[local[sel, 1], local[sel, 0]]
        return out

    def explored_area_m2(self) -> float:
        """Area of cells with any net evidence (log-odds != 0), m²."""
        n = sum(int(np.count_nonzero(t)) for t in self._tiles.values())
        return n * self._config.resolution_m**2

    def same_cells(self, other: OccupancyGrid) -> bool:
        """True if both grids hold identical log-odds everywhere (empty tiles count as absent)."""
        if self._config.tile_cells != other._config.tile_cells:
            return False
        for key in self._tiles.keys() | other._tiles.keys():
            a, b = self._tiles.get(key), other._tiles.get(key)
            if a is None or b is None:
                if np.any(a if b is None else b):
                    return False
            elif not np.array_equal(a, b):
                return False
        return True

    # -- updating --

    def trace_scan(
        self,
        pose: tuple[float, float, float],
        ranges: npt.ArrayLike,
        angles: npt.ArrayLike,
        max_range: float,
        min_range: float = 0.0,
    ) -> ScanCells:
        """The cells a scan marks, without changing the grid; see :func:`trace_scan`."""
        return trace_scan(
            pose,
            ranges,
            angles,
            resolution_m=self._config.resolution_m,
            max_range_m=max_range,
            min_range_m=min_range,
        )

    def integrate_scan(
        self,
        pose: tuple[float, float, float],
        ranges: npt.ArrayLike,
        angles: npt.ArrayLike,
        max_range: float,
        min_range: float = 0.0,
    ) -> int:
        """Trace and apply one scan (pose in the team frame, angles in the sensor frame, m and
        rad). Returns the number of cells updated (each at most once per scan)."""
        return self.apply(self.trace_scan(pose, ranges, angles, max_range, min_range))

    def apply(self, cells: ScanCells) -> int:
        """Add ``l_free`` / ``l_occ`` to the marked cells, clamp, and bump changed tiles."""
        self._beam_counts = self._beam_counts + cells.counts
        if cells.codes.size == 0:
            return 0
        cfg = self._config
        ci0, cj0 = cells.origin_cell
        h, w = cells.codes.shape
        delta = np.take(self._code_delta, cells.codes)
        # One vectorised add + clamp over the scan's window, then copy back only tiles that
        # changed (a saturated tile re-seen gets no version bump and is not re-sent).
        before = self.window(ci0, cj0, ci0 + w, cj0 + h)
        after = before + delta
        np.clip(after, np.float32(cfg.l_min), np.float32(cfg.l_max), out=after)
        t = cfg.tile_cells
        tx0, ty0 = ci0 // t, cj0 // t
        # Window offsets where each tile's rows / columns start; per-tile "changed" in 2 calls.
        row_starts = np.maximum(np.arange(ty0, (cj0 + h - 1) // t + 1) * t - cj0, 0)
        col_starts = np.maximum(np.arange(tx0, (ci0 + w - 1) // t + 1) * t - ci0, 0)
        changed = np.logical_or.reduceat(
            np.logical_or.reduceat(after != before, row_starts, axis=0), col_starts, axis=1
        )
        for iy, ix in zip(*np.nonzero(changed), strict=True):
            ty, tx = ty0 + int(iy), tx0 + int(ix)
            r_lo, r_hi = max(ty * t, cj0), min((ty + 1) * t, cj0 + h)
            c_lo, c_hi = max(tx * t, ci0), min((tx + 1) * t, ci0 + w)
            key = (tx, ty)
            tile = self._tiles.get(key)
            if tile is None:
                tile = self._tiles[key] = np.zeros((t, t), dtype=np.float32)
            tile[r_lo - ty * t : r_hi - ty * t, c_lo - tx * t : c_hi - tx * t] = after[
                r_lo - cj0 : r_hi - cj0, c_lo - ci0 : c_hi - ci0
            ]
            self._touch(key)
        return int(np.count_nonzero(cells.codes))

    def set_tile(self, key: TileKey, log_odds: npt.ArrayLike) -> bool:
        """Replace a tile (float32 log-odds (T, T) on the lattice within [l_min, l_max]).
        Returns True if it changed. Raises GeometryError for a bad shape or value."""
        tile = self._checked_tile(log_odds)
        old = self._tiles.get(key)
        if old is None and not tile.any():
            return False
        if old is not None and np.array_equal(old, tile):
            return False
        self._tiles[key] = tile
        self._touch(key)
        return True

    def restore_tile(self, key: TileKey, data: bytes, version: int) -> None:
        """Put back a tile saved with ``encode_tile`` at its saved ``version`` (a restarting
        robot resumes its map, and its versions keep growing past what a sink already holds)."""
        if version < 0:
            raise GeometryError(f"tile version must be >= 0, got {version}")
        self._tiles[key] = self._checked_tile(self.decode_tile(data, self._config.tile_cells))
        self._versions[key] = max(version, self._versions.get(key, 0))
        self._dirty.discard(key)

    def _touch(self, key: TileKey) -> None:
        self._versions[key] = self._versions.get(key, 0) + 1
        self._dirty.add(key)

    def _checked_tile(self, log_odds: npt.ArrayLike) -> LogOddsArray:
        cfg = self._config
        tile = np.array(log_odds, dtype=np.float32)
        if tile.shape != (cfg.tile_cells, cfg.tile_cells):
            raise GeometryError(
                f"tile must be ({cfg.tile_cells}, {cfg.tile_cells}), got {tile.shape}"
            )
        scaled = tile * np.float32(2**cfg.step_exponent)
        if not np.all(np.isfinite(tile)) or not np.array_equal(scaled, np.rint(scaled)):
            raise GeometryError(f"tile values must be finite multiples of {cfg.log_odds_step}")
        if tile.size and (tile.min() < cfg.l_min or tile.max() > cfg.l_max):
            raise GeometryError(f"tile values must lie within [{cfg.l_min}, {cfg.l_max}]")
        return tile

    # -- wire --

    def encode_tile(self, key: TileKey) -> bytes:
        """Quantised + zlib-compressed bytes of one tile (an absent tile encodes as unknown)."""
        tile = self._tiles.get(key)
        if tile is None:
            t = self._config.tile_cells
            tile = np.zeros((t, t), dtype=np.float32)
        return encode_tile(tile, self._config.step_exponent)

    @staticmethod
    def decode_tile(data: bytes, tile_cells: int = 64) -> LogOddsArray:
        """Exact inverse of :meth:`encode_tile`; raises :class:`WireError` on bad bytes."""
        return decode_tile(data, tile_cells)

    # -- dense views --

    def bounds_cells(self, *, crop: bool = False) -> tuple[int, int, int, int] | None:
        """``(ci0, cj0, ci1, cj1)`` half-open bounds of all tiles (``crop``: of non-zero cells),
        or None for an empty grid."""
        t = self._config.tile_cells
        keys = [k for k, v in self._tiles.items() if not crop or v.any()]
        if not keys:
            return None
        if not crop:
            txs = [k[0] for k in keys]
            tys = [k[1] for k in keys]
            return min(txs) * t, min(tys) * t, (max(txs) + 1) * t, (max(tys) + 1) * t
        ci0 = cj0 = math.inf
        ci1 = cj1 = -math.inf
        for key in keys:
            rows, cols = np.nonzero(self._tiles[key])
            ci0 = min(ci0, key[0] * t + int(cols.min()))
            ci1 = max(ci1, key[0] * t + int(cols.max()) + 1)
            cj0 = min(cj0, key[1] * t + int(rows.min()))
            cj1 = max(cj1, key[1] * t + int(rows.max()) + 1)
        return int(ci0), int(cj0), int(ci1), int(cj1)

    def to_dense(self, *, crop: bool = False) -> tuple[LogOddsArray, tuple[float, float]]:
        """``(log_odds (H, W) float32, (x_m, y_m))``: row 0 = lowest y; the origin is the
        lower-left corner of cell [0, 0]. ``crop`` trims to cells with evidence. An empty grid
        gives a (0, 0) array at (0, 0)."""
        bounds = self.bounds_cells(crop=crop)
        if bounds is None:
            return np.zeros((0, 0), dtype=np.float32), (0.0, 0.0)
        return self.window(*bounds), self._corner_m(bounds[0], bounds[1])

    def window(self, ci0: int, cj0: int, ci1: int, cj1: int) -> LogOddsArray:
        """Dense log-odds of global cells ``[ci0, ci1) × [cj0, cj1)`` as (cj1-cj0, ci1-ci0)."""
        t = self._config.tile_cells
        out = np.zeros((max(0, cj1 - cj0), max(0, ci1 - ci0)), dtype=np.float32)
        if out.size == 0:
            return out
        tx0, tx1 = ci0 // t, (ci1 - 1) // t + 1
        ty0, ty1 = cj0 // t, (cj1 - 1) // t + 1
        keys: Iterable[TileKey]
        if (tx1 - tx0) * (ty1 - ty0) <= len(self._tiles):
            keys = ((tx, ty) for ty in range(ty0, ty1) for tx in range(tx0, tx1))
        else:
            keys = list(self._tiles)
        for tx, ty in keys:
            tile = self._tiles.get((tx, ty))
            if tile is None:
                continue
            c_lo, c_hi = max(tx * t, ci0), min((tx + 1) * t, ci1)
            r_lo, r_hi = max(ty * t, cj0), min((ty + 1) * t, cj1)
            if c_lo < c_hi and r_lo < r_hi:
                out[r_lo - cj0 : r_hi - cj0, c_lo - ci0 : c_hi - ci0] = tile[
                    r_lo - ty * t : r_hi - ty * t, c_lo - tx * t : c_hi - tx * t
                ]
        return out

    def probability_dense(
        self, *, crop: bool = False
    ) -> tuple[npt.NDArray[np.float64], tuple[float, float]]:
        """Occupancy probability (H, W) and origin, as :meth:`to_dense`."""
        log_odds, origin = self.to_dense(crop=crop)
        return log_odds_to_probability(log_odds), origin

    def occupancy_dense(
        self, *, crop: bool = False
    ) -> tuple[npt.NDArray[np.int8], tuple[float, float]]:
        """OccupancyGrid values (H, W) in {-1, 0, 100} and origin, as :meth:`to_dense`."""
        log_odds, origin = self.to_dense(crop=crop)
        return classify_log_odds(log_odds, self._config), origin

    def _corner_m(self, ci: int, cj: int) -> tuple[float, float]:
        res = self._config.resolution_m
        return ci * res, cj * res

    # -- files --

    def save_map_server(self, path_yaml: Path | str, *, crop: bool = True) -> Path:
        """Write ROS map_server YAML + PGM (trinary, map_saver values); returns the PGM path.
        An empty grid writes a single unknown cell at the origin."""
        occupancy, origin = self.occupancy_dense(crop=crop)
        if occupancy.size == 0:
            occupancy = np.full((1, 1), UNKNOWN, dtype=np.int8)
        return mapio.write_map_server(path_yaml, occupancy, self._config.resolution_m, origin)

    @classmethod
    def load_map_server(
        cls, path_yaml: Path | str, config: GridConfig | None = None
    ) -> OccupancyGrid:
        """A grid from a map_server map: occupied → ``l_max``, free → ``l_min``, unknown → 0,
        scale-mode values → their log-odds on the lattice. The map is resampled (nearest cell
        centre) onto this grid's lattice, so any origin and resolution load; the file's yaw is
        ignored with a warning, as most of ROS does."""
        image = mapio.read_map_server(path_yaml)
        if config is None:
            config = GridConfig(resolution_m=image.resolution_m)
        if image.origin[2] != 0.0:
            _log.warning("%s: map yaw %.4f rad ignored", image.path, image.origin[2])
        occ = image.occupancy
        known = occ >= 0
        p = np.where(known, occ.astype(np.float64) / 100.0, 0.5)
        step = config.log_odds_step
        snapped = np.rint(probability_to_log_odds(p) / step) * step
        src = np.clip(snapped, config.l_min, config.l_max).astype(np.float32)
        src[~known] = 0.0
        grid = cls(config)
        grid._paste_world(src, image.resolution_m, image.origin[:2])
        return grid

    @classmethod
    def from_dense(
        cls,
        log_odds: npt.ArrayLike,
        origin_xy: tuple[float, float] = (0.0, 0.0),
        config: GridConfig | None = None,
        *,
        resolution_m: float | None = None,
    ) -> OccupancyGrid:
        """A grid from dense log-odds (H, W), row 0 = lowest y, lower-left corner at
        ``origin_xy``, cells of ``resolution_m`` (default: the config's). Off-lattice origins
        or other resolutions are resampled by nearest cell centre. Values must lie on the
        log-odds lattice within [l_min, l_max] (GeometryError otherwise)."""
        grid = cls(config)
        src = np.asarray(log_odds, dtype=np.float32)
        if src.ndim != 2:
            raise GeometryError(f"dense log-odds must be (H, W), got {src.shape}")
        if src.size:
            res = grid.config.resolution_m if resolution_m is None else resolution_m
            grid._paste_world(src, res, (float(origin_xy[0]), float(origin_xy[1])))
        return grid

    def _paste_world(
        self, src: LogOddsArray, src_resolution_m: float, src_origin_xy: tuple[float, float]
    ) -> None:
        """Set this grid's cells whose centres fall inside ``src`` (row 0 = lowest y) to the
        nearest ``src`` value."""
        res = self._config.resolution_m
        h, w = src.shape
        ox, oy = src_origin_xy
        ci0 = math.floor(ox / res)
        cj0 = math.floor(oy / res)
        ci1 = math.ceil((ox + w * src_resolution_m) / res)
        cj1 = math.ceil((oy + h * src_resolution_m) / res)
        cx = (np.arange(ci0, ci1) + 0.5) * res
        cy = (np.arange(cj0, cj1) + 0.5) * res
        sc = np.floor((cx - ox) / src_resolution_m).astype(np.int64)
        sr = np.floor((cy - oy) / src_resolution_m).astype(np.int64)
        ok_c, ok_r = (sc >= 0) & (sc < w), (sr >= 0) & (sr < h)
        dense = np.zeros((cj1 - cj0, ci1 - ci0), dtype=np.float32)
        dense[np.ix_(ok_r, ok_c)] = src[np.ix_(sr[ok_r], sc[ok_c])]
        self._paste_cells(dense, ci0, cj0)

    def _paste_cells(self, dense: LogOddsArray, ci0: int, cj0: int) -> None:
        t = self._config.tile_cells
        h, w = dense.shape
        for ty in range(cj0 // t, (cj0 + h - 1) // t + 1):
            for tx in range(ci0 // t, (ci0 + w - 1) // t + 1):
                tile = self.window(tx * t, ty * t, (tx + 1) * t, (ty + 1) * t)
                c_lo, c_hi = max(tx * t, ci0), min((tx + 1) * t, ci0 + w)
                r_lo, r_hi = max(ty * t, cj0), min((ty + 1) * t, cj0 + h)
                tile[r_lo - ty * t : r_hi - ty * t, c_lo - tx * t : c_hi - tx * t] = dense[
                    r_lo - cj0 : r_hi - cj0, c_lo - ci0 : c_hi - ci0
                ]
                self.set_tile((tx, ty), tile)

    def render_png(
        self,
        path: Path | str,
        *,
        trajectories: Mapping[str, npt.ArrayLike] | None = None,
        truth: TruthGrid | npt.ArrayLike | None = None,
        scale: int = 1,
        margin_m: float = 0.25,
    ) -> None:
        """Write the map as an RGB PNG like the paper's figures: free white (254), occupied
        black, unknown grey (205), truth walls red, trajectories (n, 2) m as coloured lines
        with a dot at the start. ``truth`` as a bare bool array is taken at this grid's
        resolution with its corner at the world origin. ``scale`` pixels per cell."""
        png.write_png(
            path,
            self.render(trajectories=trajectories, truth=truth, scale=scale, margin_m=margin_m),
        )

    def render(
        self,
        *,
        trajectories: Mapping[str, npt.ArrayLike] | None = None,
        truth: TruthGrid | npt.ArrayLike | None = None,
        scale: int = 1,
        margin_m: float = 0.25,
    ) -> npt.NDArray[np.uint8]:
        """The image :meth:`render_png` writes, as uint8 (H, W, 3), row 0 = top (max y)."""
        if not 1 <= scale <= 64:
            raise GeometryError(f"render scale must be within 1..64, got {scale}")
        res = self._config.resolution_m
        truth_grid = _as_truth(truth, res)
        tracks = {name: _finite_points(pts, name) for name, pts in (trajectories or {}).items()}
        # Extent in cells: the map, the truth and every trajectory, plus a margin. Metric
        # boxes are snapped with a little slack so 0.55 m / 0.05 m is 11 cells, not 12.
        boxes: list[tuple[int, int, int, int]] = []
        bounds = self.bounds_cells(crop=True)
        if bounds is not None:
            boxes.append(bounds)
        metric: list[tuple[float, float, float, float]] = []
        if truth_grid is not None:
            metric.append(truth_grid.extent_m())
        for pts in tracks.values():
            if len(pts):
                lo, hi = pts.min(axis=0), pts.max(axis=0)
                metric.append((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))
        for x0, y0, x1, y1 in metric:
            boxes.append(
                (
                    math.floor(x0 / res + 1e-9),
                    math.floor(y0 / res + 1e-9),
                    max(math.ceil(x1 / res - 1e-9), math.floor(x0 / res + 1e-9) + 1),
                    max(math.ceil(y1 / res - 1e-9), math.floor(y0 / res + 1e-9) + 1),
                )
            )
        if not boxes:
            boxes.append((0, 0, 1, 1))
        pad = max(0, math.ceil(margin_m / res - 1e-9))
        ci0 = min(b[0] for b in boxes) - pad
        cj0 = min(b[1] for b in boxes) - pad
        ci1 = max(b[2] for b in boxes) + pad
        cj1 = max(b[3] for b in boxes) + pad
        if (ci1 - ci0) * (cj1 - cj0) * scale * scale > png._MAX_PIXELS:
            raise GeometryError("render extent too large; lower scale or crop the inputs")

        classes = classify_log_odds(self.window(ci0, cj0, ci1, cj1), self._config)
        grey = np.full(classes.shape, mapio.PGM_UNKNOWN, dtype=np.uint8)
        grey[classes == FREE] = mapio.PGM_FREE
        grey[classes == OCCUPIED] = mapio.PGM_OCCUPIED
        rgb = np.repeat(grey[:, :, None], 3, axis=2)
        if truth_grid is not None:
            walls = truth_grid.occupied_on(ci0, cj0, ci1, cj1, res)
            rgb[walls] = (255, 0, 0)
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
        px_m = res / scale
        for index, pts in enumerate(tracks.values()):
            colour = _PALETTE[index % len(_PALETTE)]
            if len(pts) == 0:
                continue
            px = (pts - (ci0 * res, cj0 * res)) / px_m
            cols, rows = _polyline_pixels(px)
            ok = (cols >= 0) & (cols < rgb.shape[1]) & (rows >= 0) & (rows < rgb.shape[0])
            rgb[rows[ok], cols[ok]] = colour
            c0, r0 = int(px[0, 0]), int(px[0, 1])
            dot = max(1, scale)
            rgb[max(r0 - dot, 0) : r0 + dot + 1, max(c0 - dot, 0) : c0 + dot + 1] = colour
        return np.ascontiguousarray(rgb[::-1])


_PALETTE = ((31, 119, 180), (44, 160, 44), (255, 127, 14), (148, 103, 189), (23, 190, 207))


def _finite_points(points: npt.ArrayLike, name: str) -> FloatArray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise GeometryError(f"trajectory {name!r} must be (n, 2) metres, got {pts.shape}")
    return pts[np.all(np.isfinite(pts), axis=1)]


def _polyline_pixels(px: FloatArray) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Pixels under a polyline given in pixel units, sampled at <= 0.5 px steps."""
    if len(px) == 1:
        p = np.floor(px).astype(np.int64)
        return p[:, 0], p[:, 1]
    seg = np.diff(px, axis=0)
    n = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) * 2.0)).astype(np.int64)
    which = np.repeat(np.arange(len(seg)), n)
    frac = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / n[which]
    pts = px[which] + seg[which] * frac[:, None]
    pts = np.vstack([pts, px[-1:]])
    p = np.floor(pts).astype(np.int64)
    return p[:, 0], p[:, 1]


# --- merging ----------------------------------------------------------------------------------


class MergedGrid:
    """The sink's state: each robot's latest tile per key, and their fused map.

    Fusion rule: per cell, the sum over robots of each robot's latest log-odds, then clamped
    to ``[l_min, l_max]`` (independent evidence adds in log-odds). The state is a join
    semilattice, (robot, key) → highest version: applying the same tiles in any order, any
    grouping, any number of times gives the same state, and :meth:`join` of two MergedGrids
    is commutative, associative and idempotent. The sum is kept unclamped (exact int32 lattice
    units), so the clamp is applied once, at the end.

    A (robot, key, version) triple must name one content; a second, different payload with an
    already held version is ignored (first writer wins).
    """

    def __init__(self, config: GridConfig | None = None) -> None:
        self._config = config or GridConfig()
        self._held: dict[str, dict[TileKey, tuple[int, npt.NDArray[np.int8]]]] = {}
        self._sum: dict[TileKey, npt.NDArray[np.int32]] = {}
        self._fused_version: dict[TileKey, int] = {}
        self._dirty: set[TileKey] = set()

    @property
    def config(self) -> GridConfig:
        return self._config

    def apply(self, robot: str, key: TileKey, version: int, data: bytes | npt.ArrayLike) -> bool:
        """Take robot's tile ``key`` at ``version`` (encoded bytes or float32 log-odds).

        Returns True if the held state advanced; False (and nothing changes) when the version
        is not newer than the one held for (robot, key). Raises :class:`WireError` for a bad
        payload, version or key.
        """
        if not isinstance(version, int) or isinstance(version, bool) or version < 0:
            raise WireError(f"tile version must be an int >= 0, got {version!r}")
        if not (len(key) == 2 and all(isinstance(v, int | np.integer) for v in key)):
            raise WireError(f"tile key must be (tx, ty) ints, got {key!r}")
        key = (int(key[0]), int(key[1]))
        old = self._held.get(robot, {}).get(key)
        if old is not None and version <= old[0]:
            return False
        units = self._units(data)
        self._held.setdefault(robot, {})[key] = (version, units)
        if old is not None and old[1].tobytes() == units.tobytes():
            return True  # a new version with the same content: the fused map is unchanged
        total = self._sum.get(key)
        if total is None:
            total = self._sum[key] = np.zeros(units.shape, dtype=np.int32)
        total += units
        if old is not None:
            total -= old[1]
        self._fused_version[key] = self._fused_version.get(key, 0) + 1
        self._dirty.add(key)
        return True

    def _units(self, data: bytes | npt.ArrayLike) -> npt.NDArray[np.int8]:
        cfg = self._config
        if isinstance(data, bytes | bytearray | memoryview):
            units, exponent = decode_tile_units(data, cfg.tile_cells)
            if exponent != cfg.step_exponent:
                raise WireError(
                    f"tile log-odds step 2**-{exponent} differs from this grid's "
                    f"{cfg.log_odds_step}"
                )
            return units
        tile = np.asarray(data, dtype=np.float64)
        if tile.shape != (cfg.tile_cells, cfg.tile_cells):
            raise WireError(f"tile must be ({cfg.tile_cells}, {cfg.tile_cells}), got {tile.shape}")
        scaled = tile * 2**cfg.step_exponent
        if not np.all(np.isfinite(scaled)) or not np.array_equal(scaled, np.rint(scaled)):
            raise WireError(f"tile values must be finite multiples of {cfg.log_odds_step}")
        if np.any(np.abs(scaled) > 127):
            raise WireError("tile values exceed 127 lattice steps")
        quantised: npt.NDArray[np.int8] = scaled.astype(np.int8)
        return quantised

    def join(self, other: MergedGrid) -> int:
        """Absorb another sink's holdings (semilattice join); returns tiles taken."""
        taken = 0
        for robot, tiles in other._held.items():
            for key, (version, units) in tiles.items():
                taken += self._apply_units(robot, key, version, units)
        return taken

    def _apply_units(
        self, robot: str, key: TileKey, version: int, units: npt.NDArray[np.int8]
    ) -> bool:
        scale = np.float32(2.0**-self._config.step_exponent)
        return self.apply(robot, key, version, units.astype(np.float32) * scale)

    def holdings(self) -> dict[str, dict[TileKey, int]]:
        """Versions held per robot and key, for "send me tiles newer than these"."""
        return {robot: {k: v for k, (v, _) in tiles.items()} for robot, tiles in self._held.items()}

    def robots(self) -> list[str]:
        return sorted(self._held)

    def pop_dirty(self) -> set[TileKey]:
        """Keys whose fused tile may have changed since the last call."""
        dirty, self._dirty = self._dirty, set()
        return dirty

    def fused_tile(self, key: TileKey) -> LogOddsArray:
        """The fused, clamped float32 log-odds of one tile (zeros if nobody sent it)."""
        cfg = self._config
        total = self._sum.get(key)
        if total is None:
            return np.zeros((cfg.tile_cells, cfg.tile_cells), dtype=np.float32)
        limit = 2**cfg.step_exponent
        lo, hi = round(cfg.l_min * limit), round(cfg.l_max * limit)
        return np.clip(total, lo, hi).astype(np.float32) * np.float32(1.0 / limit)

    def merged(self) -> OccupancyGrid:
        """A new OccupancyGrid of the fused map. Its tile versions are the fused versions
        (they advance whenever a contributing robot tile changes)."""
        grid = OccupancyGrid(self._config)
        for key, version in self._fused_version.items():
            tile = self.fused_tile(key)
            if tile.any():
                grid._tiles[key] = tile
                grid._versions[key] = version
        return grid


def merge(
    sources: Iterable[OccupancyGrid | MergedGrid | Mapping[TileKey, npt.ArrayLike]],
    *,
    config: GridConfig | None = None,
) -> OccupancyGrid:
    """Fuse many maps into one: the sum of all sources' log-odds per cell, clamped once.

    A :class:`MergedGrid` contributes its robots' holdings (joined by latest version per
    (robot, key), so two sinks sharing a robot count it once); every OccupancyGrid or tile
    mapping is its own contributor. The result does not depend on the order of ``sources``.
    Nesting (``merge([merge([a, b]), c])``) clamps twice and equals the flat merge only where
    no intermediate cell saturates: keep a MergedGrid and :meth:`MergedGrid.join` for exact
    associativity.
    """
    items = list(sources)
    if config is None:
        config = next((s.config for s in items if isinstance(s, OccupancyGrid | MergedGrid)), None)
    fused = MergedGrid(config)
    for index, source in enumerate(items):
        if isinstance(source, MergedGrid):
            fused.join(source)
            continue
        if isinstance(source, OccupancyGrid):
            tiles: Mapping[TileKey, npt.ArrayLike] = source.tiles
        else:
            tiles = source
        name = f"\x00source-{index}"  # cannot collide with a robot name from the wire
        for key, tile in tiles.items():
            fused.apply(name, key, 1, tile)
    return fused.merged()


# --- map comparison ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TruthGrid:
    """Ground truth: ``occupied`` bool (H, W), row 0 = lowest y, ``origin_xy`` the lower-left
    corner of cell [0, 0] in the team frame. ``free`` marks cells a robot could see as free;
    the default (None) is every non-occupied cell. Cells neither occupied nor free (solid rock,
    outside the world) are truth-unknown: the truth image shows them grey."""

    occupied: BoolArray
    resolution_m: float
    origin_xy: tuple[float, float] = (0.0, 0.0)
    free: BoolArray | None = None

    def __post_init__(self) -> None:
        occ = np.asarray(self.occupied)
        if occ.ndim != 2 or occ.size == 0:
            raise GeometryError(f"truth occupied must be a non-empty (H, W) array, got {occ.shape}")
        object.__setattr__(self, "occupied", occ.astype(np.bool_, copy=False))
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise GeometryError(f"truth resolution_m must be > 0, got {self.resolution_m}")
        if not all(math.isfinite(v) for v in self.origin_xy) or len(self.origin_xy) != 2:
            raise GeometryError(f"truth origin_xy must be two finite numbers: {self.origin_xy}")
        if self.free is not None:
            free = np.asarray(self.free).astype(np.bool_, copy=False)
            if free.shape != occ.shape:
                raise GeometryError(f"truth free {free.shape} differs from occupied {occ.shape}")
            object.__setattr__(self, "free", free & ~occ)

    @classmethod
    def from_map_server(cls, path_yaml: Path | str) -> TruthGrid:
        """Truth from a map_server map: 100 occupied, 0 free, -1 truth-unknown."""
        image = mapio.read_map_server(path_yaml)
        return cls(
            image.occupancy == OCCUPIED,
            image.resolution_m,
            image.origin[:2],
            free=image.occupancy == FREE,
        )

    def classes(self) -> npt.NDArray[np.int8]:
        """The truth image as OccupancyGrid values (H, W) in {-1, 0, 100}."""
        out = np.full(self.occupied.shape, UNKNOWN, dtype=np.int8)
        out[~self.occupied if self.free is None else self.free] = FREE
        out[self.occupied] = OCCUPIED
        return out

    def extent_m(self) -> tuple[float, float, float, float]:
        h, w = self.occupied.shape
        x0, y0 = self.origin_xy
        return x0, y0, x0 + w * self.resolution_m, y0 + h * self.resolution_m

    def cell_centres(self) -> tuple[FloatArray, FloatArray]:
        """x (W,) and y (H,) of the cell centres, metres."""
        h, w = self.occupied.shape
        res = self.resolution_m
        return (
            self.origin_xy[0] + (np.arange(w, dtype=np.float64) + 0.5) * res,
            self.origin_xy[1] + (np.arange(h, dtype=np.float64) + 0.5) * res,
        )

    def occupied_on(self, ci0: int, cj0: int, ci1: int, cj1: int, res: float) -> BoolArray:
        """Truth walls on another lattice's cells ``[ci0, ci1) × [cj0, cj1)``: a cell is a
        wall if its centre samples a wall or a wall cell's centre falls in it (so thin walls
        survive resampling in both directions)."""
        out = np.zeros((cj1 - cj0, ci1 - ci0), dtype=np.bool_)
        x0, y0 = self.origin_xy
        h, w = self.occupied.shape
        cx = (np.arange(ci0, ci1) + 0.5) * res
        cy = (np.arange(cj0, cj1) + 0.5) * res
        sc = np.floor((cx - x0) / self.resolution_m).astype(np.int64)
        sr = np.floor((cy - y0) / self.resolution_m).astype(np.int64)
        ok_c, ok_r = (sc >= 0) & (sc < w), (sr >= 0) & (sr < h)
        out[np.ix_(ok_r, ok_c)] = self.occupied[np.ix_(sr[ok_r], sc[ok_c])]
        rows, cols = np.nonzero(self.occupied)
        tc = np.floor((x0 + (cols + 0.5) * self.resolution_m) / res).astype(np.int64) - ci0
        tr = np.floor((y0 + (rows + 0.5) * self.resolution_m) / res).astype(np.int64) - cj0
        ok = (tc >= 0) & (tc < out.shape[1]) & (tr >= 0) & (tr < out.shape[0])
        out[tr[ok], tc[ok]] = True
        return out


def _as_truth(truth: TruthGrid | npt.ArrayLike | None, resolution_m: float) -> TruthGrid | None:
    if truth is None or isinstance(truth, TruthGrid):
        return truth
    return TruthGrid(np.asarray(truth, dtype=np.bool_), resolution_m)


@dataclass(frozen=True, slots=True)
class MapError:
    """A map against ground truth, evaluated on the truth's cells (its extent and lattice).

    Each truth cell has a class, unknown / free / occupied (see :class:`TruthGrid`), and so
    has the estimate at that cell's centre (nearest estimate cell; unmapped cells are
    unknown). ``confusion[i, j]`` counts cells of truth class i and estimate class j, in the
    order (unknown, free, occupied).

    * ``absolute_pixel_error`` (the paper's metric, §IV-B): cells whose class differs, i.e.
      pixels that differ between the rendered map image and the truth image. **Unknown
      counts as its own colour**: an unexplored cell where the truth is free or occupied is an
      error, which is why the error falls as exploration proceeds; an estimate-unknown cell
      where the truth is unknown is correct.
    * ``normalised``: ``absolute_pixel_error / n_cells`` in [0, 1], comparable across worlds.
    * ``known_error``: among cells the estimate classifies (free or occupied), the fraction
      that disagree with the truth; map quality independent of coverage (0 if none known).
    * ``coverage``: the fraction of truth free-or-occupied cells the estimate classifies.
    * ``occupied_precision`` / ``occupied_recall`` / ``occupied_f1``: the occupied class with a
      match tolerance ``tolerance_m`` (a wall cell counts as found if an estimated wall lies
      within it, and vice versa). 0 when a denominator is 0.
    """

    absolute_pixel_error: int
    normalised: float
    n_cells: int
    confusion: npt.NDArray[np.int64]
    known_error: float
    coverage: float
    occupied_precision: float
    occupied_recall: float
    occupied_f1: float
    tolerance_m: float


def _class_index(classes: npt.NDArray[np.int8]) -> npt.NDArray[np.int64]:
    """0 unknown, 1 free, 2 occupied: the row/column order of ``MapError.confusion``."""
    index: npt.NDArray[np.int64] = (classes == FREE).astype(np.int64)
    index += 2 * (classes == OCCUPIED)
    return index


def compare_maps(
    estimate: OccupancyGrid,
    truth: TruthGrid | npt.ArrayLike,
    resolution_m: float | None = None,
    origin_xy: tuple[float, float] | None = None,
    *,
    tolerance_m: float = 0.0,
) -> MapError:
    """Compare ``estimate`` with ground truth; see :class:`MapError` for every figure.

    ``truth`` is a :class:`TruthGrid`, or a bool occupied array (H, W), row 0 = lowest y, with
    ``resolution_m`` and ``origin_xy`` (its lower-left corner). Alignment is by world
    coordinates: both maps are in the team frame, so no registration is done.
    """
    if not isinstance(truth, TruthGrid):
        if resolution_m is None or origin_xy is None:
            raise GeometryError("a bare truth array needs resolution_m and origin_xy")
        truth = TruthGrid(np.asarray(truth, dtype=np.bool_), resolution_m, origin_xy)
    if not (math.isfinite(tolerance_m) and tolerance_m >= 0):
        raise GeometryError(f"tolerance_m must be >= 0, got {tolerance_m}")
    truth_classes = truth.classes()
    est_classes = classify_log_odds(_sample_on_truth(estimate, truth), estimate.config)

    ti = _class_index(truth_classes).ravel()
    ei = _class_index(est_classes).ravel()
    confusion = np.bincount(ti * 3 + ei, minlength=9).reshape(3, 3).astype(np.int64)

    n_cells = int(truth_classes.size)
    wrong = n_cells - int(np.trace(confusion))
    est_known = int(confusion[:, 1:].sum())
    known_wrong = est_known - int(confusion[1, 1] + confusion[2, 2])
    truth_known = int(confusion[1:, :].sum())
    covered = int(confusion[1:, 1:].sum())

    precision, recall = _occupied_matching(
        truth.occupied, est_classes == OCCUPIED, tolerance_m / truth.resolution_m
    )
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return MapError(
        absolute_pixel_error=wrong,
        normalised=wrong / n_cells,
        n_cells=n_cells,
        confusion=confusion,
        known_error=known_wrong / est_known if est_known else 0.0,
        coverage=covered / truth_known if truth_known else 0.0,
        occupied_precision=precision,
        occupied_recall=recall,
        occupied_f1=f1,
        tolerance_m=tolerance_m,
    )


def _sample_on_truth(estimate: OccupancyGrid, truth: TruthGrid) -> LogOddsArray:
    """Estimate log-odds at every truth cell centre (H, W)."""
    res = estimate.config.resolution_m
    cx, cy = truth.cell_centres()
    ec = np.floor(cx / res).astype(np.int64)
    er = np.floor(cy / res).astype(np.int64)
    window = estimate.window(int(ec.min()), int(er.min()), int(ec.max()) + 1, int(er.max()) + 1)
    return window[np.ix_(er - er.min(), ec - ec.min())]


def _occupied_matching(
    truth_occ: BoolArray, est_occ: BoolArray, tolerance_cells: float
) -> tuple[float, float]:
    """(precision, recall) of occupied cells, matched within ``tolerance_cells``."""
    n_est, n_truth = int(est_occ.sum()), int(truth_occ.sum())
    if n_est == 0 or n_truth == 0:
        return 0.0, 0.0
    from scipy import ndimage  # import here: only map evaluation needs scipy

    # Distance (cells) from every cell to the nearest cell of the other class set.
    to_truth = ndimage.distance_transform_edt(~truth_occ)
    to_est = ndimage.distance_transform_edt(~est_occ)
    tol = tolerance_cells + 1e-9
    precision = float(np.count_nonzero(to_truth[est_occ] <= tol)) / n_est
    recall = float(np.count_nonzero(to_est[truth_occ] <= tol)) / n_truth
    return precision, recall


def iter_tiles(grid: OccupancyGrid) -> Iterator[tuple[TileKey, int, bytes]]:
    """``(key, version, encoded bytes)`` of every tile, e.g. to replay a map into a sink."""
    for key in sorted(grid.tiles):
        yield key, grid.version(key), grid.encode_tile(key)
