"""Evaluation metrics: localization error, the Cramér–Rao bound along a run, map error over
time, and placing another mapper's image in the team frame.

Pure numerics: numpy and teamd's own grid and localization maths; no I/O beyond arrays, no
simulator, no MRPT. Frames: poses are ``(x_m, y_m, theta_rad)`` in the team frame unless a name
says ``local`` (the frame of a robot's start pose, which is where a SLAM front end or wheel
odometry starts at (0, 0, 0)).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

from teamd.errors import GeometryError
from teamd.grid import (
    UNKNOWN,
    GridConfig,
    MapError,
    OccupancyGrid,
    TruthGrid,
    classify_log_odds,
    merge,
    probability_to_log_odds,
)
from teamd.localize import crlb

__all__ = [
    "ErrorStats",
    "MapSample",
    "ScanReplay",
    "anchor_range_sigma",
    "binned",
    "class_error",
    "classes_on_truth",
    "compose_se2",
    "crlb_rmse_m",
    "crlb_series",
    "error_stats",
    "grid_from_probability_image",
    "interp_poses",
    "moving_at",
    "observed_region",
    "position_errors",
    "restrict_truth",
    "rmse",
    "throttle_indices",
    "visible_truth",
    "windowed_second_moment",
    "wrap_angle",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]


def wrap_angle(a: npt.ArrayLike) -> FloatArray:
    """Angles wrapped to (-π, π]."""
    x = np.asarray(a, dtype=np.float64)
    return np.asarray(np.arctan2(np.sin(x), np.cos(x)))


def _poses(poses: npt.ArrayLike, name: str) -> FloatArray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 1:
        p = p.reshape(1, -1)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"{name} must be (n, 3) poses (x_m, y_m, theta_rad), got {p.shape}")
    return p


def compose_se2(base: Sequence[float] | npt.ArrayLike, local: npt.ArrayLike) -> FloatArray:
    """``base ⊕ local``: poses (n, 3) given in the frame of ``base`` (3,), in base's frame.

    With ``base`` a robot's true start pose this takes a path from the start-pose frame (SLAM's
    ``log_estimated_path.txt``, wheel odometry) into the team frame.
    """
    b = np.asarray(base, dtype=np.float64).reshape(-1)
    if b.shape != (3,) or not np.isfinite(b).all():
        raise GeometryError(f"base pose must be 3 finite numbers, got {b}")
    p = _poses(local, "local poses")
    c, s = math.cos(b[2]), math.sin(b[2])
    out = np.empty_like(p)
    out[:, 0] = b[0] + c * p[:, 0] - s * p[:, 1]
    out[:, 1] = b[1] + s * p[:, 0] + c * p[:, 1]
    out[:, 2] = wrap_angle(b[2] + p[:, 2])
    return out


def interp_poses(t_query_s: npt.ArrayLike, t_s: npt.ArrayLike, poses: npt.ArrayLike) -> FloatArray:
    """Poses (m, 3) at ``t_query_s`` (m,), linear in x, y and the unwrapped heading between the
    samples ``poses`` (n, 3) at increasing ``t_s`` (n,); held constant beyond either end."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    p = _poses(poses, "poses")
    q = np.asarray(t_query_s, dtype=np.float64).reshape(-1)
    if t.shape[0] != p.shape[0] or t.shape[0] == 0:
        raise GeometryError(f"need one time per pose and at least one: {t.shape} vs {p.shape}")
    if np.any(np.diff(t) < 0):
        raise GeometryError("pose times must be non-decreasing")
    out = np.empty((q.shape[0], 3))
    out[:, 0] = np.interp(q, t, p[:, 0])
    out[:, 1] = np.interp(q, t, p[:, 1])
    out[:, 2] = wrap_angle(np.interp(q, t, np.unwrap(p[:, 2])))
    return out


