"""LiDAR aid (issue #7): align one scan to the robot's own occupancy grid and return the
pose constraint it supports, in the directions the walls fix, with an honest information.

Pure numerics (numpy, scipy.ndimage): nothing here touches asyncio, Zenoh or a device. The
lead fuses the result with :meth:`teamd.teamfilter.TeamFilter.update_pose_info`.

Field
-----
Around the prior pose the grid is cut to a window covering the scan. Its occupied cells
(``p > occupied_probability``), with one-cell gaps closed (a 3×3 closing: a wall seen by few
beams is speckled, and every gap would be along-wall "texture"), give the likelihood field
``f`` = Euclidean distance (``scipy.ndimage.distance_transform_edt``) from each cell centre
to the nearest wall-cell centre, interpolated bilinearly (Thrun, Burgard & Fox 2005, §6.4).
A wall cell holds the endpoints that fell into it, so its centre is where an endpoint is
expected, to within the cell: that quantisation is why ``σ_eff`` is floored at half a cell.

Match
-----
Gauss–Newton on ``Σ ρ(f(R(θ) q_i + t))`` with Huber's ``ρ`` (Huber 1964) by reweighting;
endpoints farther than ``max_wall_distance_m`` from a known wall get weight 0 (they see what
the map does not hold yet). Jacobian of the point ``p_i = R q_i + t``:
``J_i = ∇f(p_i)ᵀ [I₂ | (−(p_y − t_y), p_x − t_x)ᵀ]``. Each step is solved only in the
eigen-directions of ``H = Σ w J Jᵀ`` above ``1e-2 λ_max``, so a direction the walls do not see
(along a corridor) stays at the prior. The iterations end when a step is below
``converged_m`` / ``converged_rad`` or stops lowering the cost (the field is piecewise
linear, so GN may hop by a fraction of a millimetre at the optimum); otherwise, or if the
match leaves the search limits ``max_correction_*``, the scan is dropped.

Information (why not ``JᵀJ/σ²``)
---------------------------------
With 180 beams at σ = 1 cm, ``JᵀJ/σ²`` claims sub-millimetre cross-track precision. The real
errors are the map's cell quantisation, shared by every beam that hits the same stretch of
wall, and the map's own frame error: it was drawn from the robot's uncertain past poses, and
a scan matched to it inherits that error whole. Measured (``benchmarks/bench_scanaid.py``,
corridor / lava tube, 160 scans each): mean NEES 1.6 / 3.9 for rank 2 / 3 with all steps
below, 14.9 / 14.1 without step 4, 186 / 133 for the naive ``JᵀJ/σ²``. So:

1. Point-to-line Jacobians: each matched endpoint is known along its wall normal ``n_i``
   (principal direction of the structure tensor of ``∇f`` over ±1.5 cells, defined also on
   the flat floor of a two-cell-thick wall, where ``∇f = 0``): ``J_i = [n_iᵀ, n_i × (p_i − t)]``.
2. ``σ_eff = max(rms of the matched residuals, residual_floor_cells · res, lidar_sigma_m)``.
3. Neighbouring beams are one measurement: endpoints are grouped in ``correlation_length_m``
   squares ("patches"); each patch contributes the weighted mean of its ``J Jᵀ``, so
   ``I_fit = Σ_patches A_p / σ_eff²``. An eigen-direction of ``I_fit`` is kept only if its
   information exceeds ``min_info`` and ``min_info_ratio`` of the largest, and is supported
   by at least ``min_patches`` patches (participation ratio ``(Σ c_p)² / Σ c_p²`` of the
   patch contributions): one stray wall cell must not make the along-track direction known.
4. Map frame error: ``C = Λ⁻¹ + Eᵀ Σ_map E`` in the kept basis ``E`` (eigenvalues ``Λ``),
   ``Σ_map = diag(map_sigma_m², map_sigma_m², map_sigma_rad²)``; ``info = E C⁻¹ Eᵀ``, again
   without directions below ``min_info``. Set ``map_sigma_*`` to the pose uncertainty of the
   scans that drew the local map; the defaults (1.5 cm, 0.004 rad) are calibrated on maps
   drawn from poses with independent 2 cm / 0.005 rad errors.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import MutableMapping
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from teamd.errors import ConfigError, GeometryError
from teamd.grid import OccupancyGrid

__all__ = [
    "DROP_REASONS",
    "ScanAidSettings",
    "ScanAligner",
    "ScanConstraint",
    "match_scan",
    "without_along_track",
]

FloatArray = npt.NDArray[np.float64]

# Why match_scan returned None; the keys of ScanAligner.counters besides "matched".
DROP_REASONS = (
    "non_finite",  # a non-finite prior pose or range limits
    "too_few_points",  # too few usable beams, or too few endpoints near known walls
    "no_walls",  # no occupied cell under the scan (an empty or unexplored map)
    "window_too_large",  # the scan's bounding box exceeds max_window_cells
    "no_convergence",  # Gauss–Newton did not settle within max_iterations
    "too_far",  # the match left the search limits around the prior
    "uninformative",  # no direction kept information above min_info
)
# A direction counts as seen by the walls during the iterations above this fraction of the
# largest eigenvalue of H (the final cut uses min_info on the honest information).
_STEP_RCOND = 1e-2
# A Gauss–Newton step that lowers the cost by less than this fraction ends the iterations.
_MIN_GAIN = 1e-4
_TWO_PI = 2.0 * math.pi
# Wall normals: the field's structure tensor over a 5×5 grid of samples spanning ±1.5 cells
# (enough to reach past the flat floor of a two-cell-thick wall); below this mean squared
# gradient (per unit slope) there is no wall to speak of.
_NORMAL_OFFSETS = np.linspace(-1.5, 1.5, 5)
_MIN_TENSOR = 0.05


@dataclass(frozen=True, slots=True)
class ScanAidSettings:
    """Scan-aid parameters; a bad value raises :class:`ConfigError` naming the field.

    Defaults are for a 360-beam, 3.5 m LiDAR (LDS-01) on 0.05 m cells.
    """

    max_iterations: int = 30  # Gauss–Newton iterations before giving up
    max_correction_m: float = 0.3  # search limit: the match may move this far from the prior
    max_correction_rad: float = 0.2
    max_step_m: float = 0.1  # one GN step is scaled down to at most this (and max_step_rad)
    max_step_rad: float = 0.05
    converged_m: float = 1e-4  # converged when a step is below both of these
    converged_rad: float = 1e-4
    lidar_sigma_m: float = 0.01  # range noise, the floor of σ_eff
    min_info: float = 400.0  # kept directions have information above this (1/m², 1/rad²)
    beam_step: int = 2  # use every beam_step-th beam
    huber_m: float = 0.05  # Huber scale of the point-to-wall residual
    max_wall_distance_m: float = 0.25  # endpoints farther from a known wall are not matched
    min_points: int = 30  # matched endpoints needed
    min_inlier_fraction: float = 0.3  # of the usable beams
    residual_floor_cells: float = 0.5  # σ_eff floor, in cells (the wall quantisation)
    correlation_length_m: float = 0.25  # endpoints within one such square count once
    min_patches: float = 4.0  # wall patches a kept direction must be supported by
    # A direction whose fit information is below this fraction of the largest is dropped:
    # steps a cell deep in a map drawn from noisy poses give a straight corridor a little
    # along-track "texture" that the real wall does not have.
    min_info_ratio: float = 0.01
    map_sigma_m: float = 0.015  # frame error of the map near the robot (its past poses)
    map_sigma_rad: float = 0.004
    max_window_cells: int = 600  # side of the distance-transform window, cells

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "int":
                if not isinstance(value, int) or isinstance(value, bool):
                    raise ConfigError(f"scanaid {f.name} must be an int, got {value!r}")
            elif not isinstance(value, int | float) or isinstance(value, bool):
                raise ConfigError(f"scanaid {f.name} must be a number, got {value!r}")
            elif not math.isfinite(value):
                raise ConfigError(f"scanaid {f.name} must be finite, got {value!r}")
        positive = (
            "max_correction_m",
            "max_correction_rad",
            "max_step_m",
            "max_step_rad",
            "converged_m",
            "converged_rad",
            "lidar_sigma_m",
            "min_info",
            "huber_m",
            "max_wall_distance_m",
            "correlation_length_m",
            "min_patches",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"scanaid {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("residual_floor_cells", "map_sigma_m", "map_sigma_rad"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"scanaid {name} must be >= 0, got {getattr(self, name)!r}")
        if not 1 <= self.max_iterations <= 1000:
            raise ConfigError(f"scanaid max_iterations must be 1..1000, got {self.max_iterations}")
        if not 1 <= self.beam_step <= 64:
            raise ConfigError(f"scanaid beam_step must be 1..64, got {self.beam_step}")
        if self.min_points < 3:
            raise ConfigError(f"scanaid min_points must be >= 3, got {self.min_points}")
        if not 0.0 <= self.min_info_ratio < 1.0:
            raise ConfigError(
                f"scanaid min_info_ratio must be within [0, 1), got {self.min_info_ratio}"
            )
        if not 0.0 <= self.min_inlier_fraction <= 1.0:
            raise ConfigError(
                f"scanaid min_inlier_fraction must be within [0, 1], got {self.min_inlier_fraction}"
            )
        if not 8 <= self.max_window_cells <= 8192:
            raise ConfigError(
                f"scanaid max_window_cells must be 8..8192, got {self.max_window_cells}"
            )


@dataclass(frozen=True, slots=True)
class ScanConstraint:
    """A matched pose and its information in the directions the walls determine.

    ``pose`` (3,) is (x_m, y_m, theta_rad) in the team frame; along a direction that carries
    no information it equals the prior. ``info`` (3, 3) is symmetric positive semidefinite,
    in 1/m² and 1/rad² (mixed 1/(m·rad) off the diagonal), with eigenvalues either above
    ``min_info`` or exactly 0. ``n_points`` endpoints matched walls with residual RMS ``rms_m``;
    ``n_eff`` is the number of independent wall patches the information is worth.
    """

    pose: FloatArray
    info: FloatArray
    n_points: int
    rms_m: float
    n_eff: int

    @property
    def rank(self) -> int:
        """Number of pose directions the scan constrains (0..3)."""
        lam = np.linalg.eigvalsh(self.info)
        return int(np.count_nonzero(lam > 1e-9 * max(float(lam[-1]), 1e-300)))

    def covariance(self) -> FloatArray:
        """Pseudo-inverse of ``info``: the covariance in the kept directions, 0 elsewhere."""
        return np.asarray(np.linalg.pinv(self.info, rcond=1e-9, hermitian=True), dtype=np.float64)


def _bilinear(
    f: FloatArray, u: FloatArray, v: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Value, d/du and d/dv (n,) of ``f`` (h, w) at cell-centre coordinates ``u``, ``v``."""
    h, w = f.shape
    i0 = np.clip(np.floor(u), 0, w - 2).astype(np.intp)
    j0 = np.clip(np.floor(v), 0, h - 2).astype(np.intp)
    a = np.clip(u - i0, 0.0, 1.0)
    b = np.clip(v - j0, 0.0, 1.0)
    f00, f10 = f[j0, i0], f[j0, i0 + 1]
    f01, f11 = f[j0 + 1, i0], f[j0 + 1, i0 + 1]
    lo = f00 + a * (f10 - f00)
    hi = f01 + a * (f11 - f01)
    return lo + b * (hi - lo), (1 - b) * (f10 - f00) + b * (f11 - f01), hi - lo


