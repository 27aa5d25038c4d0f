"""Rasterising simple shapes onto a truth grid (the built-in worlds are drawn with these).

A :class:`Canvas` starts solid (all rock) and shapes are carved free or filled back. A cell is
inside a shape when its centre is, which keeps axis-aligned edges on cell boundaries exactly.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy import ndimage

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]

# Coordinates within this many cells of a cell edge are taken as on it (0.5 / 0.05 is 9.999...).
_SNAP = 1e-9


class Canvas:
    """A (H, W) grid over ``[x_min, x_max] x [y_min, y_max]`` with the origin snapped to ``res``."""

    def __init__(
        self, x_min: float, y_min: float, x_max: float, y_max: float, resolution_m: float
    ) -> None:
        res = resolution_m
        # Whole-cell origin, so world coordinates that are multiples of res are cell edges.
        self.col0 = math.floor(x_min / res + _SNAP)
        self.row0 = math.floor(y_min / res + _SNAP)
        self.width = math.ceil(x_max / res - _SNAP) - self.col0
        self.height = math.ceil(y_max / res - _SNAP) - self.row0
        self.resolution_m = res
        self.free: BoolArray = np.zeros((self.height, self.width), dtype=np.bool_)

    @property
    def origin_xy(self) -> tuple[float, float]:
        # Rounded so origins print as written (-22.7, not -22.700000000000003).
        return round(self.col0 * self.resolution_m, 9), round(self.row0 * self.resolution_m, 9)

    @property
    def occupied(self) -> BoolArray:
        out: BoolArray = ~self.free
        return out

    def _window(
        self, x_lo: float, y_lo: float, x_hi: float, y_hi: float
    ) -> tuple[slice, slice, FloatArray, FloatArray]:
        """Row/column slices covering a box, and the cell-centre coordinates inside it."""
        res = self.resolution_m
        c_lo = max(math.floor(x_lo / res) - self.col0 - 1, 0)
        c_hi = min(math.ceil(x_hi / res) - self.col0 + 1, self.width)
        r_lo = max(math.floor(y_lo / res) - self.row0 - 1, 0)
        r_hi = min(math.ceil(y_hi / res) - self.row0 + 1, self.height)
        xs: FloatArray = (np.arange(c_lo, c_hi, dtype=np.float64) + self.col0 + 0.5) * res
        ys: FloatArray = (np.arange(r_lo, r_hi, dtype=np.float64) + self.row0 + 0.5) * res
        return slice(r_lo, r_hi), slice(c_lo, c_hi), xs, ys

    def axis_box(self, x_lo: float, y_lo: float, x_hi: float, y_hi: float, *, free: bool) -> None:
        """Set the cells of an axis-aligned box (edges snap to the cell boundaries)."""
        res = self.resolution_m
        c_lo = max(round(x_lo / res) - self.col0, 0)
        c_hi = min(round(x_hi / res) - self.col0, self.width)
        r_lo = max(round(y_lo / res) - self.row0, 0)
        r_hi = min(round(y_hi / res) - self.row0, self.height)
        self.free[r_lo:r_hi, c_lo:c_hi] = free

    def oriented_box(
        self,
        cx: float,
        cy: float,
        length_m: float,
        width_m: float,
        angle_rad: float,
        *,
        free: bool,
    ) -> None:
        """Set the cells whose centres lie in a box of ``length_m`` along ``angle_rad``."""
        reach = 0.5 * math.hypot(length_m, width_m)
        rows, cols, xs, ys = self._window(cx - reach, cy - reach, cx + reach, cy + reach)
        dx = xs[None, :] - cx
        dy = ys[:, None] - cy
        ca, sa = math.cos(angle_rad), math.sin(angle_rad)
        along = dx * ca + dy * sa
        across = -dx * sa + dy * ca
        inside = (np.abs(along) <= 0.5 * length_m) & (np.abs(across) <= 0.5 * width_m)
        view = self.free[rows, cols]
        view[inside] = free

    def disc(self, cx: float, cy: float, radius_m: float, *, free: bool) -> None:
        """Set the cells whose centres lie within ``radius_m`` of ``(cx, cy)``."""
        rows, cols, xs, ys = self._window(
            cx - radius_m, cy - radius_m, cx + radius_m, cy + radius_m
        )
        inside = (xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2 <= radius_m * radius_m
        view = self.free[rows, cols]
        view[inside] = free

    def tube(
        self, points_xy: FloatArray, half_left_m: FloatArray, half_right_m: FloatArray
    ) -> None:
        """Carve a tube along a dense polyline (k, 2) with per-sample left/right half-widths.

        A cell is free when its centre is within the half-width of its nearest sample, on that
        side of the local tangent (the ends come out rounded). Nearest samples come from one
        Euclidean distance transform over seed cells, not a search per cell.
        """
        res = self.resolution_m
        reach = float(max(half_left_m.max(), half_right_m.max())) + 2 * res
        lo = points_xy.min(axis=0) - reach
        hi = points_xy.max(axis=0) + reach
        rows, cols, xs, ys = self._window(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        shape = (ys.size, xs.size)
        sc = np.clip(
            np.floor(points_xy[:, 0] / res).astype(np.intp) - self.col0 - cols.start,
            0,
            shape[1] - 1,
        )
        sr = np.clip(
            np.floor(points_xy[:, 1] / res).astype(np.intp) - self.row0 - rows.start,
            0,
            shape[0] - 1,
        )
        sample_at = np.full(shape, -1, dtype=np.intp)
        sample_at[sr, sc] = np.arange(points_xy.shape[0])
        _, (near_r, near_c) = ndimage.distance_transform_edt(sample_at < 0, return_indices=True)
        nearest = sample_at[near_r, near_c]

        tangent = np.gradient(points_xy, axis=0)
        tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-12)[:, None]
        px = xs[None, :] - points_xy[nearest, 0]
        py = ys[:, None] - points_xy[nearest, 1]
        lateral = tangent[nearest, 0] * py - tangent[nearest, 1] * px
        half = np.where(lateral >= 0, half_left_m[nearest], half_right_m[nearest])
        inside = px * px + py * py <= half * half
        view = self.free[rows, cols]
        view[inside] = True


def smooth_noise(
    rng: np.random.Generator,
    s_m: FloatArray,
    wavelengths_m: tuple[float, float],
    amplitude: float,
    terms: int = 4,
) -> FloatArray:
    """A smooth seeded signal along arc length: a sum of sines, peak at most ``amplitude``.

    Wavelengths are drawn log-uniformly in ``wavelengths_m``, phases uniformly, and weights
    normalised so the sum of absolute weights is 1.
    """
    lo, hi = math.log(wavelengths_m[0]), math.log(wavelengths_m[1])
    lam = np.exp(rng.uniform(lo, hi, terms))
    phase = rng.uniform(0.0, 2 * math.pi, terms)
    weight = rng.uniform(0.5, 1.0, terms)
    weight /= weight.sum()
    out: FloatArray = amplitude * (
        weight[:, None] * np.sin(2 * math.pi * s_m[None, :] / lam[:, None] + phase[:, None])
    ).sum(axis=0)
    return out