def position_errors(true_xy: npt.ArrayLike, est_xy: npt.ArrayLike) -> FloatArray:
    """Euclidean position error (n,) m between ``true_xy`` and ``est_xy``, both (n, 2) m."""
    a = np.asarray(true_xy, dtype=np.float64)
    b = np.asarray(est_xy, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] < 2:
        raise GeometryError(
            f"true and estimated positions must both be (n, 2): {a.shape}, {b.shape}"
        )
    return np.asarray(np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]))


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Summary of a set of position errors (m); ``dropped`` counts non-finite inputs."""

    n: int
    max_m: float
    mean_m: float
    p95_m: float
    rmse_m: float
    dropped: int = 0

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def error_stats(errors_m: npt.ArrayLike) -> ErrorStats:
    """Max, mean, 95th percentile (linear interpolation) and RMSE of ``errors_m``.

    Non-finite entries are dropped and counted. Raises GeometryError if nothing is left: an
    empty run has no error, and pretending it is 0 would flatter it.
    """
    e = np.asarray(errors_m, dtype=np.float64).reshape(-1)
    ok = np.isfinite(e)
    e = e[ok]
    if e.size == 0:
        raise GeometryError("no finite errors to summarise")
    return ErrorStats(
        n=int(e.size),
        max_m=float(e.max()),
        mean_m=float(e.mean()),
        p95_m=float(np.percentile(e, 95)),
        rmse_m=rmse(e),
        dropped=int((~ok).sum()),
    )


def rmse(errors_m: npt.ArrayLike) -> float:
    """Root mean square of ``errors_m`` (finite entries; GeometryError if there are none)."""
    e = np.asarray(errors_m, dtype=np.float64).reshape(-1)
    e = e[np.isfinite(e)]
    if e.size == 0:
        raise GeometryError("no finite errors for an RMSE")
    return float(np.sqrt(np.mean(e * e)))


def binned(
    t_s: npt.ArrayLike, values: npt.ArrayLike, bin_s: float, how: str = "mean"
) -> tuple[FloatArray, FloatArray]:
    """Values reduced per time bin of ``bin_s``: ``(bin start times (b,), reduced (b,))``.

    ``how`` is ``mean``, ``max`` or ``rms``. Empty bins and non-finite values are left out, so
    the curves never carry NaN.
    """
    if not (math.isfinite(bin_s) and bin_s > 0):
        raise GeometryError(f"bin_s must be > 0, got {bin_s}")
    if how not in ("mean", "max", "rms"):
        raise GeometryError(f"unknown reduction {how!r}; expected mean, max or rms")
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if t.shape != v.shape:
        raise GeometryError(f"times and values differ in length: {t.shape} vs {v.shape}")
    ok = np.isfinite(t) & np.isfinite(v)
    t, v = t[ok], v[ok]
    if t.size == 0:
        return np.zeros(0), np.zeros(0)
    idx = np.floor(t / bin_s).astype(np.int64)
    keys = np.unique(idx)
    out = np.array([_reduce(v[idx == k], how) for k in keys])
    return keys.astype(np.float64) * bin_s, out


def _reduce(v: FloatArray, how: str) -> float:
    if how == "max":
        return float(v.max())
    if how == "rms":
        return float(np.sqrt(np.mean(v * v)))
    return float(v.mean())


# --- Cramér–Rao bound ------------------------------------------------------------------------


def crlb_rmse_m(
    anchors_xy: npt.ArrayLike, position_xy: npt.ArrayLike, sigma_m: float | npt.ArrayLike
) -> float:
    """Lower bound on the position RMSE, √tr((HᵀR⁻¹H)⁻¹) m (baselines.md §6.2), for ranges of
    standard deviation ``sigma_m`` (scalar or (k,)) from ``anchors_xy`` (k, 2) to
    ``position_xy`` (2,).

    ``inf`` when the geometry gives no 2-D fix (fewer than 2 anchors, collinear, or the
    position on an anchor): the bound is then unbounded, not unknown.
    """
    A = np.asarray(anchors_xy, dtype=np.float64).reshape(-1, 2)
    if A.shape[0] < 2:
        return math.inf
    try:
        return math.sqrt(float(np.trace(crlb(A, position_xy, sigma_m))))
    except GeometryError:
        return math.inf


def crlb_series(
    position_xy: npt.ArrayLike,
    others_xy: npt.ArrayLike,
    visible: npt.ArrayLike,
    sigma_m: float | npt.ArrayLike,
    min_anchors: int = 3,
) -> tuple[FloatArray, BoolArray]:
    """The bound along a run: ``(bound_m (n,), valid (n,))``.

    ``position_xy`` (n, 2) is the robot's true position at n instants, ``others_xy`` (n, k, 2)
    the other robots' true positions (the anchors), ``visible`` (n, k) which of them it could
    range to (line of sight), ``sigma_m`` the range standard deviation, one value or one per
    instant and anchor (n, k). ``valid`` marks instants with at least ``min_anchors`` visible
    anchors and a finite bound; elsewhere the bound is ``inf``.
    """
    P = np.asarray(position_xy, dtype=np.float64)
    anchors = np.asarray(others_xy, dtype=np.float64)
    V = np.asarray(visible, dtype=np.bool_)
    if P.ndim != 2 or P.shape[1] != 2 or anchors.shape[:1] != P.shape[:1] or anchors.ndim != 3:
        raise GeometryError(
            f"positions (n, 2) and anchors (n, k, 2) disagree: {P.shape}, {anchors.shape}"
        )
    if V.shape != anchors.shape[:2]:
        raise GeometryError(f"visible must be (n, k) = {anchors.shape[:2]}, got {V.shape}")
    S = np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), V.shape)
    if not (np.isfinite(S).all() and (S > 0).all()):
        raise GeometryError("sigma_m must be finite and > 0")
    # Closed form of crlb_rmse_m for all instants at once: F = Σ w u uᵀ (2 × 2, w = 1/σ² for
    # visible anchors), tr(F⁻¹) = tr(F) / det(F); singular as in teamd.localize.crlb.
    d = P[:, None, :] - anchors
    dist = np.hypot(d[..., 0], d[..., 1])
    use = V & (dist > 0)
    u = d / np.where(use, dist, 1.0)[..., None]
    w = np.where(use, 1.0 / (S * S), 0.0)
    a = np.sum(w * u[..., 0] ** 2, axis=1)
    b = np.sum(w * u[..., 0] * u[..., 1], axis=1)
    c = np.sum(w * u[..., 1] ** 2, axis=1)
    tr, det = a + c, a * c - b * b
    half_gap = np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
    mu_lo, mu_hi = 0.5 * tr - half_gap, 0.5 * tr + half_gap
    ok = (V.sum(axis=1) >= min_anchors) & (use.sum(axis=1) >= 2) & (mu_lo > 1e-12 * mu_hi)
    bound = np.full(P.shape[0], math.inf)
    bound[ok] = np.sqrt(tr[ok] / det[ok])
    return bound, np.isfinite(bound)


def windowed_second_moment(
    t_s: npt.ArrayLike, errors_xy: npt.ArrayLike, bin_s: float
) -> FloatArray:
    """Per sample (n, 2, 2): E[e eᵀ] of the position errors ``errors_xy`` (n, 2) over the
    samples in the same ``bin_s`` time bin (bins start at 0). The second moment, not the
    covariance about the bin mean: a bias is part of what an anchor gets wrong."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    e = np.asarray(errors_xy, dtype=np.float64)
    if e.shape != (t.shape[0], 2):
        raise GeometryError(f"errors must be (n, 2) for {t.shape[0]} times, got {e.shape}")
    if not (math.isfinite(bin_s) and bin_s > 0):
        raise GeometryError(f"bin_s must be > 0, got {bin_s}")
    out = np.zeros((t.shape[0], 2, 2))
    if t.size == 0:
        return out
    idx = np.floor(t / bin_s).astype(np.int64)
    _, inv = np.unique(idx, return_inverse=True)
    inv = inv.reshape(-1)
    outer = e[:, :, None] * e[:, None, :]
    n = np.bincount(inv).astype(np.float64)
    for i in range(2):
        for j in range(2):
            out[:, i, j] = (np.bincount(inv, weights=outer[:, i, j]) / n)[inv]
    return out