@dataclass(frozen=True, slots=True)
class _Field:
    """Distance (m) to the nearest wall-cell centre on the cell centres of a window (row = y),
    window element [0, 0] being global cell ``(ci0, cj0)``."""

    values_m: FloatArray  # (h, w)
    ci0: int
    cj0: int
    resolution_m: float

    def _uv(self, pts: FloatArray) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        h, w = self.values_m.shape
        u = pts[:, 0] / self.resolution_m - self.ci0 - 0.5
        v = pts[:, 1] / self.resolution_m - self.cj0 - 0.5
        return u, v, (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)

    def sample(self, pts: FloatArray) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        """Bilinear value (n,), gradient (n, 2) per metre and in-window mask at ``pts`` (n, 2)."""
        u, v, inside = self._uv(pts)
        value, du, dv = _bilinear(self.values_m, u, v)
        return value, np.column_stack((du, dv)) / self.resolution_m, inside

    def normals(self, pts: FloatArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Unit wall normals (n, 2) at ``pts`` (sign arbitrary) and where they are defined
        (n,): the principal direction of the structure tensor ``mean(∇f ∇fᵀ)`` over a
        ±1.5-cell square around each point, which, unlike ``∇f`` itself, also exists on the
        flat floor of a two-cell-thick wall."""
        u, v, inside = self._uv(pts)
        du = _NORMAL_OFFSETS[:, None, None] + u[None, None, :]
        dv = _NORMAL_OFFSETS[None, :, None] + v[None, None, :]
        du, dv = np.broadcast_arrays(du, dv)
        _, gx, gy = _bilinear(self.values_m, du.ravel(), dv.ravel())
        gx, gy = gx.reshape(-1, len(pts)), gy.reshape(-1, len(pts))
        txx, txy, tyy = (gx * gx).mean(0), (gx * gy).mean(0), (gy * gy).mean(0)
        angle = 0.5 * np.arctan2(2.0 * txy, txx - tyy)
        ok = inside & ((txx + tyy) > _MIN_TENSOR * self.resolution_m**2)
        return np.column_stack((np.cos(angle), np.sin(angle))), ok


def _wall_field(grid: OccupancyGrid, ci0: int, cj0: int, ci1: int, cj1: int) -> _Field | None:
    """The field over cells ``[ci0, ci1) × [cj0, cj1)``; None if no wall is there."""
    cfg = grid.config
    occupied = grid.window(ci0, cj0, ci1, cj1) > cfg.occupied_log_odds
    if not occupied.any():
        return None
    # Fill one-cell gaps: a wall hit by few beams is speckled, and each gap would give the
    # field a spurious along-wall gradient.
    occupied = _close3(occupied)
    cells = np.asarray(ndimage.distance_transform_edt(~occupied), dtype=np.float64)
    return _Field(cells * cfg.resolution_m, ci0, cj0, cfg.resolution_m)


def _box3(mask: npt.NDArray[np.bool_], dilate: bool) -> npt.NDArray[np.bool_]:
    """3×3 dilation (or erosion) by shifted slices, separably; outside counts as empty
    (dilation) or full (erosion), so erosion never eats walls at the window edge."""
    op = np.logical_or if dilate else np.logical_and
    out = mask.copy()
    op(out[1:], mask[:-1], out=out[1:])
    op(out[:-1], mask[1:], out=out[:-1])
    rows = out.copy()
    op(out[:, 1:], rows[:, :-1], out=out[:, 1:])
    op(out[:, :-1], rows[:, 1:], out=out[:, :-1])
    return out


def _close3(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Morphological closing with a 3×3 square: fills one-cell gaps in walls."""
    return _box3(_box3(mask, dilate=True), dilate=False) | mask


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % _TWO_PI - math.pi


def _project(pose: FloatArray, q: FloatArray) -> FloatArray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    pts = np.empty_like(q)
    pts[:, 0] = pose[0] + c * q[:, 0] - s * q[:, 1]
    pts[:, 1] = pose[1] + s * q[:, 0] + c * q[:, 1]
    return pts


def _weights(value: FloatArray, inside: npt.NDArray[np.bool_], s: ScanAidSettings) -> FloatArray:
    """Huber weights; 0 for endpoints off the window or far from any known wall."""
    mag = np.abs(value)
    w = np.where(mag <= s.huber_m, 1.0, s.huber_m / np.maximum(mag, 1e-12))
    w[~inside | (mag > s.max_wall_distance_m)] = 0.0
    return w


def _cost(value: FloatArray, w: FloatArray, s: ScanAidSettings) -> float:
    """Huber cost of the matched endpoints, plus a constant for each unmatched one (so that
    matching more of them lowers the cost)."""
    k = s.huber_m
    mag = np.abs(value)
    rho = np.where(mag <= k, 0.5 * mag**2, k * (mag - 0.5 * k))
    far = k * (s.max_wall_distance_m - 0.5 * k)
    return float(np.sum(np.where(w > 0, rho, far)))


def _jacobian(pose: FloatArray, pts: FloatArray, grad: FloatArray) -> FloatArray:
    """d f(p_i) / d (x, y, θ), (n, 3)."""
    J = np.empty((len(pts), 3))
    J[:, :2] = grad
    J[:, 2] = grad[:, 0] * -(pts[:, 1] - pose[1]) + grad[:, 1] * (pts[:, 0] - pose[0])
    return J


def _keep_above(info: FloatArray, min_info: float) -> tuple[FloatArray, FloatArray]:
    """Eigenvalues (k,) above ``min_info`` and their eigenvectors (3, k)."""
    lam, E = np.linalg.eigh(0.5 * (info + info.T))
    keep = lam > min_info
    return lam[keep], E[:, keep]


def _fit_information(
    pts: FloatArray, J: FloatArray, w: FloatArray, sigma_m: float, s: ScanAidSettings
) -> tuple[FloatArray, FloatArray, int]:
    """Eigenvalues (k,) and eigenvectors (3, k) of the fit information that survive the
    cuts (``min_info``, ``min_info_ratio``, ``min_patches``), and the number of patches.

    Each ``correlation_length_m`` square of endpoints is one measurement whose information is
    the weighted mean of its points' ``J Jᵀ / σ²``. A direction's support is the participation
    ratio ``(Σ c_p)² / Σ c_p²`` of the patch contributions ``c_p = eᵀ A_p e``: one stray
    wall cell cannot make the along-track direction of a corridor look known.
    """
    _, patch = np.unique(
        np.floor(pts / s.correlation_length_m).astype(np.int64), axis=0, return_inverse=True
    )
    patch = patch.reshape(-1)
    n_patch = int(patch.max()) + 1
    outer = w[:, None, None] * J[:, :, None] * J[:, None, :]
    A = np.zeros((n_patch, 3, 3))
    np.add.at(A, patch, outer)
    A /= np.bincount(patch, weights=w, minlength=n_patch)[:, None, None]
    lam, E = np.linalg.eigh(A.sum(axis=0) / sigma_m**2)
    c = np.einsum("ik,pij,jk->pk", E, A, E)  # (patches, 3) contribution per direction
    total = c.sum(axis=0)
    support = total**2 / np.maximum((c**2).sum(axis=0), 1e-300)
    keep = (lam > s.min_info) & (lam > s.min_info_ratio * lam[-1]) & (support >= s.min_patches)
    return lam[keep], E[:, keep], n_patch


def match_scan(
    grid: OccupancyGrid,
    pose_prior: tuple[float, float, float] | npt.ArrayLike,
    ranges_m: npt.ArrayLike,
    angles_rad: npt.ArrayLike,
    max_range_m: float,
    min_range_m: float = 0.0,
    settings: ScanAidSettings | None = None,
    counters: MutableMapping[str, int] | None = None,
) -> ScanConstraint | None:
    """Align one scan (``ranges_m`` (n,), sensor-frame ``angles_rad`` (n,)) to ``grid`` around
    ``pose_prior`` = (x_m, y_m, theta_rad) and return the constraint it supports.

    Readings as in :mod:`teamd.grid`: hits are ``min_range_m <= r < max_range_m``; NaN, inf,
    out-of-range beams are not used. Returns None when the scan cannot be matched, adding 1
    to ``counters[reason]`` (reasons in :data:`DROP_REASONS`), else adds 1 to
    ``counters["matched"]``. Raises :class:`GeometryError` for arrays of the wrong shape.
    """
    s = settings or ScanAidSettings()
    tally: MutableMapping[str, int] = counters if counters is not None else Counter()
    prior = np.asarray(pose_prior, dtype=np.float64).reshape(-1)
    ranges = np.asarray(ranges_m, dtype=np.float64)
    angles = np.asarray(angles_rad, dtype=np.float64)
    if prior.shape != (3,):
        raise GeometryError(f"pose_prior must be (x_m, y_m, theta_rad), got shape {prior.shape}")
    if ranges.ndim != 1 or ranges.shape != angles.shape:
        raise GeometryError(
            f"ranges (n,) and angles (n,) must match, got {ranges.shape} and {angles.shape}"
        )

    def drop(reason: str) -> None:
        tally[reason] = tally.get(reason, 0) + 1

    max_r, min_r = float(max_range_m), float(min_range_m)
    if not (np.isfinite(prior).all() and math.isfinite(max_r) and math.isfinite(min_r)):
        drop("non_finite")
        return None
    if not 0.0 <= min_r < max_r:
        raise GeometryError(f"need 0 <= min_range_m < max_range_m, got {min_r}, {max_r}")

    r_sub, a_sub = ranges[:: s.beam_step], angles[:: s.beam_step]
    with np.errstate(invalid="ignore"):
        hit = (r_sub >= max(min_r, 1e-6)) & (r_sub < max_r) & np.isfinite(a_sub)
    n_usable = int(np.count_nonzero(hit))
    if n_usable < s.min_points:
        drop("too_few_points")
        return None
    q = np.column_stack((r_sub[hit] * np.cos(a_sub[hit]), r_sub[hit] * np.sin(a_sub[hit])))

    res = grid.config.resolution_m
    pts0 = _project(prior, q)
    # Margin: the search limit, the matching distance and 2 cells; points that swing farther
    # under a heading correction leave the window and are unmatched.
    margin = s.max_correction_m + s.max_wall_distance_m + 2 * res
    lo = np.floor((pts0.min(axis=0) - margin) / res).astype(int)
    hi = np.ceil((pts0.max(axis=0) + margin) / res).astype(int) + 1
    if int(max(hi - lo)) > s.max_window_cells:
        drop("window_too_large")
        return None
    field = _wall_field(grid, int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
    if field is None:
        drop("no_walls")
        return None

    pose = prior.copy()
    best_pose, best_cost = prior.copy(), math.inf
    converged = False
    for _ in range(s.max_iterations):
        pts = _project(pose, q)
        value, grad, inside = field.sample(pts)
        w = _weights(value, inside, s)
        if np.count_nonzero(w) < s.min_points:
            break
        cost = _cost(value, w, s)
        if cost >= best_cost * (1.0 - _MIN_GAIN):
            # The field is piecewise linear: near the optimum GN can hop between cells by
            # a fraction of a millimetre; no more progress is convergence (at the best pose).
            pose = best_pose
            converged = True
            break
        best_pose, best_cost = pose.copy(), cost
        J = _jacobian(pose, pts, grad)
        H = (J.T * w) @ J
        g = J.T @ (w * value)
        if not np.any(g):  # every matched endpoint on the flat floor of a wall: a fit
            converged = True
            break
        lam, E = np.linalg.eigh(H)
        keep = lam > _STEP_RCOND * lam[-1]
        step = -(E[:, keep] @ ((E[:, keep].T @ g) / lam[keep]))
        scale = min(
            1.0,
            s.max_step_m / max(math.hypot(step[0], step[1]), 1e-300),
            s.max_step_rad / max(abs(step[2]), 1e-300),
        )
        pose += scale * step
        if math.hypot(step[0], step[1]) < s.converged_m and abs(step[2]) < s.converged_rad:
            converged = True
            break
    if not converged:
        # Too few matched points mid-way is a matching failure, not slow convergence.
        pts = _project(pose, q)
        value, _, inside = field.sample(pts)
        if np.count_nonzero(_weights(value, inside, s)) < s.min_points:
            drop("too_few_points")
        else:
            drop("no_convergence")
        return None
    pose[2] = _wrap(float(pose[2]))
    if (
        math.hypot(pose[0] - prior[0], pose[1] - prior[1]) > s.max_correction_m
        or abs(_wrap(float(pose[2] - prior[2]))) > s.max_correction_rad
    ):
        drop("too_far")
        return None

    pts = _project(pose, q)
    value, grad, inside = field.sample(pts)
    w = _weights(value, inside, s)
    inlier = w > 0
    n_in = int(np.count_nonzero(inlier))
    if n_in < max(s.min_points, s.min_inlier_fraction * n_usable):
        drop("too_few_points")
        return None
    rms = float(np.sqrt(np.mean(value[inlier] ** 2)))
    sigma = max(rms, s.residual_floor_cells * res, s.lidar_sigma_m)
    # Point-to-line information (module docstring, step 1).
    normal, has_normal = field.normals(pts)
    use = inlier & has_normal
    if int(np.count_nonzero(use)) < s.min_points:
        drop("too_few_points")
        return None
    J = _jacobian(pose, pts[use], normal[use])
    lam, E, n_eff = _fit_information(pts[use], J, w[use], sigma, s)
    if lam.size == 0:
        drop("uninformative")
        return None
    sigma_map = np.diag([s.map_sigma_m**2, s.map_sigma_m**2, s.map_sigma_rad**2])
    C = np.diag(1.0 / lam) + E.T @ sigma_map @ E
    info_raw = E @ np.linalg.inv(C) @ E.T
    lam, E = _keep_above(info_raw, s.min_info)
    if lam.size == 0:
        drop("uninformative")
        return None
    info = (E * lam) @ E.T
    info = 0.5 * (info + info.T)
    tally["matched"] = tally.get("matched", 0) + 1
    return ScanConstraint(pose=pose, info=info, n_points=n_in, rms_m=rms, n_eff=n_eff)


class ScanAligner:
    """:func:`match_scan` with fixed settings and a tally of outcomes (``counters``:
    ``matched`` and every reason of :data:`DROP_REASONS`)."""

    def __init__(self, settings: ScanAidSettings | None = None) -> None:
        self.settings = settings or ScanAidSettings()
        self.counters: dict[str, int] = dict.fromkeys(("matched", *DROP_REASONS), 0)

    def match(
        self,
        grid: OccupancyGrid,
        pose_prior: tuple[float, float, float] | npt.ArrayLike,
        ranges_m: npt.ArrayLike,
        angles_rad: npt.ArrayLike,
        max_range_m: float,
        min_range_m: float = 0.0,
    ) -> ScanConstraint | None:
        return match_scan(
            grid,
            pose_prior,
            ranges_m,
            angles_rad,
            max_range_m,
            min_range_m,
            self.settings,
            self.counters,
        )


def without_along_track(info: npt.ArrayLike, heading_rad: float) -> FloatArray:
    """``info`` (3, 3) of a pose with the along-track direction (the robot's heading) taken
    out: P infoP with P = I − a aᵀ, a = (cos θ, sin θ, 0). Matching to the robot's own map is
    self-referential along the track: the map there was drawn where the robot thought it was,
    so an along-track constraint holds the estimate to its own past error and fights the UWB
    fixes (measured: the corridor mission's along-track error grew from 1.4 cm to 21 cm with
    it). Across the track and in heading the walls are what they are."""
    A = np.asarray(info, dtype=np.float64)
    if A.shape != (3, 3):
        raise GeometryError(f"info must be (3, 3), got {A.shape}")
    a = np.array([math.cos(heading_rad), math.sin(heading_rad), 0.0])
    P = np.eye(3) - np.outer(a, a)
    out: FloatArray = P @ A @ P
    return 0.5 * (out + out.T)