def anchor_range_sigma(
    position_xy: npt.ArrayLike,
    anchors_xy: npt.ArrayLike,
    anchor_moment: npt.ArrayLike,
    sigma_m: float,
) -> FloatArray:
    """Range σ (n, k) m with each anchor's position error folded in: √(σ² + uᵀ Σ u).

    ``position_xy`` (n, 2) the target, ``anchors_xy`` (n, k, 2) the anchors' true positions,
    ``anchor_moment`` (n, k, 2, 2) each anchor's error second moment, u the unit vector from
    anchor to target. An anchor displaced by δ moves the range by −uᵀδ to first order, so
    independent anchor errors add uᵀΣu to the range variance: the bound of a fix that does
    not know where its anchors really are (a hybrid Cramér–Rao bound, anchors random)."""
    P = np.asarray(position_xy, dtype=np.float64)
    A = np.asarray(anchors_xy, dtype=np.float64)
    S = np.asarray(anchor_moment, dtype=np.float64)
    if A.ndim != 3 or A.shape[0] != P.shape[0] or S.shape != (*A.shape[:2], 2, 2):
        raise GeometryError(
            f"positions (n, 2), anchors (n, k, 2), moments (n, k, 2, 2) disagree: "
            f"{P.shape}, {A.shape}, {S.shape}"
        )
    if not (math.isfinite(sigma_m) and sigma_m > 0):
        raise GeometryError(f"sigma_m must be > 0, got {sigma_m}")
    d = P[:, None, :] - A
    dist = np.hypot(d[..., 0], d[..., 1])
    u = d / np.where(dist > 0, dist, 1.0)[..., None]
    proj = np.einsum("nki,nkij,nkj->nk", u, S, u)
    return np.asarray(np.sqrt(sigma_m**2 + np.maximum(proj, 0.0)))


# --- maps ------------------------------------------------------------------------------------


def grid_from_probability_image(
    gray: npt.ArrayLike,
    limits_m: tuple[float, float, float, float],
    start_pose: npt.ArrayLike,
    config: GridConfig | None = None,
    *,
    free_is_white: bool = True,
) -> OccupancyGrid:
    """Another mapper's occupancy image, placed in the team frame by the robot's start pose.

    ``gray`` (H, W) uint8 has row 0 at the top (max y), as MRPT's and ROS's PNGs do, and spans
    ``limits_m = (x_min, x_max, y_min, y_max)`` in the start-pose frame. A pixel of value v is
    the occupancy probability ``p = 1 - v/255`` (``free_is_white``; MRPT's rendering), turned
    into log-odds on the grid's lattice and clamped; p = 0.5 (never observed) becomes exactly 0.
    Each team-frame cell takes the pixel under its centre mapped back through ``start_pose``
    (nearest neighbour), so a rotated start pose resamples without smearing.
    """
    img = np.asarray(gray)
    if img.ndim == 3:
        img = img[..., 0]
    if img.ndim != 2 or img.size == 0:
        raise GeometryError(f"map image must be (H, W), got {img.shape}")
    x0, x1, y0, y1 = (float(v) for v in limits_m)
    if not (all(math.isfinite(v) for v in limits_m) and x1 > x0 and y1 > y0):
        raise GeometryError(
            f"map limits must be finite with x_max > x_min, y_max > y_min: {limits_m}"
        )
    cfg = config or GridConfig()
    h, w = img.shape
    px_x, px_y = (x1 - x0) / w, (y1 - y0) / h
    p = img.astype(np.float64) / 255.0
    p = 1.0 - p if free_is_white else p
    step = cfg.log_odds_step
    lo = np.clip(np.rint(probability_to_log_odds(p) / step) * step, cfg.l_min, cfg.l_max)
    lo = lo.astype(np.float32)

    b = np.asarray(start_pose, dtype=np.float64).reshape(-1)
    corners = compose_se2(b, np.array([[x0, y0, 0], [x1, y0, 0], [x0, y1, 0], [x1, y1, 0]]))
    res = cfg.resolution_m
    ci0 = math.floor(float(corners[:, 0].min()) / res)
    ci1 = math.ceil(float(corners[:, 0].max()) / res)
    cj0 = math.floor(float(corners[:, 1].min()) / res)
    cj1 = math.ceil(float(corners[:, 1].max()) / res)
    cx = (np.arange(ci0, ci1) + 0.5) * res
    cy = (np.arange(cj0, cj1) + 0.5) * res
    gx, gy = np.meshgrid(cx, cy)
    # Team-frame cell centre back into the start-pose frame: R(-θ)·(q - t).
    c, s = math.cos(b[2]), math.sin(b[2])
    dx, dy = gx - b[0], gy - b[1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    col = np.floor((lx - x0) / px_x).astype(np.int64)
    row = np.floor((y1 - ly) / px_y).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    dense = np.zeros(gx.shape, dtype=np.float32)
    dense[inside] = lo[row[inside], col[inside]]
    return OccupancyGrid.from_dense(dense, (ci0 * res, cj0 * res), cfg)


def visible_truth(
    occupied: npt.ArrayLike,
    resolution_m: float,
    origin_xy: tuple[float, float],
    seeds_xy: npt.ArrayLike,
    *,
    wall_cells: int = 1,
) -> TruthGrid:
    """The truth image a mapper can be held to, from a world's occupancy (H, W) (row 0 =
    lowest y; ``origin_xy`` its lower-left corner).

    Free: the free cells 4-connected to one of ``seeds_xy`` (k, 2) m (the robots' starts).
    Occupied: wall cells within ``wall_cells`` cells (8-neighbourhood) of that free space, the
    wall faces a LiDAR can return from. Everything else, solid rock, unreachable pockets, the
    world's margin, is truth-unknown: a simulated world stores walls as solid areas, and
    counting their interiors as "occupied" would add the same huge error to every method.
    """
    from scipy import ndimage  # map evaluation only

    occ = np.asarray(occupied, dtype=np.bool_)
    if occ.ndim != 2 or occ.size == 0:
        raise GeometryError(f"occupied must be a non-empty (H, W) array, got {occ.shape}")
    if wall_cells < 1:
        raise GeometryError(f"wall_cells must be >= 1, got {wall_cells}")
    seeds = np.asarray(seeds_xy, dtype=np.float64).reshape(-1, 2)
    if seeds.shape[0] == 0 or not np.isfinite(seeds).all():
        raise GeometryError("visible_truth needs at least one finite seed position")
    h, w = occ.shape
    col = np.floor((seeds[:, 0] - origin_xy[0]) / resolution_m).astype(np.int64)
    row = np.floor((seeds[:, 1] - origin_xy[1]) / resolution_m).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    if not inside.all():
        raise GeometryError(f"seed positions outside the world: {seeds[~inside].tolist()}")
    labels, _ = ndimage.label(~occ)
    keep = np.unique(labels[row, col])
    keep = keep[keep > 0]
    if keep.size == 0:
        raise GeometryError("every seed position lies in a wall")
    free = np.isin(labels, keep)
    band = ndimage.binary_dilation(free, structure=np.ones((3, 3), bool), iterations=wall_cells)
    return TruthGrid(band & occ, resolution_m, origin_xy, free=free)


def restrict_truth(truth: TruthGrid, region: npt.ArrayLike) -> TruthGrid:
    """``truth`` with every cell outside ``region`` (H, W) bool made truth-unknown."""
    m = np.asarray(region, dtype=np.bool_)
    if m.shape != truth.occupied.shape:
        raise GeometryError(f"region {m.shape} differs from the truth {truth.occupied.shape}")
    free = ~truth.occupied if truth.free is None else truth.free
    return TruthGrid(truth.occupied & m, truth.resolution_m, truth.origin_xy, free=free & m)


def classes_on_truth(truth: TruthGrid, grid: OccupancyGrid) -> npt.NDArray[np.int8]:
    """``grid``'s class (-1 unknown, 0 free, 100 occupied) at every truth cell centre (H, W),
    the cells :func:`teamd.grid.compare_maps` scores."""
    res = grid.config.resolution_m
    cx, cy = truth.cell_centres()
    ec = np.floor(cx / res).astype(np.int64)
    er = np.floor(cy / res).astype(np.int64)
    window = grid.window(int(ec.min()), int(er.min()), int(ec.max()) + 1, int(er.max()) + 1)
    return classify_log_odds(window[np.ix_(er - er.min(), ec - ec.min())], grid.config)


def observed_region(truth: TruthGrid, grid: OccupancyGrid, *, margin_cells: int = 1) -> BoolArray:
    """Truth cells (H, W) that ``grid`` classifies free or occupied, grown by ``margin_cells``.

    With ``grid`` built from a run's scans at the **true** poses this is the part of the
    environment the team's LiDARs covered: the truth image of what the robots could have
    mapped, the same for every method run on those scans.
    """
    from scipy import ndimage

    known = classes_on_truth(truth, grid) != UNKNOWN
    if margin_cells > 0:
        known = ndimage.binary_dilation(
            known, structure=np.ones((3, 3), bool), iterations=margin_cells
        )
    return np.asarray(known, dtype=np.bool_)


def throttle_indices(t_s: npt.ArrayLike, rate_hz: float) -> IntArray:
    """Indices of the scans (times ``t_s`` (s,), increasing) that a LiDAR at ``rate_hz`` would
    have delivered: the first scan at or after each multiple ``k / rate_hz``, k ≥ 1.

    The simulator's LiDAR completes its first revolution one period in, so throttling its
    5 Hz scans to 0.1 Hz keeps the scans at 10 s, 20 s, ... (the times a 0.1 Hz LiDAR scans).
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise GeometryError(f"rate_hz must be > 0, got {rate_hz}")
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if t.size == 0:
        return np.zeros(0, dtype=np.intp)
    if not np.isfinite(t).all() or np.any(np.diff(t) < 0):
        raise GeometryError("scan times must be finite and non-decreasing")
    # 1e-6 of a period absorbs the float error of times built as t0 + k·dt.
    slot = np.floor(t * rate_hz + 1e-6).astype(np.int64)
    first = np.r_[True, slot[1:] != slot[:-1]]
    return np.flatnonzero(first & (slot >= 1)).astype(np.intp)


def moving_at(
    t_query_s: npt.ArrayLike,
    odom_t_s: npt.ArrayLike,
    odom_twist: npt.ArrayLike,
    *,
    eps: float = 1e-3,
) -> BoolArray:
    """Whether the robot was driving at ``t_query_s`` (m,): the odometry record (k,) at or
    just before each time has a speed ``|v| > eps`` m/s or turn rate ``|w| > eps`` rad/s
    (``odom_twist`` (k, 2))."""
    t = np.asarray(odom_t_s, dtype=np.float64).reshape(-1)
    tw = np.asarray(odom_twist, dtype=np.float64)
    q = np.asarray(t_query_s, dtype=np.float64).reshape(-1)
    if tw.shape != (t.shape[0], 2) or t.shape[0] == 0:
        raise GeometryError(f"odometry twist must be (k, 2) with k ≥ 1, got {tw.shape}")
    i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, t.shape[0] - 1)
    return np.asarray((np.abs(tw[i, 0]) > eps) | (np.abs(tw[i, 1]) > eps))


@dataclass(frozen=True, slots=True)
class MapSample:
    """One point of a map-error curve."""

    t_s: float
    absolute_pixel_error: int
    normalised: float
    explored_area_m2: float
    coverage: float
    known_error: float


class ScanReplay:
    """Rebuild a team's merged map over time from (time, robot, pose, scan) and compare it with
    the truth at checkpoints: the map-error-over-time curve, by one rule for every method.

    Each robot gets its own :class:`OccupancyGrid`; the merged map is the sum of their log-odds
    (:func:`teamd.grid.merge`, the sink's rule). A robot's scan is integrated only once the
    robot has moved ``min_move_m`` or turned ``min_turn_rad`` since its last integrated scan
    (the agent's static-scan rule, here also thinning moving scans so that replays stay cheap;
    the same for every method, so curves stay comparable).

    :meth:`agent_rule` is the rule of ``Agent._lidar`` instead: every scan taken while driving,
    a standing robot's only after 5 cm / 0.05 rad; with it a replay at the agent's poses
    rebuilds what the agents integrated.
    """

    def __init__(
        self,
        truth: TruthGrid,
        angles_rad: npt.ArrayLike,
        max_range_m: float,
        min_range_m: float = 0.0,
        *,
        config: GridConfig | None = None,
        min_move_m: float = 0.1,
        min_turn_rad: float = 0.1,
        always_when_moving: bool = False,
    ) -> None:
        self.truth = truth
        self.angles_rad = np.asarray(angles_rad, dtype=np.float64)
        self.max_range_m = max_range_m
        self.min_range_m = min_range_m
        self.config = config or GridConfig(resolution_m=truth.resolution_m)
        self.min_move_m = min_move_m
        self.min_turn_rad = min_turn_rad
        self.always_when_moving = always_when_moving
        self.grids: dict[int, OccupancyGrid] = {}
        self._last: dict[int, tuple[float, float, float]] = {}
        self.integrated = 0
        self.skipped = 0
        self.rejected = 0
        self.integrate_s: list[float] = []
        self._truth_classes: npt.NDArray[np.int8] | None = None

    @classmethod
    def agent_rule(
        cls,
        truth: TruthGrid,
        angles_rad: npt.ArrayLike,
        max_range_m: float,
        min_range_m: float = 0.0,
        *,
        config: GridConfig | None = None,
    ) -> ScanReplay:
        """A replay with the agent's own integration rule (``Agent._redundant``)."""
        return cls(
            truth,
            angles_rad,
            max_range_m,
            min_range_m,
            config=config,
            min_move_m=0.05,
            min_turn_rad=0.05,
            always_when_moving=True,
        )

    def add(
        self, robot: int, pose: Sequence[float], ranges_m: npt.ArrayLike, moving: bool = False
    ) -> bool:
        """Integrate one scan if the robot moved enough (or, under the agent's rule, is
        driving); True if it was integrated. A non-finite pose is rejected and counted."""
        x, y, th = (float(v) for v in pose)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
            self.rejected += 1
            return False
        last = self._last.get(robot)
        if last is not None and not (moving and self.always_when_moving):
            turn = abs(math.atan2(math.sin(th - last[2]), math.cos(th - last[2])))
            if math.hypot(x - last[0], y - last[1]) < self.min_move_m and turn < self.min_turn_rad:
                self.skipped += 1
                return False
        grid = self.grids.get(robot)
        if grid is None:
            grid = self.grids[robot] = OccupancyGrid(self.config)
        t0 = time.perf_counter()
        grid.integrate_scan(
            (x, y, th), ranges_m, self.angles_rad, self.max_range_m, self.min_range_m
        )
        self.integrate_s.append(time.perf_counter() - t0)
        self._last[robot] = (x, y, th)
        self.integrated += 1
        return True

    def merged(self) -> OccupancyGrid:
        return merge(self.grids.values(), config=self.config)

    def sample(self, t_s: float) -> MapSample:
        grid = self.merged()
        if self._truth_classes is None:
            self._truth_classes = self.truth.classes()
        err = class_error(self._truth_classes, classes_on_truth(self.truth, grid))
        return MapSample(
            t_s=t_s,
            absolute_pixel_error=int(err["absolute_pixel_error"]),
            normalised=float(err["normalised"]),
            explored_area_m2=grid.explored_area_m2(),
            coverage=float(err["coverage"]),
            known_error=float(err["known_error"]),
        )

    def run(
        self,
        t_s: npt.ArrayLike,
        robots: npt.ArrayLike,
        poses: npt.ArrayLike,
        ranges_m: npt.ArrayLike,
        checkpoints_s: npt.ArrayLike,
        moving: npt.ArrayLike | None = None,
    ) -> list[MapSample]:
        """Replay scans (s,) at ``t_s`` by ``robots`` at ``poses`` (s, 3) with ``ranges_m``
        (s, n) in time order, ``moving`` (s,) saying which were taken while driving (default
        none); returns one :class:`MapSample` per checkpoint."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        who = np.asarray(robots).reshape(-1)
        P = _poses(poses, "scan poses")
        R = np.asarray(ranges_m)
        mv = np.zeros(t.shape[0], np.bool_) if moving is None else np.asarray(moving, np.bool_)
        if not (t.shape[0] == who.shape[0] == P.shape[0] == R.shape[0] == mv.shape[0]):
            raise GeometryError("replay: times, robots, poses, scans and flags differ in length")
        order = np.argsort(t, kind="stable")
        cps = np.sort(np.asarray(checkpoints_s, dtype=np.float64).reshape(-1))
        out: list[MapSample] = []
        k = 0
        for cp in cps:
            while k < order.shape[0] and t[order[k]] <= cp:
                j = int(order[k])
                self.add(int(who[j]), P[j], R[j], bool(mv[j]))
                k += 1
            out.append(self.sample(float(cp)))
        return out


def class_error(truth_classes: npt.ArrayLike, map_classes: npt.ArrayLike) -> dict[str, float | int]:
    """The class figures of :func:`teamd.grid.compare_maps` from the two class images (H, W)
    (-1 unknown, 0 free, 100 occupied): ``absolute_pixel_error``, ``normalised``,
    ``coverage`` and ``known_error``, without its occupied-cell matching (two distance
    transforms of the whole truth, which the map-error curves do not report)."""
    tc = np.asarray(truth_classes).ravel()
    mc = np.asarray(map_classes).ravel()
    if tc.shape != mc.shape or tc.size == 0:
        raise GeometryError(f"class images differ or are empty: {tc.shape}, {mc.shape}")
    wrong = int(np.count_nonzero(tc != mc))
    map_known = mc != UNKNOWN
    truth_known = tc != UNKNOWN
    n_map_known = int(np.count_nonzero(map_known))
    n_truth_known = int(np.count_nonzero(truth_known))
    known_wrong = int(np.count_nonzero(map_known & (tc != mc)))
    covered = int(np.count_nonzero(map_known & truth_known))
    return {
        "absolute_pixel_error": wrong,
        "normalised": wrong / tc.size,
        "coverage": covered / n_truth_known if n_truth_known else 0.0,
        "known_error": known_wrong / n_map_known if n_map_known else 0.0,
    }


def map_sample(t_s: float, grid: OccupancyGrid, err: MapError) -> MapSample:
    return MapSample(
        t_s=t_s,
        absolute_pixel_error=err.absolute_pixel_error,
        normalised=err.normalised,
        explored_area_m2=grid.explored_area_m2(),
        coverage=err.coverage,
        known_error=err.known_error,
    )
