"""Range-only localization: trilateration, anchor selection, CRLB, initialization, Localizer.

Pure numerics (numpy, scipy, stdlib): nothing here touches asyncio, Zenoh or a device.

Frames and units: the team frame of paper §III-A (robot 0 at the origin, robot 1 on +y, robot 2
at x > 0); metres, radians, seconds. ``anchors`` (k, d) with d = 2 or 3, ``ranges_m`` (k,),
``sigmas_m`` (k,) one-sigma range noise, ``pose = (x_m, y_m, theta_rad)``.

Measurement model (baselines spec §6.2): r_i = ‖p − a_i‖ + n_i, n_i ~ N(0, σ_i²). The Fisher
information is F = HᵀR⁻¹H = Σ_i u_i u_iᵀ / σ_i² with u_i = (p − a_i)/‖p − a_i‖, and every
``Fix.covariance`` is F⁻¹ at the solution, inflated (and flagged) where F is near singular.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, cast, get_args

import numpy as np
import numpy.typing as npt

from teamd import fastcore
from teamd.errors import ConfigError, GeometryError

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

Method = Literal["centroid", "linear", "wls", "robust"]
METHODS: tuple[str, ...] = get_args(Method)
Estimator = Literal["paper", "fix", "ekf"]
ESTIMATORS: tuple[str, ...] = get_args(Estimator)
PoseSource = Literal["fix", "odometry", "init"]

DEFAULT_SIGMA_M = 0.1
"""Range noise when none is given: the paper's UWB model (zero mean, 10 cm)."""

MAX_ABS_M = 1.0e6
"""Coordinates and ranges beyond this are rejected: their squares lose all precision."""

COINCIDENT_M = 1.0e-6
"""Anchors closer than this are one anchor position."""

TWIN_RATIO = 0.3
"""Anchor spread ratio (minor/major axis std) below which the mirror twin is searched for."""

FLAT_SEED_RATIO = 1e-3
"""Below this spread ratio the linear solution's across-line coordinate is unusable."""

AMBIGUITY_CHI2 = 9.0
"""Twins whose weighted residual sums differ by less than this (3σ) are indistinguishable."""

_MAX_ITER = 20
_BATCH_CHUNK = 8192
_Z99 = 2.3263478740408408  # standard normal 99 % quantile


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, slots=True)
class Fix:
    """One position estimate.

    ``position`` (d,) m; ``covariance`` (d, d) m², F⁻¹ at the solution (spec §6.2), inflated
    along directions the geometry cannot see; ``residual_rms_m`` RMS of r_i − ‖p − a_i‖ over the
    anchors used; ``anchors_used`` indices into the caller's rows; ``degenerate`` when F was
    near singular or the mirror twin could not be resolved; ``ambiguous`` when a mirror twin fits
    as well and no prior chose between them (``twin`` holds it, and the covariance spans both).
    """

    position: FloatArray
    covariance: FloatArray
    residual_rms_m: float
    anchors_used: tuple[int, ...]
    method: str
    degenerate: bool = False
    ambiguous: bool = False
    chi2: float = 0.0
    twin: FloatArray | None = None

    @property
    def xy(self) -> FloatArray:
        return self.position[:2]

    @property
    def dim(self) -> int:
        return int(self.position.shape[0])


@dataclass(frozen=True, eq=False, slots=True)
class BatchFix:
    """``trilaterate_batch`` result: positions (n, d), covariances (n, d, d),
    residual_rms_m (n,), degenerate (n,) bool, n_used (n,) anchors used per row."""

    positions: FloatArray
    covariances: FloatArray
    residual_rms_m: FloatArray
    degenerate: BoolArray
    n_used: IntArray
    method: str


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _as_sigmas(sigmas: npt.ArrayLike | None, k: int) -> list[float]:
    if sigmas is None:
        return [DEFAULT_SIGMA_M] * k
    s = np.asarray(sigmas, dtype=np.float64)
    if s.ndim == 0:
        out = [float(s)] * k
    elif s.shape == (k,):
        out = s.tolist()
    else:
        raise GeometryError(f"sigmas must be a scalar or shape ({k},), got shape {s.shape}")
    for i, si in enumerate(out):
        if not (math.isfinite(si) and si > 0.0):
            raise GeometryError(f"sigma {i} is {si}: sigmas must be finite and > 0")
    return out


@dataclass(slots=True)
class _Problem:
    """Validated scalar input; plain-float columns so the 2-D hot path avoids numpy per call."""

    d: int
    A: FloatArray
    xs: list[float]
    ys: list[float]
    r: list[float]
    s: list[float]
    w: list[float]

    @property
    def k(self) -> int:
        return len(self.r)

    @property
    def rows(self) -> list[list[float]]:
        return cast(list[list[float]], self.A.tolist())

    def cols(
        self, idx: Sequence[int]
    ) -> tuple[list[float], list[float], list[float], list[float], list[float]]:
        if len(idx) == len(self.r):
            return self.xs, self.ys, self.r, self.s, self.w
        return (
            [self.xs[i] for i in idx],
            [self.ys[i] for i in idx],
            [self.r[i] for i in idx],
            [self.s[i] for i in idx],
            [self.w[i] for i in idx],
        )

    def arrays(self, idx: Sequence[int]) -> tuple[FloatArray, FloatArray, FloatArray]:
        ii = list(idx)
        return (
            self.A[ii],
            np.asarray([self.r[i] for i in ii], dtype=np.float64),
            np.asarray([self.w[i] for i in ii], dtype=np.float64),
        )


def _problem(
    anchors: npt.ArrayLike, ranges: npt.ArrayLike, sigmas: npt.ArrayLike | None
) -> _Problem:
    A = np.asarray(anchors, dtype=np.float64)
    R = np.asarray(ranges, dtype=np.float64)
    if A.ndim != 2 or A.shape[1] not in (2, 3):
        raise GeometryError(f"anchors must be (k, 2) or (k, 3) metres, got shape {A.shape}")
    k, d = A.shape
    if R.shape != (k,):
        raise GeometryError(f"ranges must be shape ({k},) to match anchors, got {R.shape}")
    if k < d + 1:
        raise GeometryError(f"{d}-D trilateration needs >= {d + 1} anchors, got {k}")
    r: list[float] = R.tolist()
    # sum() propagates NaN/inf, so one C-level pass screens the common all-good case
    if not (math.isfinite(sum(r)) and min(r) >= 0.0 and max(r) <= MAX_ABS_M):
        for i, ri in enumerate(r):
            if not (math.isfinite(ri) and 0.0 <= ri <= MAX_ABS_M):
                raise GeometryError(f"range {i} is {ri}: ranges must be finite, >= 0 and <= 1e6 m")
    flat: list[float] = A.ravel().tolist()
    if not (math.isfinite(sum(flat)) and min(flat) >= -MAX_ABS_M and max(flat) <= MAX_ABS_M):
        for i, row in enumerate(A.tolist()):
            if not all(math.isfinite(c) and abs(c) <= MAX_ABS_M for c in row):
                raise GeometryError(
                    f"anchor {i} is {row}: coordinates must be finite and within 1e6 m"
                )
    s = _as_sigmas(sigmas, k)
    return _Problem(d, A, flat[0::d], flat[1::d], r, s, [1.0 / (si * si) for si in s])


def _distinct_count(rows: list[list[float]]) -> tuple[int, tuple[int, int] | None]:
    """Number of distinct anchor positions and one coincident pair, if any."""
    reps: list[list[float]] = []
    pair: tuple[int, int] | None = None
    rep_idx: list[int] = []
    for i, row in enumerate(rows):
        for j, q in zip(rep_idx, reps, strict=True):
            if math.dist(row, q) < COINCIDENT_M:
                pair = pair or (j, i)
                break
        else:
            reps.append(row)
            rep_idx.append(i)
    return len(reps), pair


def _check_distinct(p: _Problem, idx: Sequence[int]) -> None:
    n, pair = _distinct_count([p.rows[i] for i in idx])
    if n < p.d + 1:
        i, j = (idx[pair[0]], idx[pair[1]]) if pair else (idx[0], idx[0])
        raise GeometryError(
            f"anchors {i} and {j} coincide: only {n} distinct anchor positions, "
            f"{p.d}-D trilateration needs {p.d + 1}"
        )


# --------------------------------------------------------------------------------------------
# Small dense helpers
# --------------------------------------------------------------------------------------------


def wrap_angle(a_rad: float) -> float:
    """``a_rad`` wrapped to [-π, π)."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


_wrap = wrap_angle


def _chi2_quantile(dof: int, z: float = _Z99) -> float:
    """Wilson–Hilferty approximation of the χ² quantile (within 1 % for dof ≥ 1)."""
    h = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - h + z * math.sqrt(h)) ** 3)


def _cov_from_fisher(F: FloatArray, var_cap: float) -> tuple[FloatArray, bool]:
    """F⁻¹, with eigen-directions whose variance would exceed ``var_cap`` set to ``var_cap``.

    The ranges confine the position to within the nearest circle, so ``var_cap`` (nearest range
    plus noise, squared) is an honest bound where the linearised information vanishes.
    """
    mu, V = np.linalg.eigh(F)
    floor = 1.0 / var_cap
    degenerate = bool(mu[0] < floor)
    cov = (V / np.maximum(mu, floor)) @ V.T
    return 0.5 * (cov + cov.T), degenerate


def _cov2(a11: float, a12: float, a22: float, var_cap: float) -> tuple[FloatArray, bool]:
    """2×2 closed form of :func:`_cov_from_fisher` (no LAPACK call on the hot path)."""
    m = 0.5 * (a11 + a22)
    h = math.hypot(0.5 * (a11 - a22), a12)
    floor = 1.0 / var_cap
    if m - h >= floor:
        det = a11 * a22 - a12 * a12
        return np.array([[a22 / det, -a12 / det], [-a12 / det, a11 / det]]), False
    return _cov_from_fisher(np.array([[a11, a12], [a12, a22]]), var_cap)


def _var_cap(r: Sequence[float], s: Sequence[float]) -> float:
    return (min(r) + max(s)) ** 2 + 1e-12


def _solve_small(M: FloatArray, b: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Solve stacked (n, d, d) @ x = (n, d) for d = 2, 3 in closed form; flag singular rows."""
    d = M.shape[-1]
    if d == 2:
        a, c, e = M[:, 0, 0], M[:, 0, 1], M[:, 1, 1]
        det = a * e - c * c
        scale = (a + e) ** 2
        ok = det > 1e-12 * scale
        det = np.where(ok, det, 1.0)
        x = np.stack(((e * b[:, 0] - c * b[:, 1]) / det, (a * b[:, 1] - c * b[:, 0]) / det), -1)
    else:
        C = np.cross(M[:, 1], M[:, 2])
        det = np.einsum("ni,ni->n", M[:, 0], C)
        scale = np.einsum("nii->n", M) ** 3
        ok = np.abs(det) > 1e-12 * scale
        det = np.where(ok, det, 1.0)
        adj = np.stack((C, np.cross(M[:, 2], M[:, 0]), np.cross(M[:, 0], M[:, 1])), -1)
        x = np.einsum("nij,nj->ni", adj, b) / det[:, None]
    return np.where(ok[:, None], x, 0.0), ok


# --------------------------------------------------------------------------------------------
# Scalar 2-D core: plain floats, no numpy per call
# --------------------------------------------------------------------------------------------


def _moments2(
    xs: list[float], ys: list[float], r: list[float], s: list[float]
) -> tuple[float, float, float, float, float, float, float]:
    """Weighted centred normal equations of the linearised problem (the ‖p‖² term eliminated).

    Row i: 2 (a_i − ā)ᵀ p' = ‖a_i − ā‖² − r_i² − mean; weight 1/(σ_i² (r_i² + σ_i²)) since the
    squared range has variance ≈ 4 r² σ². Returns (mx, my, S11, S12, S22, b1, b2).
    """
    v = [1.0 / (si * si * (ri * ri + si * si)) for ri, si in zip(r, s, strict=False)]
    sv = mx = my = 0.0
    for ax, ay, vi in zip(xs, ys, v, strict=False):
        sv += vi
        mx += vi * ax
        my += vi * ay
    mx /= sv
    my /= sv
    s11 = s12 = s22 = b1 = b2 = 0.0
    for ax, ay, ri, vi in zip(xs, ys, r, v, strict=False):
        cx = ax - mx
        cy = ay - my
        g = vi * (cx * cx + cy * cy - ri * ri)
        s11 += vi * cx * cx
        s12 += vi * cx * cy
        s22 += vi * cy * cy
        b1 += cx * g
        b2 += cy * g
    return mx, my, s11, s12, s22, 0.5 * b1, 0.5 * b2


def _flat_ratio2(s11: float, s12: float, s22: float) -> float:
    """Minor/major std ratio of the (weighted) anchor scatter: 0 collinear, 1 isotropic."""
    m = 0.5 * (s11 + s22)
    h = math.hypot(0.5 * (s11 - s22), s12)
    if m + h <= 0.0:
        return 0.0
    return math.sqrt(max(m - h, 0.0) / (m + h))


def _axis2(
    xs: list[float], ys: list[float], r: list[float], s: list[float]
) -> tuple[float, float, float, float]:
    """Weighted centre (mx, my) and major-axis unit vector (ux, uy) of a 2-D anchor set."""
    mx, my, s11, s12, s22, _, _ = _moments2(xs, ys, r, s)
    l1 = 0.5 * (s11 + s22) + math.hypot(0.5 * (s11 - s22), s12)
    if abs(s12) > 1e-12 * max(l1, 1e-300):
        ux, uy = l1 - s22, s12
    else:
        ux, uy = (1.0, 0.0) if s11 >= s22 else (0.0, 1.0)
    n = math.hypot(ux, uy)
    return mx, my, ux / n, uy / n


def _twin_seeds2(
    xs: list[float], ys: list[float], r: list[float], s: list[float]
) -> list[list[float]]:
    """2-D plain-float :func:`_twin_seeds`: along-line coordinate by 1-D least squares, then
    t = ±√(mean r² − along-line distance²) across the anchors' principal line."""
    mx, my, ux, uy = _axis2(xs, ys, r, s)
    v = [1.0 / (si * si * (ri * ri + si * si)) for ri, si in zip(r, s, strict=False)]
    sv = math.fsum(v)
    t = [(ax - mx) * ux + (ay - my) * uy for ax, ay in zip(xs, ys, strict=False)]
    g = [ri * ri - ti * ti for ri, ti in zip(r, t, strict=False)]
    gm = math.fsum(vi * gi for vi, gi in zip(v, g, strict=False)) / sv
    num = math.fsum(vi * ti * (gi - gm) for vi, ti, gi in zip(v, t, g, strict=False))
    den = math.fsum(vi * ti * ti for vi, ti in zip(v, t, strict=False))
    q = -0.5 * num / den if den > 0.0 else 0.0
    h2 = math.fsum(vi * (ri * ri - (ti - q) ** 2) for vi, ri, ti in zip(v, r, t, strict=False)) / sv
    h = math.sqrt(max(h2, 0.0))
    bx, by = mx + q * ux, my + q * uy
    return [[bx - h * uy, by + h * ux], [bx + h * uy, by - h * ux]]


def _flat_seeds(
    p: _Problem, idx: Sequence[int], seed: list[float], ratio: float, floor: float = FLAT_SEED_RATIO
) -> list[list[float]]:
    """Seeds in both mirror basins of a flat anchor set: the linear solution and its reflection
    across the anchors' principal line (plane), or, when the set is so flat that the linear
    system has lost the across coordinate, :func:`_twin_seeds`."""
    if p.d == 2:
        xs, ys, r, s, _ = p.cols(idx)
        if ratio < floor:
            return _twin_seeds2(xs, ys, r, s)
        mx, my, ux, uy = _axis2(xs, ys, r, s)
        t = (seed[0] - mx) * -uy + (seed[1] - my) * ux  # across-line coordinate
        return [seed, [seed[0] + 2.0 * t * uy, seed[1] - 2.0 * t * ux]]
    A, r_a, w_a = p.arrays(idx)
    if ratio < floor:
        return [t.tolist() for t in _twin_seeds(A, r_a, w_a)]
    _, c, axes = _flat_frame(A, w_a / (r_a * r_a + 1.0 / w_a))
    nrm = axes[p.d - 1]
    x = np.asarray(seed)
    return [seed, (x - 2.0 * float((x - c) @ nrm) * nrm).tolist()]


def _gn2(
    xs: list[float], ys: list[float], r: list[float], w: list[float], x: float, y: float
) -> tuple[float, float, float, float, float, float, float]:
    """Weighted Gauss–Newton on Σ w_i (r_i − ‖p − a_i‖)²; returns (x, y, F11, F12, F22, χ²,
    Σ e²).

    F and χ² are evaluated at the last linearisation point, which differs from the returned
    point by less than the step tolerance.
    """
    # 1e-3 σ: far below the noise, reached in two iterations from the linear seed
    tol2 = (1e-3 * min(1.0 / math.sqrt(max(w)), 1.0)) ** 2
    cap = max(r) + 1.0
    a11 = a12 = a22 = chi2 = sse = 0.0
    for _ in range(_MAX_ITER):
        a11 = a12 = a22 = b1 = b2 = chi2 = sse = 0.0
        for ax, ay, ri, wi in zip(xs, ys, r, w, strict=False):
            dx = x - ax
            dy = y - ay
            d2 = dx * dx + dy * dy
            di = math.sqrt(d2)
            e = ri - di
            ee = e * e
            sse += ee
            chi2 += wi * ee
            if d2 > 1e-24:
                t = wi / d2
                tx = t * dx
                a11 += tx * dx
                a12 += tx * dy
                a22 += t * dy * dy
                g = wi * e / di
                b1 += g * dx
                b2 += g * dy
        t11, t22 = a11, a22
        det = t11 * t22 - a12 * a12
        tr = t11 + t22
        if det <= 1e-12 * tr * tr:  # rank-deficient at this point: Levenberg damping
            lam = 1e-6 * tr + 1e-12
            t11 += lam
            t22 += lam
            det = t11 * t22 - a12 * a12
        sx = (t22 * b1 - a12 * b2) / det
        sy = (t11 * b2 - a12 * b1) / det
        step2 = sx * sx + sy * sy
        if step2 > cap * cap:
            f = cap / math.sqrt(step2)
            sx *= f
            sy *= f
        x += sx
        y += sy
        if step2 <= tol2:
            break
    # χ² and Σ e² were evaluated before the last step: move them along the GN linear model
    # (exact to second order), so exact ranges report a zero residual
    c2 = max(
        chi2 - 2.0 * (sx * b1 + sy * b2) + sx * (a11 * sx + a12 * sy) + sy * (a12 * sx + a22 * sy),
        0.0,
    )
    sse = sse * c2 / chi2 if chi2 > 0.0 else 0.0
    return x, y, a11, a12, a22, c2, sse


# --------------------------------------------------------------------------------------------
# Vectorised core: (n, k, d); zero weight marks an unusable measurement
# --------------------------------------------------------------------------------------------


def _sums2(
    ax: FloatArray, ay: FloatArray, r: FloatArray, w: FloatArray, x: FloatArray, y: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """2-D component form of :func:`_fisher_nd`: (F11, F12, F22, g1, g2, χ²), each (n,)."""
    dx = x[:, None] - ax
    dy = y[:, None] - ay
    d2 = dx * dx + dy * dy
    dist = np.sqrt(d2)
    e = r - dist
    we = w * e
    chi2 = np.einsum("nk,nk->n", we, e)
    inv = np.divide(1.0, dist, out=np.zeros_like(dist), where=dist > 1e-12)
    t = w * inv * inv
    tx = t * dx
    f11 = np.einsum("nk,nk->n", tx, dx)
    f12 = np.einsum("nk,nk->n", tx, dy)
    f22 = np.einsum("nk,nk->n", t * dy, dy)
    g = we * inv
    return f11, f12, f22, np.einsum("nk,nk->n", g, dx), np.einsum("nk,nk->n", g, dy), chi2


def _stack2(f11: FloatArray, f12: FloatArray, f22: FloatArray) -> FloatArray:
    return np.stack((np.stack((f11, f12), -1), np.stack((f12, f22), -1)), -2)


def _gn2_batch(
    A: FloatArray, r: FloatArray, w: FloatArray, X: FloatArray, iterations: int
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """2-D :func:`_gn_nd` on component arrays with closed-form 2×2 solves."""
    ax, ay = A[..., 0], A[..., 1]
    x, y = X[:, 0].copy(), X[:, 1].copy()
    cap = np.max(r, axis=-1) + 1.0
    for _ in range(iterations):
        f11, f12, f22, g1, g2, _ = _sums2(ax, ay, r, w, x, y)
        lam = 1e-9 * (f11 + f22) + 1e-12
        t11, t22 = f11 + lam, f22 + lam
        det = t11 * t22 - f12 * f12
        sx = (t22 * g1 - f12 * g2) / det
        sy = (t11 * g2 - f12 * g1) / det
        norm = np.sqrt(sx * sx + sy * sy)
        f = np.minimum(1.0, cap / np.maximum(norm, 1e-300))
        x += f * sx
        y += f * sy
    f11, f12, f22, _, _, chi2 = _sums2(ax, ay, r, w, x, y)
    ok = f11 * f22 - f12 * f12 > 1e-12 * (f11 + f22) ** 2
    return np.stack((x, y), -1), _stack2(f11, f12, f22), chi2, ok


def _linear2_batch(A: FloatArray, r: FloatArray, w: FloatArray) -> tuple[FloatArray, BoolArray]:
    """2-D :func:`_linear_nd` on component arrays."""
    ax, ay = A[..., 0], A[..., 1]
    live = w > 0
    v = np.divide(
        w,
        r * r + np.divide(1.0, w, out=np.ones_like(w), where=live),
        where=live,
        out=np.zeros_like(w),
    )
    sv = v.sum(-1)
    sv_safe = np.where(sv > 0, sv, 1.0)
    mx = np.einsum("nk,nk->n", v, ax) / sv_safe
    my = np.einsum("nk,nk->n", v, ay) / sv_safe
    cx = ax - mx[:, None]
    cy = ay - my[:, None]
    vcx = v * cx
    vcy = v * cy
    g = cx * cx + cy * cy - r * r
    s11 = np.einsum("nk,nk->n", vcx, cx)
    s12 = np.einsum("nk,nk->n", vcx, cy)
    s22 = np.einsum("nk,nk->n", vcy, cy)
    b1 = 0.5 * np.einsum("nk,nk->n", vcx, g)
    b2 = 0.5 * np.einsum("nk,nk->n", vcy, g)
    det = s11 * s22 - s12 * s12
    ok = (det > 1e-12 * (s11 + s22) ** 2) & (sv > 0)
    det = np.where(ok, det, 1.0)
    x = mx + np.where(ok, (s22 * b1 - s12 * b2) / det, 0.0)
    y = my + np.where(ok, (s11 * b2 - s12 * b1) / det, 0.0)
    return np.stack((x, y), -1), ok


def _linear_nd(A: FloatArray, r: FloatArray, w: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Closed-form linearised least squares per row (the ‖p‖² term eliminated by centring)."""
    if A.shape[-1] == 2:
        return _linear2_batch(A, r, w)
    s2 = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), 0.0)
    v = np.where(w > 0, w / (r * r + np.where(w > 0, s2, 1.0)), 0.0)
    sv = v.sum(-1)
    sv_safe = np.where(sv > 0, sv, 1.0)
    mean = np.einsum("nk,nkd->nd", v, A) / sv_safe[:, None]
    C = A - mean[:, None, :]
    g = v * (np.einsum("nkd,nkd->nk", C, C) - r * r)
    M = np.einsum("nk,nki,nkj->nij", v, C, C)
    b = 0.5 * np.einsum("nki,nk->ni", C, g)
    x, ok = _solve_small(M, b)
    return mean + x, ok & (sv > 0)


def _fisher_nd(
    A: FloatArray, r: FloatArray, w: FloatArray, X: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(F (n, d, d), g = HᵀWe (n, d), χ² (n,)) at X (n, d)."""
    if A.shape[-1] == 2:
        f11, f12, f22, g1, g2, chi2 = _sums2(A[..., 0], A[..., 1], r, w, X[:, 0], X[:, 1])
        return _stack2(f11, f12, f22), np.stack((g1, g2), -1), chi2
    D = X[:, None, :] - A
    dist = np.sqrt(np.einsum("nkd,nkd->nk", D, D))
    inv = np.where(dist > 1e-12, 1.0 / np.maximum(dist, 1e-12), 0.0)
    U = D * inv[..., None]
    e = np.where(w > 0, r - dist, 0.0)
    WU = U * w[..., None]
    F = np.einsum("nki,nkj->nij", WU, U)
    g = np.einsum("nki,nk->ni", WU, e)
    return F, g, np.einsum("nk,nk->n", w, e * e)


def _gn_nd(
    A: FloatArray, r: FloatArray, w: FloatArray, X: FloatArray, iterations: int
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """Fixed-count Gauss–Newton per row; returns (X, F, χ²) at the final point and an ok mask."""
    if A.shape[-1] == 2:
        return _gn2_batch(A, r, w, X, iterations)
    d = A.shape[-1]
    cap = (np.max(np.where(w > 0, r, 0.0), axis=-1) + 1.0)[:, None]
    eye = np.eye(d)
    for _ in range(iterations):
        F, g, _ = _fisher_nd(A, r, w, X)
        tr = np.einsum("nii->n", F)
        step, ok = _solve_small(F + (1e-9 * tr + 1e-12)[:, None, None] * eye, g)
        norm = np.sqrt(np.einsum("nd,nd->n", step, step))[:, None]
        X = X + step * np.minimum(1.0, cap / np.maximum(norm, 1e-300))
    F, _, chi2 = _fisher_nd(A, r, w, X)
    _, ok = _solve_small(F, np.zeros(X.shape))
    return X, F, chi2, ok


def _circle_pair(
    ai: FloatArray, ri: FloatArray, aj: FloatArray, rj: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Both intersection points of two circles (n, 2); for circles that do not meet, the
    midpoint of their closest points (twice)."""
    dv = aj - ai
    dd = np.sqrt(np.einsum("nd,nd->n", dv, dv))
    dd_safe = np.maximum(dd, 1e-12)
    u = dv / dd_safe[:, None]
    a = (dd * dd + ri * ri - rj * rj) / (2.0 * dd_safe)
    h2 = ri * ri - a * a
    # separate: closest points at ri and dd − rj; nested: both on the side of the inner circle
    apart = dd > ri + rj
    nested = dd < np.abs(ri - rj)
    a = np.where(apart, 0.5 * (ri + dd - rj), a)
    a = np.where(nested & (ri >= rj), 0.5 * (ri + dd + rj), a)
    a = np.where(nested & (ri < rj), 0.5 * (dd - ri - rj), a)
    h = np.sqrt(np.where(apart | nested, 0.0, np.maximum(h2, 0.0)))
    base = ai + a[:, None] * u
    n = np.stack((-u[:, 1], u[:, 0]), -1)
    return base + h[:, None] * n, base - h[:, None] * n


def _sphere_triple(
    a1: FloatArray, r1: FloatArray, a2: FloatArray, r2: FloatArray, a3: FloatArray, r3: FloatArray
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Both intersection points of three spheres (n, 3), z² clamped at 0 where they miss."""
    d12 = a2 - a1
    d = np.sqrt(np.einsum("nd,nd->n", d12, d12))
    ex = d12 / np.maximum(d, 1e-12)[:, None]
    d13 = a3 - a1
    i = np.einsum("nd,nd->n", ex, d13)
    ey = d13 - i[:, None] * ex
    j = np.sqrt(np.einsum("nd,nd->n", ey, ey))
    ok = (d > COINCIDENT_M) & (j > 1e-9 * np.maximum(d, 1.0))
    ey = ey / np.maximum(j, 1e-12)[:, None]
    ez = np.cross(ex, ey)
    d_s = np.maximum(d, 1e-12)
    j_s = np.maximum(j, 1e-12)
    x = (r1 * r1 - r2 * r2 + d * d) / (2.0 * d_s)
    y = (r1 * r1 - r3 * r3 + i * i + j * j) / (2.0 * j_s) - (i / j_s) * x
    z = np.sqrt(np.maximum(r1 * r1 - x * x - y * y, 0.0))
    base = a1 + x[:, None] * ex + y[:, None] * ey
    return base + z[:, None] * ez, base - z[:, None] * ez, ok


def _pick(p: FloatArray, q: FloatArray, score_p: FloatArray, score_q: FloatArray) -> FloatArray:
    return np.where((score_p <= score_q)[:, None], p, q)


def _centroid_nd(
    A: FloatArray, r: FloatArray, prior: FloatArray | None, use_prior: BoolArray | None = None
) -> tuple[FloatArray, BoolArray]:
    """Paper §III-B: centroid of the curved triangle's corners (A: (n, d+1, d) nearest anchors).

    2-D: for each pair of circles, the intersection point nearest the third circle. 3-D: for
    each triple of spheres, the intersection nearest the fourth. Where the anchors are flat
    (``use_prior``) the corner nearest the prior is taken instead, which resolves the mirror.
    """
    n, m, d = A.shape
    corners = []
    oks = []
    combos: list[tuple[int, ...]] = list(itertools.combinations(range(m), d))
    for combo in combos:
        rest = next(t for t in range(m) if t not in combo)
        i, j = combo[0], combo[1]
        if d == 2:
            p, q = _circle_pair(A[:, i], r[:, i], A[:, j], r[:, j])
            ok = np.ones(n, dtype=bool)
        else:
            t = combo[2]
            p, q, ok = _sphere_triple(A[:, i], r[:, i], A[:, j], r[:, j], A[:, t], r[:, t])
        ar = A[:, rest]
        sp = np.abs(np.linalg.norm(p - ar, axis=-1) - r[:, rest])
        sq = np.abs(np.linalg.norm(q - ar, axis=-1) - r[:, rest])
        if prior is not None and use_prior is not None:
            sp = np.where(use_prior, np.linalg.norm(p - prior, axis=-1), sp)
            sq = np.where(use_prior, np.linalg.norm(q - prior, axis=-1), sq)
        corners.append(_pick(p, q, sp, sq))
        oks.append(ok)
    C = np.stack(corners, 1)
    OK = np.stack(oks, 1).astype(np.float64)
    cnt = OK.sum(1)
    X = np.einsum("nc,ncd->nd", OK, C) / np.maximum(cnt, 1.0)[:, None]
    return X, cnt > 0


# --------------------------------------------------------------------------------------------
# Scalar solvers on a validated problem
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _Sol:
    x: list[float]
    F: FloatArray | tuple[float, float, float]
    chi2: float
    idx: tuple[int, ...]
    sse: float  # Σ e² unweighted, for the residual RMS


def _flat_frame(A: FloatArray, wts: FloatArray) -> tuple[float, FloatArray, FloatArray]:
    """(minor/major std ratio, weighted centre, principal axes rows, major first) of anchors."""
    c = (wts[:, None] * A).sum(0) / wts.sum()
    C = A - c
    S = (wts[:, None, None] * C[:, :, None] * C[:, None, :]).sum(0)
    lam, V = np.linalg.eigh(S)
    lam = np.maximum(lam, 0.0)
    d = A.shape[1]
    if lam[-1] <= 0.0:
        return 0.0, c, V.T[::-1]
    # 3-D: flat means the anchors span a plane (the smallest axis against the middle one)
    ratio = math.sqrt(lam[0] / lam[1]) if d == 3 and lam[1] > 0 else math.sqrt(lam[0] / lam[-1])
    return ratio, c, V.T[::-1]


def _twin_seeds(A: FloatArray, r: FloatArray, wts: FloatArray) -> list[FloatArray]:
    """Seeds on both sides of a (nearly) flat anchor set: solve the in-line/in-plane coordinates
    linearly, then t = ±√(r² − in-plane distance²) across it."""
    _, c, axes = _flat_frame(A, wts)
    d = A.shape[1]
    B = axes[: d - 1]  # in-subspace axes
    nrm = axes[d - 1]
    S = (A - c) @ B.T  # (k, d-1)
    v = wts / (r * r + 1.0 / wts)
    sv = v.sum()
    g = r * r - np.einsum("kd,kd->k", S, S)
    gm = (v * g).sum() / sv
    sbar = (v[:, None] * S).sum(0) / sv
    Sc = S - sbar
    M = (v[:, None, None] * Sc[:, :, None] * Sc[:, None, :]).sum(0)
    rhs = -0.5 * (v[:, None] * Sc * (g - gm)[:, None]).sum(0)
    try:
        q = np.linalg.solve(M, rhs)
    except np.linalg.LinAlgError:
        q = np.zeros(d - 1)
    t2 = float((v * (r * r - np.einsum("kd,kd->k", S - q, S - q))).sum() / sv)
    t = math.sqrt(max(t2, 0.0))
    base = c + q @ B
    return [base + t * nrm, base - t * nrm]


def _wls_from(p: _Problem, idx: Sequence[int], seed: Sequence[float]) -> _Sol:
    if p.d == 2:
        xs, ys, r, _, w = p.cols(idx)
        x, y, a11, a12, a22, chi2, sse = _gn2(xs, ys, r, w, seed[0], seed[1])
        return _Sol([x, y], (a11, a12, a22), chi2, tuple(idx), sse)
    rows = p.rows
    sub = rows if len(idx) == p.k else [rows[i] for i in idx]
    r = p.r if len(idx) == p.k else [p.r[i] for i in idx]
    w = p.w if len(idx) == p.k else [p.w[i] for i in idx]
    x3, F3, chi2, sse = _gn3(sub, r, w, list(seed))
    return _Sol(x3, np.array(F3), chi2, tuple(idx), sse)


def _gn3(
    rows: list[list[float]], r: list[float], w: list[float], x: list[float]
) -> tuple[list[float], list[list[float]], float, float]:
    """3-D plain-float Gauss–Newton (as :func:`_gn2`, Cramer's rule for the 3×3 step)."""
    tol2 = (1e-3 * min(1.0 / math.sqrt(max(w)), 1.0)) ** 2
    cap = max(r) + 1.0
    px, py, pz = x
    F = [[0.0] * 3 for _ in range(3)]
    chi2 = sse = 0.0
    for _ in range(_MAX_ITER):
        a11 = a12 = a13 = a22 = a23 = a33 = b1 = b2 = b3 = chi2 = sse = 0.0
        for (ax, ay, az), ri, wi in zip(rows, r, w, strict=False):
            dx, dy, dz = px - ax, py - ay, pz - az
            d2 = dx * dx + dy * dy + dz * dz
            di = math.sqrt(d2)
            e = ri - di
            sse += e * e
            chi2 += wi * e * e
            if d2 > 1e-24:
                t = wi / d2
                a11 += t * dx * dx
                a12 += t * dx * dy
                a13 += t * dx * dz
                a22 += t * dy * dy
                a23 += t * dy * dz
                a33 += t * dz * dz
                g = wi * e / di
                b1 += g * dx
                b2 += g * dy
                b3 += g * dz
        F = [[a11, a12, a13], [a12, a22, a23], [a13, a23, a33]]
        lam = 1e-9 * (a11 + a22 + a33) + 1e-12
        m11, m22, m33 = a11 + lam, a22 + lam, a33 + lam
        c11 = m22 * m33 - a23 * a23
        c12 = a13 * a23 - a12 * m33
        c13 = a12 * a23 - a13 * m22
        det = m11 * c11 + a12 * c12 + a13 * c13
        c22 = m11 * m33 - a13 * a13
        c23 = a12 * a13 - m11 * a23
        c33 = m11 * m22 - a12 * a12
        sx = (c11 * b1 + c12 * b2 + c13 * b3) / det
        sy = (c12 * b1 + c22 * b2 + c23 * b3) / det
        sz = (c13 * b1 + c23 * b2 + c33 * b3) / det
        step2 = sx * sx + sy * sy + sz * sz
        if step2 > cap * cap:
            f = cap / math.sqrt(step2)
            sx, sy, sz = sx * f, sy * f, sz * f
        px, py, pz = px + sx, py + sy, pz + sz
        if step2 <= tol2:
            break
    return [px, py, pz], F, chi2, sse


def _linear_seed(p: _Problem, idx: Sequence[int]) -> tuple[list[float], float]:
    """Linear LS solution and the anchors' flatness ratio."""
    if p.d == 2:
        xs, ys, r, s, _ = p.cols(idx)
        mx, my, s11, s12, s22, b1, b2 = _moments2(xs, ys, r, s)
        ratio = _flat_ratio2(s11, s12, s22)
        det = s11 * s22 - s12 * s12
        if det <= 1e-12 * (s11 + s22) ** 2:
            return [mx, my], ratio
        return [mx + (s22 * b1 - s12 * b2) / det, my + (s11 * b2 - s12 * b1) / det], ratio
    A, r_a, w_a = p.arrays(idx)
    X, _ = _linear_nd(A[None], r_a[None], w_a[None])
    ratio, _, _ = _flat_frame(A, w_a / (r_a * r_a + 1.0 / w_a))
    return X[0].tolist(), ratio


def _solve_wls(
    p: _Problem, idx: Sequence[int], prior: Sequence[float] | None
) -> tuple[_Sol, _Sol | None]:
    """WLS seeded by the linear solution; on flat anchor sets both mirror basins are solved and
    the twin is returned too when it cannot be ruled out."""
    seed, ratio = _linear_seed(p, idx)
    if ratio >= TWIN_RATIO:
        return _wls_from(p, idx, seed), None
    _check_distinct(p, idx)  # too few distinct positions always shows up as a flat set
    if ratio == 0.0 and p.d == 3:
        raise GeometryError("anchors are collinear: 3-D trilateration needs them to span a plane")
    sols = [_wls_from(p, idx, t) for t in _flat_seeds(p, idx, seed, ratio)]
    return _choose_twin(p, idx, sols, prior)


def _choose_twin(
    p: _Problem, idx: Sequence[int], sols: list[_Sol], prior: Sequence[float] | None
) -> tuple[_Sol, _Sol | None]:
    """The better-fitting of two mirror solutions, or, when they fit equally well, the one
    nearer the prior; the other is returned as the twin when it cannot be ruled out."""
    best, other = sorted(sols, key=lambda s: s.chi2)
    apart = math.dist(best.x, other.x) > 3.0 * max(p.s[i] for i in idx)
    if not apart or other.chi2 - best.chi2 >= AMBIGUITY_CHI2:
        return best, None
    if prior is not None:
        near = min(sols, key=lambda s: math.dist(s.x, prior))
        return near, (other if near is best else best)
    return best, other


def _make_fix(
    p: _Problem,
    sol: _Sol,
    method: str,
    twin: _Sol | None = None,
    resolved: bool = False,
) -> Fix:
    idx = sol.idx
    _, _, r, s, _ = p.cols(idx)
    cap = _var_cap(r, s)
    if isinstance(sol.F, tuple):
        cov, degenerate = _cov2(*sol.F, cap)
    else:
        cov, degenerate = _cov_from_fisher(sol.F, cap)
    rms = math.sqrt(sol.sse / len(idx))
    twin_x = None
    ambiguous = False
    if twin is not None:
        twin_x = np.array(twin.x, dtype=np.float64)
        if not resolved:
            # honest spread: the estimate may be either twin
            dv = twin_x - np.array(sol.x)
            cov = cov + np.outer(dv, dv)
            ambiguous = degenerate = True
    if not (math.isfinite(rms + sum(sol.x)) and math.isfinite(float(cov.sum()))):
        raise GeometryError("trilateration did not converge to a finite solution")
    x = np.array(sol.x, dtype=np.float64)
    return Fix(x, cov, rms, idx, method, degenerate, ambiguous, sol.chi2, twin_x)


def _fisher_at(p: _Problem, idx: Sequence[int], x: Sequence[float]) -> _Sol:
    """Fisher information, χ² and Σ e² at a given point (no iteration)."""
    A, r_a, w_a = p.arrays(idx)
    X = np.asarray(x, dtype=np.float64)[None]
    F, _, chi2 = _fisher_nd(A[None], r_a[None], w_a[None], X)
    e = r_a - np.linalg.norm(A - X, axis=1)
    sse = float(e @ e)
    if p.d == 2:
        f = F[0]
        F2 = (float(f[0, 0]), float(f[0, 1]), float(f[1, 1]))
        return _Sol(list(x), F2, float(chi2[0]), tuple(idx), sse)
    return _Sol(list(x), F[0], float(chi2[0]), tuple(idx), sse)


def _nearest(p: _Problem, m: int) -> list[int]:
    return sorted(range(p.k), key=lambda i: p.r[i])[:m]


# --------------------------------------------------------------------------------------------
# Public: trilateration
# --------------------------------------------------------------------------------------------


def trilaterate(
    anchors: npt.ArrayLike,
    ranges: npt.ArrayLike,
    sigmas: npt.ArrayLike | None = None,
    method: str = "wls",
    prior: npt.ArrayLike | None = None,
) -> Fix:
    """Position from ranges to anchors at known positions (paper §III-B, spec §6.2).

    ``anchors`` (k, 2) or (k, 3) m; ``ranges`` (k,) m; ``sigmas`` scalar or (k,) m (default
    :data:`DEFAULT_SIGMA_M`); ``prior`` (d,) the previous estimate plus odometry, used only to
    pick between mirror twins when the anchors are (nearly) collinear (coplanar in 3-D).

    Methods: ``centroid`` the paper's curved-triangle centroid from the d + 1 nearest anchors;
    ``linear`` closed-form linearised least squares; ``wls`` Gauss–Newton on the weighted range
    residuals seeded by ``linear`` (default); ``robust`` ``wls`` with backward elimination of
    NLOS anchors while the χ² test fails and redundancy remains.

    Raises :class:`GeometryError` for too few anchors, fewer than d + 1 distinct anchor
    positions, NaN/inf/negative ranges or coordinates, or 3-D anchors on one line. A
    rank-deficient geometry returns a Fix with ``degenerate`` set and an inflated covariance.
    """
    if method not in METHODS:
        raise ValueError(f"unknown trilateration method {method!r}; expected one of {METHODS}")
    if method in ("wls", "robust"):
        # the same 2-D fix in C (teamd.fastcore), or None: then the code below decides
        fast = fastcore.wls2(anchors, ranges, sigmas, prior)
        n = 0 if fast is None else fast.n_anchors
        # robust eliminates nothing when the χ² test passes (see _robust_fix)
        if fast is not None and (method == "wls" or n <= 3 or fast.chi2 <= _chi2_quantile(n - 2)):
            return Fix(
                fast.position,
                fast.covariance,
                fast.residual_rms_m,
                tuple(range(n)),
                method,
                fast.degenerate,
                fast.ambiguous,
                fast.chi2,
                fast.twin,
            )
    p = _problem(anchors, ranges, sigmas)
    pr: list[float] | None = None
    if prior is not None:
        pa = np.asarray(prior, dtype=np.float64).reshape(-1)
        if pa.shape[0] < p.d or not np.isfinite(pa[: p.d]).all():
            raise GeometryError(f"prior must be a finite ({p.d},) position, got {pa}")
        pr = pa[: p.d].tolist()
    idx = list(range(p.k))
    if method == "wls":
        sol, twin = _solve_wls(p, idx, pr)
        return _make_fix(p, sol, "wls", twin, resolved=pr is not None)
    if method == "linear":
        seed, ratio = _linear_seed(p, idx)
        if ratio < TWIN_RATIO:
            _check_distinct(p, idx)
            # the linear system loses the across-line coordinate: take it from the twin seeds
            # keep the closed-form solution itself unless the linear system is singular
            floor = 1e-4
            sols = [_fisher_at(p, idx, t) for t in _flat_seeds(p, idx, seed, ratio, floor)]
            sol, twin = _choose_twin(p, idx, sols, pr)
            return _make_fix(p, sol, "linear", twin, resolved=pr is not None)
        return _make_fix(p, _fisher_at(p, idx, seed), "linear")
    if method == "centroid":
        return _centroid_fix(p, pr)
    return _robust_fix(p, pr)


def _centroid_fix(p: _Problem, prior: list[float] | None) -> Fix:
    idx = _nearest(p, p.d + 1)
    _check_distinct(p, idx)
    A, r_a, _ = p.arrays(idx)
    ratio, _, _ = _flat_frame(A, np.ones(len(idx)))
    if ratio == 0.0 and p.d == 3:
        raise GeometryError("anchors are collinear: 3-D trilateration needs them to span a plane")
    if ratio >= TWIN_RATIO:
        X, ok = _centroid_nd(A[None], r_a[None], None)
        if not ok[0]:
            raise GeometryError("no three of the nearest anchors span the space")
        return _make_fix(p, _fisher_at(p, idx, X[0].tolist()), "centroid")
    # flat: the mirror image of the centroid may fit as well. Build the centroid from the
    # corners nearest that mirror image and choose between the two as for the WLS twins. On an
    # exact line the nearest-third-circle scores tie, so the first side is forced by a far point.
    _, c, axes = _flat_frame(A, np.ones(len(idx)))
    nrm = axes[p.d - 1]
    if ratio < 1e-6:
        far = c + (max(p.r[i] for i in idx) + 1.0) * nrm
        X0, ok = _centroid_nd(A[None], r_a[None], far[None], np.ones(1, bool))
    else:
        X0, ok = _centroid_nd(A[None], r_a[None], None)
    mirror = X0[0] - 2.0 * float((X0[0] - c) @ nrm) * nrm
    X1, ok1 = _centroid_nd(A[None], r_a[None], mirror[None], np.ones(1, bool))
    if not (ok[0] and ok1[0]):
        raise GeometryError("no three of the nearest anchors span the space")
    sols = [_fisher_at(p, idx, X0[0].tolist()), _fisher_at(p, idx, X1[0].tolist())]
    sol, twin = _choose_twin(p, idx, sols, prior)
    return _make_fix(p, sol, "centroid", twin, resolved=prior is not None)


def _robust_fix(p: _Problem, prior: list[float] | None) -> Fix:
    """Backward elimination of NLOS anchors.

    While the χ² test (99 %) fails and more than d + 1 anchors remain, solve every
    leave-one-out subset and drop the anchor j whose removal lowers χ² by more than the
    χ²(1) 99 % quantile and whose range is *longer* than the subset solution predicts.
    Leave-one-out rather than "largest residual" because a biased range drags the solution
    towards itself and spreads its error over the other residuals (masking); one-sided because
    NLOS only ever lengthens a UWB range, so a short range is noise, not an outlier to cut. With
    k ≤ 8 each round costs k small solves.
    """
    idx = list(range(p.k))
    sol, twin = _solve_wls(p, idx, prior)
    rows = p.rows
    q1 = _chi2_quantile(1)
    while len(sol.idx) > p.d + 1 and sol.chi2 > _chi2_quantile(len(sol.idx) - p.d):
        best: _Sol | None = None
        for j in sol.idx:
            sub = [i for i in sol.idx if i != j]
            if _distinct_count([rows[i] for i in sub])[0] < p.d + 1:
                continue
            cand = _wls_from(p, sub, sol.x)
            longer = p.r[j] > math.dist(rows[j], cand.x)
            if longer and sol.chi2 - cand.chi2 > q1 and (best is None or cand.chi2 < best.chi2):
                best = cand
        if best is None:
            break
        log.debug(
            "robust: dropped anchor(s) %s, chi2 %.3g -> %.3g",
            sorted(set(sol.idx) - set(best.idx)),
            sol.chi2,
            best.chi2,
        )
        sol, twin = best, None
    return _make_fix(p, sol, "robust", twin, resolved=prior is not None)


def trilaterate_batch(
    anchors: npt.ArrayLike,
    ranges: npt.ArrayLike,
    method: str = "wls",
    sigmas: npt.ArrayLike | None = None,
    iterations: int = 3,
    prior: npt.ArrayLike | None = None,
) -> BatchFix:
    """Vectorised :func:`trilaterate` over n independent problems.

    ``anchors`` (n, k, d) or (k, d) shared; ``ranges`` (n, k); ``sigmas`` scalar, (k,) or
    (n, k). A NaN/inf/negative range or NaN anchor makes that measurement unused (not an error);
    rows left with fewer than d + 1 usable anchors, or with singular geometry, are flagged
    ``degenerate`` and carry the anchors' centroid with a covariance of the nearest range
    squared; no output is NaN. ``wls`` runs a fixed number of Gauss–Newton iterations from the
    ``linear`` seed; ``prior`` (n, d) picks the mirror side on flat rows, as in the scalar call.
    """
    if method not in METHODS:
        raise ValueError(f"unknown trilateration method {method!r}; expected one of {METHODS}")
    R = np.asarray(ranges, dtype=np.float64)
    A = np.asarray(anchors, dtype=np.float64)
    if R.ndim != 2:
        raise GeometryError(f"ranges must be (n, k), got shape {R.shape}")
    n, k = R.shape
    if A.ndim == 2:
        A = np.broadcast_to(A, (n, *A.shape))
    if A.ndim != 3 or A.shape[:2] != (n, k) or A.shape[2] not in (2, 3):
        raise GeometryError(f"anchors must be (n, k, 2|3) = ({n}, {k}, d), got {A.shape}")
    d = A.shape[2]
    if sigmas is None:
        S = np.full((n, k), DEFAULT_SIGMA_M)
    else:
        S = np.broadcast_to(np.asarray(sigmas, dtype=np.float64), (n, k))
    # comparisons are False for NaN, and inf fails the bound: no separate isfinite passes
    valid = (R >= 0.0) & (R <= MAX_ABS_M) & (S > 0.0) & (S <= MAX_ABS_M)
    for c in range(d):
        valid &= np.abs(A[..., c]) <= MAX_ABS_M
    A = np.where(valid[..., None], A, 0.0)
    R = np.where(valid, R, 0.0)
    W = np.where(valid, 1.0 / np.where(valid, S, 1.0) ** 2, 0.0)
    pri = None
    if prior is not None:
        pri = np.asarray(prior, dtype=np.float64)
        if pri.shape != (n, d):
            raise GeometryError(f"prior must be ({n}, {d}), got {pri.shape}")
    # degenerate rows may divide by zero on the way; _finish_batch replaces whatever they hold
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if n <= _BATCH_CHUNK:
            return _batch_core(A, R, W, valid, pri, method, iterations)
        # chunks keep the (chunk, k) temporaries in cache: about 2x over one pass at n = 1e5
        parts = [
            _batch_core(
                A[i : i + _BATCH_CHUNK],
                R[i : i + _BATCH_CHUNK],
                W[i : i + _BATCH_CHUNK],
                valid[i : i + _BATCH_CHUNK],
                None if pri is None else pri[i : i + _BATCH_CHUNK],
                method,
                iterations,
            )
            for i in range(0, n, _BATCH_CHUNK)
        ]
    return BatchFix(
        np.concatenate([b.positions for b in parts]),
        np.concatenate([b.covariances for b in parts]),
        np.concatenate([b.residual_rms_m for b in parts]),
        np.concatenate([b.degenerate for b in parts]),
        np.concatenate([b.n_used for b in parts]),
        method,
    )


def _batch_core(
    A: FloatArray,
    R: FloatArray,
    W: FloatArray,
    valid: BoolArray,
    pri: FloatArray | None,
    method: str,
    iterations: int,
) -> BatchFix:
    d = A.shape[2]
    if method == "centroid":
        X, F, chi2, ok, W = _centroid_batch(A, R, W, valid, pri)
    else:
        X, ok = _linear_nd(A, R, W)
        if pri is not None:
            X = _flat_side(A, R, W, X, pri)
        if method == "linear":
            F, _, chi2 = _fisher_nd(A, R, W, X)
        else:
            X, F, chi2, ok2 = _gn_nd(A, R, W, X, iterations)
            ok &= ok2
            if method == "robust":
                X, F, chi2, W = _robust_batch(A, R, W, X, F, chi2, iterations)
    n_used = (W > 0).sum(-1)
    ok &= n_used >= d + 1
    return _finish_batch(A, R, W, X, F, chi2, ok, n_used, method)


def _flat_side(
    A: FloatArray, R: FloatArray, W: FloatArray, X: FloatArray, pri: FloatArray
) -> FloatArray:
    """Reflect linear seeds across the anchors' principal line when the prior is on the other
    side (batch twin resolution; 2-D only, where corridors happen)."""
    if A.shape[2] != 2:
        return X
    v = (W > 0).astype(np.float64)
    c = np.einsum("nk,nkd->nd", v, A) / np.maximum(v.sum(-1), 1.0)[:, None]
    C = (A - c[:, None]) * v[..., None]
    S = np.einsum("nki,nkj->nij", C, C)
    _, V = np.linalg.eigh(S)
    nrm = V[:, :, 0]
    side_x = np.einsum("nd,nd->n", X - c, nrm)
    side_p = np.einsum("nd,nd->n", pri - c, nrm)
    flip = side_x * side_p < 0
    return np.where(flip[:, None], X - 2.0 * side_x[:, None] * nrm, X)


def _centroid_batch(
    A: FloatArray, R: FloatArray, W: FloatArray, valid: BoolArray, pri: FloatArray | None
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray, FloatArray]:
    n, _, d = A.shape
    m = d + 1
    order = np.argsort(np.where(valid, R, np.inf), axis=1, kind="stable")[:, :m]
    An = np.take_along_axis(A, order[..., None], 1)
    Rn = np.take_along_axis(R, order, 1)
    use_prior = None
    if pri is not None:
        use_prior = np.ones(n, dtype=bool)
        # only flat rows take the corner nearest the prior
        C = An - An.mean(1, keepdims=True)
        lam = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", C, C))
        use_prior = np.sqrt(np.maximum(lam[:, 0], 0) / np.maximum(lam[:, -1], 1e-300)) < TWIN_RATIO
    X, ok = _centroid_nd(An, Rn, pri, use_prior)
    keep = np.zeros_like(W)
    np.put_along_axis(keep, order, 1.0, 1)
    Wc = W * keep
    F, _, chi2 = _fisher_nd(A, R, Wc, X)
    ok &= (Wc > 0).sum(-1) >= m
    return X, F, chi2, ok, Wc


def _robust_batch(
    A: FloatArray,
    R: FloatArray,
    W: FloatArray,
    X: FloatArray,
    F: FloatArray,
    chi2: FloatArray,
    iterations: int,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    d = A.shape[2]
    W = W.copy()
    q = np.array([0.0] + [_chi2_quantile(v) for v in range(1, A.shape[1] + 1)])
    for _ in range(A.shape[1] - d - 1):
        n_used = (W > 0).sum(-1)
        bad = (n_used > d + 1) & (chi2 > q[np.clip(n_used - d, 0, len(q) - 1)])
        rows = np.flatnonzero(bad)
        if rows.size == 0:
            break
        best_chi2 = chi2[rows].copy()
        best = (X[rows].copy(), F[rows].copy(), W[rows].copy())
        for j in range(A.shape[1]):
            Wj = W[rows].copy()
            live = Wj[:, j] > 0
            Wj[:, j] = 0.0
            Xj, Fj, cj, okj = _gn_nd(A[rows], R[rows], Wj, X[rows], iterations)
            longer = R[rows, j] > np.linalg.norm(Xj - A[rows, j], axis=-1)
            drop = chi2[rows] - cj > q[1]
            better = live & okj & longer & drop & (cj < best_chi2)
            best_chi2 = np.where(better, cj, best_chi2)
            best = (
                np.where(better[:, None], Xj, best[0]),
                np.where(better[:, None, None], Fj, best[1]),
                np.where(better[:, None], Wj, best[2]),
            )
        X[rows], F[rows], W[rows] = best
        chi2[rows] = best_chi2
    return X, F, chi2, W


def _finish_batch(
    A: FloatArray,
    R: FloatArray,
    W: FloatArray,
    X: FloatArray,
    F: FloatArray,
    chi2: FloatArray,
    ok: BoolArray,
    n_used: IntArray,
    method: str,
) -> BatchFix:
    d = A.shape[2]
    used = W > 0
    rmin = np.min(np.where(used, R, np.inf), axis=-1)
    rmin = np.where(n_used > 0, rmin, 1.0e3)
    smax = np.max(np.where(used, 1.0 / np.sqrt(np.where(used, W, 1.0)), 0.0), axis=-1)
    cap = (rmin + smax) ** 2 + 1e-12
    floor = 1.0 / cap
    if d == 2:
        f11, f12, f22 = F[:, 0, 0], F[:, 0, 1], F[:, 1, 1]
        mu_min = 0.5 * (f11 + f22) - np.hypot(0.5 * (f11 - f22), f12)
        thin = mu_min < floor
        det = np.where(thin, 1.0, f11 * f22 - f12 * f12)
        cov = _stack2(f22 / det, -f12 / det, f11 / det)
        if thin.any():  # eigen-decompose only the rows that need inflating
            mu, V = np.linalg.eigh(F[thin])
            lim = np.maximum(mu, floor[thin, None])
            cov[thin] = np.einsum("nij,nj,nkj->nik", V, 1.0 / lim, V)
    else:
        mu, V = np.linalg.eigh(F)
        thin = mu[:, 0] < floor
        cov = np.einsum("nij,nj,nkj->nik", V, 1.0 / np.maximum(mu, floor[:, None]), V)
    deg = ~ok | thin
    d2 = np.zeros(R.shape)
    for c in range(d):
        dc = X[:, c, None] - A[..., c]
        d2 += dc * dc
    res = np.where(used, R - np.sqrt(d2), 0.0)
    rms = np.sqrt(np.einsum("nk,nk->n", res, res) / np.maximum(n_used, 1))
    probe = rms + X.reshape(len(X), -1).sum(-1) + cov.reshape(len(X), -1).sum(-1)
    finite = np.isfinite(probe)
    bad = ~ok | ~finite
    if bad.any():
        cnt = np.maximum(used.sum(-1), 1)[:, None]
        centre = np.einsum("nk,nkd->nd", used.astype(np.float64), A) / cnt
        X = np.where(bad[:, None], centre, X)
        cov = np.where(bad[:, None, None], cap[:, None, None] * np.eye(d), cov)
        rms = np.where(finite, rms, 0.0)
    return BatchFix(X, cov, rms, deg | bad, n_used.astype(np.intp), method)


# --------------------------------------------------------------------------------------------
# Public: geometry helpers
# --------------------------------------------------------------------------------------------


def _unit_rows(anchors: npt.ArrayLike, position: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    A = np.asarray(anchors, dtype=np.float64)
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    if A.ndim != 2 or A.shape[1] != p.shape[0] or p.shape[0] not in (2, 3):
        raise GeometryError(f"anchors (k, d) and position (d,) disagree: {A.shape} vs {p.shape}")
    if not (np.isfinite(A).all() and np.isfinite(p).all()):
        raise GeometryError("anchors and position must be finite")
    D = p - A
    dist = np.linalg.norm(D, axis=1)
    if (dist < COINCIDENT_M).any():
        i = int(np.argmin(dist))
        raise GeometryError(f"position coincides with anchor {i}: range direction undefined")
    return D / dist[:, None], A


def crlb(anchors: npt.ArrayLike, position: npt.ArrayLike, sigmas: npt.ArrayLike) -> FloatArray:
    """Cramér–Rao bound (HᵀR⁻¹H)⁻¹ (d, d) m² at ``position`` (spec §6.2); raises
    :class:`GeometryError` when the Fisher information is singular (collinear geometry)."""
    U, A = _unit_rows(anchors, position)
    s = np.broadcast_to(np.asarray(sigmas, dtype=np.float64), (A.shape[0],))
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise GeometryError("sigmas must be finite and > 0")
    F = (U / (s * s)[:, None]).T @ U
    mu = np.linalg.eigvalsh(F)
    if mu[0] <= 1e-12 * mu[-1]:
        raise GeometryError(
            "Fisher information is singular: the anchors are collinear with the point"
        )
    return cast(FloatArray, np.linalg.inv(F))


def gdop(anchors: npt.ArrayLike, position: npt.ArrayLike) -> float:
    """Geometric dilution of precision √tr((HᵀH)⁻¹); inf for a singular geometry."""
    try:
        return math.sqrt(float(np.trace(crlb(anchors, position, 1.0))))
    except GeometryError:
        return math.inf


def select_anchors(
    position: npt.ArrayLike,
    candidates: npt.ArrayLike,
    k: int = 3,
    *,
    prefer: Literal["nearest", "gdop"] = "nearest",
    pool: int | None = None,
) -> IntArray:
    """Indices of the k nearest usable anchors to ``position`` (paper §III-D, O(N log N)).

    ``candidates`` (N, d) with NaN rows for robots whose position is unknown; rows that are not
    finite, or coincide with a nearer candidate, are not usable. ``prefer="gdop"`` picks, among
    the ``pool`` (default k + 3) nearest, the k whose GDOP at ``position`` is lowest. Returns
    indices sorted by distance; fewer than k when fewer are usable.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    C = np.asarray(candidates, dtype=np.float64)
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    if C.size == 0:
        return np.zeros(0, dtype=np.intp)
    if C.ndim != 2 or C.shape[1] != p.shape[0]:
        raise GeometryError(f"candidates (N, d) and position (d,) disagree: {C.shape} vs {p.shape}")
    if not np.isfinite(p).all():
        raise GeometryError(f"position must be finite, got {p}")
    ok: BoolArray = np.asarray(np.isfinite(C).all(axis=1))
    dist = np.where(ok, np.linalg.norm(np.where(ok[:, None], C, 0.0) - p, axis=1), np.inf)
    order = np.argsort(dist, kind="stable")
    size = k if prefer == "nearest" else max(k, pool if pool is not None else k + 3)
    chosen: list[int] = []
    for i in order.tolist():
        if not ok[i]:
            break
        if all(math.dist(C[i].tolist(), C[j].tolist()) >= COINCIDENT_M for j in chosen):
            chosen.append(i)
            if len(chosen) == size:
                break
    if prefer == "nearest" or len(chosen) <= k:
        return np.asarray(chosen[:k], dtype=np.intp)
    if prefer != "gdop":
        raise ValueError(f"prefer must be 'nearest' or 'gdop', got {prefer!r}")
    best = min(
        itertools.combinations(chosen, k),
        key=lambda combo: (gdop(C[list(combo)], p), sum(dist[list(combo)])),
    )
    return np.asarray(sorted(best, key=lambda i: dist[i]), dtype=np.intp)


def average_ranges(samples_m: npt.ArrayLike, trim: float = 0.1) -> tuple[float, float]:
    """Trimmed mean and robust spread of one UWBRange burst (paper: 10 samples per call).

    ``trim`` is the fraction cut from each end. The spread is 1.4826 × MAD (a normal-consistent
    standard deviation); when over half the samples are equal (0.01 m quantisation) the MAD is
    zero, and the trimmed samples' standard deviation is used instead. Non-finite samples are
    ignored; none left raises :class:`GeometryError`.
    """
    if not (0.0 <= trim < 0.5):
        raise ValueError(f"trim must be in [0, 0.5), got {trim}")
    xs = sorted(
        float(x) for x in np.asarray(samples_m, dtype=np.float64).reshape(-1) if math.isfinite(x)
    )
    n = len(xs)
    if n == 0:
        raise GeometryError("average_ranges: no finite samples")
    cut = int(trim * n)
    kept = xs[cut : n - cut]
    mean = math.fsum(kept) / len(kept)
    med = _median_sorted(xs)
    mad = _median_sorted(sorted(abs(x - med) for x in xs))
    spread = 1.4826 * mad
    if spread == 0.0 and len(kept) > 1:
        spread = math.sqrt(math.fsum((x - mean) ** 2 for x in kept) / (len(kept) - 1))
    return mean, spread


def _median_sorted(xs: list[float]) -> float:
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


# --------------------------------------------------------------------------------------------
# Public: initialization (paper §III-A)
# --------------------------------------------------------------------------------------------


def _symmetric_ranges(pairwise_ranges: npt.ArrayLike) -> FloatArray:
    D = np.array(pairwise_ranges, dtype=np.float64)
    if D.ndim != 2 or D.shape[0] != D.shape[1]:
        raise GeometryError(f"pairwise_ranges must be square (n, n), got {D.shape}")
    D[~np.isfinite(D)] = np.nan
    np.fill_diagonal(D, np.nan)  # self-ranges carry no information
    if (D < 0).any():
        i, j = np.argwhere(D < 0)[0]
        raise GeometryError(f"pairwise range ({i}, {j}) is negative: {D[i, j]}")
    both = np.stack((D, D.T))
    cnt = np.isfinite(both).sum(0)
    S = np.where(cnt > 0, np.nansum(both, 0) / np.maximum(cnt, 1), np.nan)
    np.fill_diagonal(S, np.nan)
    return S


def initial_frame(pairwise_ranges: npt.ArrayLike, *, refine: bool = True) -> FloatArray:
    """Team-frame positions (n, 2) from inter-robot ranges (paper §III-A).

    ``pairwise_ranges`` (n, n) m, NaN where unmeasured; D[i, j] and D[j, i] are averaged. Robot 0
    is the origin, robot 1 lies on +y, robot 2 has x > 0; the others are trilaterated from the
    robots placed so far (in index order, deferring any with fewer than 3 placed neighbours).
    With ``refine``, all positions are then fitted to every measured pair by least squares with
    the gauge (robot 0's position, robot 1's x) held fixed.
    """
    D = _symmetric_ranges(pairwise_ranges)
    n = D.shape[0]
    if n < 2:
        raise GeometryError(f"initial_frame needs >= 2 robots, got {n}")
    d01 = D[0, 1]
    if not (np.isfinite(d01) and d01 > COINCIDENT_M):
        raise GeometryError(
            "range between robots 0 and 1 is missing or zero: the y axis is undefined"
        )
    P = np.full((n, 2), np.nan)
    P[0] = 0.0
    P[1] = (0.0, d01)
    if n >= 3:
        d02, d12 = D[0, 2], D[1, 2]
        if not (np.isfinite(d02) and np.isfinite(d12)):
            raise GeometryError("robot 2 needs ranges to robots 0 and 1 to fix the x axis")
        y2 = (d01 * d01 + d02 * d02 - d12 * d12) / (2.0 * d01)
        x2 = math.sqrt(max(d02 * d02 - y2 * y2, 0.0))
        if x2 < 1e-3 * d01:
            raise GeometryError(
                "robots 0, 1 and 2 are collinear: the sign of the x axis is undefined"
            )
        P[2] = (x2, y2)
    pending = list(range(3, n))
    while pending:
        progress = False
        for i in list(pending):
            nb = [j for j in range(n) if np.isfinite(P[j, 0]) and np.isfinite(D[i, j])]
            if len(nb) < 3:
                continue
            fix = trilaterate(P[nb], D[i, nb], method="wls")
            P[i] = fix.position
            pending.remove(i)
            progress = True
        if not progress:
            raise GeometryError(f"robots {pending} have fewer than 3 ranges to placed robots")
    if refine and n >= 3:
        P = _refine_frame(P, D)
    return P


def _refine_frame(P0: FloatArray, D: FloatArray) -> FloatArray:
    from scipy.optimize import least_squares  # lazy: only initialization needs scipy

    n = P0.shape[0]
    ii, jj = np.nonzero(np.triu(np.isfinite(D), 1))
    meas = D[ii, jj]
    if meas.size < 2 * n - 3:
        return P0

    def unpack(z: FloatArray) -> FloatArray:
        P = np.zeros((n, 2))
        P[1, 1] = z[0]
        P[2:] = z[1:].reshape(-1, 2)
        return P

    def resid(z: FloatArray) -> FloatArray:
        P = unpack(z)
        return cast(FloatArray, np.linalg.norm(P[ii] - P[jj], axis=1) - meas)

    def jac(z: FloatArray) -> FloatArray:
        P = unpack(z)
        Dv = P[ii] - P[jj]
        u = Dv / np.maximum(np.linalg.norm(Dv, axis=1), 1e-12)[:, None]
        J = np.zeros((meas.size, 2 * n))
        rows = np.arange(meas.size)
        J[rows, 2 * ii] = u[:, 0]
        J[rows, 2 * ii + 1] = u[:, 1]
        J[rows, 2 * jj] -= u[:, 0]
        J[rows, 2 * jj + 1] -= u[:, 1]
        return J[:, 3:]

    z0 = np.concatenate(([P0[1, 1]], P0[2:].reshape(-1)))
    out = least_squares(resid, z0, jac=jac, method="trf", x_scale="jac")
    P = unpack(out.x)
    if P[2, 0] < 0:  # the refinement may not cross the gauge: keep robot 2 at x > 0
        P[:, 0] = -P[:, 0]
    return P


def heading_from_motion(
    p0: npt.ArrayLike, p1: npt.ArrayLike, *, min_distance_m: float = 0.05
) -> float:
    """Heading (rad, team frame) of a known forward move from fix ``p0`` to fix ``p1``
    (paper §III-A: "move a known distance in its local forward direction and then trilaterate")."""
    a = np.asarray(p0, dtype=np.float64).reshape(-1)
    b = np.asarray(p1, dtype=np.float64).reshape(-1)
    if (
        a.shape[0] < 2
        or b.shape[0] < 2
        or not (np.isfinite(a[:2]).all() and np.isfinite(b[:2]).all())
    ):
        raise GeometryError(f"heading_from_motion needs two finite positions, got {a} and {b}")
    dx, dy = float(b[0] - a[0]), float(b[1] - a[1])
    if math.hypot(dx, dy) < min_distance_m:
        raise GeometryError(
            f"moved {math.hypot(dx, dy):.3f} m < {min_distance_m} m: heading is not observable"
        )
    return math.atan2(dy, dx)


class RangeBias:
    """Range-offset auto-calibration from known positions (paper §III-A).

    Feed measured ranges with the true distances (``add``, or ``add_known_positions`` with an
    initial range matrix), call ``fit``, then ``correct`` later ranges: r − b. ``mode``:
    ``pair`` a median offset per unordered pair, falling back to the radio model and then the
    global median for pairs never seen; ``radio`` b_ij = b_i + b_j by least squares over the
    pair medians (antenna delays add); ``global`` one median offset.
    """

    def __init__(self, mode: Literal["pair", "radio", "global"] = "pair") -> None:
        if mode not in ("pair", "radio", "global"):
            raise ConfigError(f"RangeBias mode must be 'pair', 'radio' or 'global', got {mode!r}")
        self.mode = mode
        self._errors: dict[tuple[int, int], list[FloatArray]] = {}
        self._pair: dict[tuple[int, int], float] = {}
        self._radio: dict[int, float] = {}
        self._global = 0.0
        self.n_samples = 0

    @staticmethod
    def _key(a: int, b: int) -> tuple[int, int]:
        if a == b:
            raise GeometryError(f"a range needs two radios, got {a} twice")
        return (a, b) if a < b else (b, a)

    def add(self, id_a: int, id_b: int, measured_m: npt.ArrayLike, true_m: npt.ArrayLike) -> None:
        """Add samples of one pair; non-finite samples are skipped."""
        m = np.asarray(measured_m, dtype=np.float64).reshape(-1)
        t = np.broadcast_to(np.asarray(true_m, dtype=np.float64), m.shape)
        e = m - t
        e = e[np.isfinite(e)]
        if e.size:
            self._errors.setdefault(self._key(id_a, id_b), []).append(e)
            self.n_samples += int(e.size)

    def add_known_positions(
        self, ids: Sequence[int], positions: npt.ArrayLike, pairwise_ranges: npt.ArrayLike
    ) -> None:
        """Add one range matrix (n, n) measured between robots ``ids`` at known ``positions``."""
        P = np.asarray(positions, dtype=np.float64)
        D = np.asarray(pairwise_ranges, dtype=np.float64)
        n = len(ids)
        if P.shape[0] != n or D.shape != (n, n):
            raise GeometryError(f"ids ({n}), positions {P.shape} and ranges {D.shape} disagree")
        for i in range(n):
            for j in range(n):
                if i != j:
                    self.add(ids[i], ids[j], D[i, j], float(np.linalg.norm(P[i] - P[j])))

    def fit(self) -> None:
        if not self._errors:
            raise GeometryError("RangeBias.fit: no samples")
        med = {key: float(np.median(np.concatenate(v))) for key, v in self._errors.items()}
        cnt = {key: sum(x.size for x in v) for key, v in self._errors.items()}
        self._global = float(
            np.median(np.concatenate([np.concatenate(v) for v in self._errors.values()]))
        )
        self._pair = med
        ids = sorted({i for key in med for i in key})
        col = {rid: c for c, rid in enumerate(ids)}
        M = np.zeros((len(med), len(ids)))
        y = np.zeros(len(med))
        for row, (key, b) in enumerate(med.items()):
            wt = math.sqrt(cnt[key])
            M[row, col[key[0]]] = M[row, col[key[1]]] = wt
            y[row] = wt * b
        sol = np.linalg.lstsq(M, y, rcond=None)[0]  # min-norm where the pair graph is bipartite
        self._radio = {rid: float(sol[col[rid]]) for rid in ids}

    def bias(self, id_a: int, id_b: int) -> float:
        key = self._key(id_a, id_b)
        if self.mode == "pair" and key in self._pair:
            return self._pair[key]
        if self.mode in ("pair", "radio") and id_a in self._radio and id_b in self._radio:
            return self._radio[id_a] + self._radio[id_b]
        return self._global

    def correct(self, id_a: int, id_b: int, range_m: npt.ArrayLike) -> FloatArray:
        """Bias-corrected ranges (same shape), clamped at 0."""
        r = np.asarray(range_m, dtype=np.float64)
        return cast(FloatArray, np.maximum(r - self.bias(id_a, id_b), 0.0))

    def correct_many(
        self, own_id: int, peer_ids: Sequence[int], ranges_m: npt.ArrayLike
    ) -> FloatArray:
        r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
        if r.shape[0] != len(peer_ids):
            raise GeometryError(f"{len(peer_ids)} peers but {r.shape[0]} ranges")
        b = np.array([self.bias(own_id, p) for p in peer_ids])
        return cast(FloatArray, np.maximum(r - b, 0.0))


def odom_displacement(
    q0: tuple[float, float, float], q1: tuple[float, float, float], theta_rad: float
) -> tuple[float, float]:
    """The displacement from odometry pose ``q0`` to ``q1`` (own odometry frame), rotated into
    the team frame of a robot whose team-frame heading at ``q1`` is ``theta_rad``."""
    rot = theta_rad - q1[2]
    c, s = math.cos(rot), math.sin(rot)
    ddx, ddy = q1[0] - q0[0], q1[1] - q0[1]
    return c * ddx - s * ddy, s * ddx + c * ddy


def odometry_increment(
    odom_from: Sequence[float], odom_to: Sequence[float]
) -> tuple[float, float, float]:
    """The SE(2) motion from odometry pose ``odom_from`` to ``odom_to``, in the frame of the
    first (the ``RangesMsg.odom_increment`` convention)."""
    c, s = math.cos(odom_from[2]), math.sin(odom_from[2])
    dx, dy = odom_to[0] - odom_from[0], odom_to[1] - odom_from[1]
    return (c * dx + s * dy, -s * dx + c * dy, _wrap(odom_to[2] - odom_from[2]))


def interpolate_pose(
    p0: tuple[float, float, float], p1: tuple[float, float, float], a: float
) -> tuple[float, float, float]:
    """The pose a fraction ``a`` of the way from ``p0`` to ``p1``, turning the short way."""
    dth = math.atan2(math.sin(p1[2] - p0[2]), math.cos(p1[2] - p0[2]))
    return (p0[0] + a * (p1[0] - p0[0]), p0[1] + a * (p1[1] - p0[1]), p0[2] + a * dth)


class PoseHistory:
    """Timestamped poses, interpolated on demand: the agent's estimates for its LiDAR scans (the
    paper's sync timeout), its raw odometry for ranges taken while moving, and a neighbour's
    reports; the leapfrog harness and the evaluation use it the same way."""

    def __init__(self, maxlen: int = 256) -> None:
        self._t: deque[float] = deque(maxlen=maxlen)
        self._p: deque[tuple[float, float, float]] = deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self._t)

    def append(self, t_s: float, pose: tuple[float, float, float]) -> None:
        """Add ``pose`` at ``t_s``; an older one is ignored, one at the same instant replaces
        the last (a reset or a fix after the prediction it corrects)."""
        if self._t and t_s <= self._t[-1]:
            if t_s == self._t[-1]:
                self._p[-1] = pose
            return
        self._t.append(t_s)
        self._p.append(pose)

    def at(self, t_s: float, tolerance_s: float) -> tuple[float, float, float] | None:
        """The pose at ``t_s``, interpolated between neighbours no further than ``tolerance_s``."""
        if not self._t:
            return None
        ts = self._t  # bisect indexes the deque in place: no copy per lookup
        i = bisect.bisect_left(ts, t_s)
        if i < len(ts) and ts[i] == t_s:
            return self._p[i]
        before = i - 1 if i > 0 else None
        after = i if i < len(ts) else None
        if before is not None and after is not None:
            t0, t1 = ts[before], ts[after]
            if t_s - t0 <= tolerance_s and t1 - t_s <= tolerance_s:
                return interpolate_pose(self._p[before], self._p[after], (t_s - t0) / (t1 - t0))
        best = min((j for j in (before, after) if j is not None), key=lambda j: abs(ts[j] - t_s))
        return self._p[best] if abs(ts[best] - t_s) <= tolerance_s else None


class OdometryLatch:
    """Successive raw odometry poses as increments, for a filter's ``predict``.

    :meth:`step` gives (dx_m, dy_m, dtheta_rad, dt_s) since the previous pose, in the previous
    pose's frame; None for the first pose (it latches), one older than the last (skipped,
    counted in ``counters["odom_stale"]``), a non-finite one (counted in
    ``counters["odom_rejected"]``) or a jump beyond ``max_step_m`` (a wheel-odometry reset or
    glitch: counted in ``counters["odom_jumps"]`` and relatched)."""

    def __init__(self, max_step_m: float) -> None:
        self.max_step_m = max_step_m
        self.pose: tuple[float, float, float] | None = None
        self._t: float | None = None

    @property
    def stamp_s(self) -> float | None:
        """The instant of the last reading taken (None before the first)."""
        return self._t

    def step(
        self, odom: Sequence[float], stamp_s: float, counters: dict[str, int]
    ) -> tuple[float, float, float, float] | None:
        o = tuple(float(v) for v in odom)
        if len(o) != 3 or not all(math.isfinite(v) for v in o) or not math.isfinite(stamp_s):
            counters["odom_rejected"] += 1
            return None
        prev, prev_t = self.pose, self._t
        if prev_t is not None and stamp_s < prev_t:
            # read before the last one taken (two readers interleaved), or a clock stepped back
            counters["odom_stale"] += 1
            return None
        self.pose, self._t = (o[0], o[1], o[2]), float(stamp_s)
        if prev is None or prev_t is None:
            return None
        dxr, dyr, dth = odometry_increment(prev, o)
        dist = math.hypot(dxr, dyr)
        if dist > self.max_step_m:
            counters["odom_jumps"] += 1
            log.warning("odometry jumped %.2f m in one step; relatched", dist)
            return None
        return dxr, dyr, dth, max(float(stamp_s) - prev_t, 0.0)


def burst_sigma(spread_m: float, n: int, sigma_m: float = DEFAULT_SIGMA_M) -> float:
    """The standard error of a burst's mean range: the larger of the samples' spread and the
    radio's own per-sample σ, over √n.

    The spread of 10 samples is itself uncertain (±24 % at 1σ), and weighting each burst by
    it alone trusts the lucky tight bursts too much: in the leapfrog benchmark that alone
    put the team filter's NEES at 7 instead of ~2, and its error up 4×. The floor is the
    radio's σ; a wider spread (multipath, a moving target) still widens it.
    """
    return max(float(spread_m), float(sigma_m)) / math.sqrt(max(int(n), 1))


def anchor_at_instant(
    anchor_xy: tuple[float, float],
    self_disp_xy: tuple[float, float],
    anchor_disp_xy: tuple[float, float] = (0.0, 0.0),
) -> tuple[float, float]:
    """A range measured at t0 as a range at t1, exactly: to a virtual anchor.

    r(t0) = ‖p(t0) − a(t0)‖ with p(t0) = p(t1) − Δp and a(t0) = a(t1) − Δa, so r(t0) is the
    range from p(t1) to a(t1) + Δp − Δa. Moving the anchor instead of correcting the range to
    first order (r + u·Δ) keeps the curvature: the first-order form is short by |Δ⊥|²/2r, a
    4.5 cm bias at 0.3 m of sideways motion 1 m from the anchor, ~10σ of a 10-sample mean.
    """
    return (
        anchor_xy[0] + self_disp_xy[0] - anchor_disp_xy[0],
        anchor_xy[1] + self_disp_xy[1] - anchor_disp_xy[1],
    )


# --------------------------------------------------------------------------------------------
# Public: Localizer
# --------------------------------------------------------------------------------------------


HeadingSource = Literal["imu", "wheels"]
HEADING_SOURCES: tuple[str, ...] = get_args(HeadingSource)


@dataclass(frozen=True, slots=True)
class OdomNoise:
    """Noise of the motion model: wheel odometry plus the yaw-rate sensor.

    ``heading`` is where the odometry's heading comes from: ``imu`` (the TurtleBot3 default,
    ``use_imu: true``, hardware spec §3.6: the gyro's yaw, which the wheel scale error does not
    touch) or ``wheels`` (the wheel-speed difference over the separation, which it scales).

    Random-walk terms, growing with what was driven: translation variance per metre along and
    across the track, heading variance per radian turned and per metre driven, and the yaw-rate
    white-noise density ``gyro_noise_radps`` (rad/s/√Hz) over time. The defaults are the Burger
    with IMU yaw: the wheel-travel variance σ² = 1e-5 m² per metre per wheel (along σ²/2), the
    MPU-9250's rate noise density 0.01 °/s/√Hz, and 0.3 % gyro scale error per radian turned.
    :meth:`wheels` gives the wheel-heading model (turn σ²/sep, drift 2σ²/sep², sep 0.16 m).

    Systematic terms, estimated as states by the fusing estimator (``ekf``): ``scale_sigma``
    the wheel-radius scale error (1σ, relative) and ``gyro_bias_sigma_radps`` the initial yaw
    rate bias (1σ); ``bias_walk_radps`` the bias random walk (rad/s/√s). The bias is measured
    against the rate noise while the robot stands still: a robot whose wheels did not turn and
    whose odometry heading moved slower than ``zupt_max_radps`` is standing still.
    """

    along_var_per_m: float = 5e-6
    across_var_per_m: float = 1e-6
    turn_var_per_rad: float = 1e-5
    drift_var_per_m: float = 0.0
    scale_sigma: float = 0.01
    gyro_bias_sigma_radps: float = 0.003
    gyro_noise_radps: float = 1.7e-4
    bias_walk_radps: float = 1e-5
    zupt_max_radps: float = 0.01
    heading: HeadingSource = "imu"

    def __post_init__(self) -> None:
        if self.heading not in HEADING_SOURCES:
            raise ConfigError(
                f"OdomNoise.heading must be one of {HEADING_SOURCES}, got {self.heading!r}"
            )
        for name in self.__slots__:
            if name == "heading":
                continue
            v = getattr(self, name)
            if not (isinstance(v, float | int) and math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"OdomNoise.{name} must be finite and >= 0, got {v}")

    @classmethod
    def wheels(
        cls, wheel_var_m2_per_m: float = 1e-5, separation_m: float = 0.16, **kw: float
    ) -> OdomNoise:
        """Heading from the wheels: per-wheel travel variance σ² per metre (the simulator's
        ``odom_noise_var_m2``) gives along σ²/2, turn σ²/sep, drift 2σ²/sep² (1.6 °/√m at
        the Burger's 1e-5)."""
        v = wheel_var_m2_per_m
        base: dict[str, float] = {
            "along_var_per_m": v / 2,
            "turn_var_per_rad": v / separation_m,
            "drift_var_per_m": 2 * v / separation_m**2,
            "gyro_noise_radps": 0.0,
        }
        base.update(kw)
        return cls(heading="wheels", **base)


@dataclass(frozen=True, eq=False, slots=True)
class PoseEstimate:
    """Pose (x_m, y_m, theta_rad) in the team frame, its (3, 3) covariance and what drove it."""

    x_m: float
    y_m: float
    theta_rad: float
    covariance: FloatArray
    source: PoseSource
    stamp_s: float
    n_anchors: int

    @property
    def xy(self) -> FloatArray:
        return np.array([self.x_m, self.y_m])


def _counters() -> dict[str, int]:
    return dict.fromkeys(
        (
            "predictions",
            "odom_rejected",
            "odom_stale",
            "odom_jumps",
            "updates",
            "fixes",
            "fallbacks",
            "rejected_ranges",
            "gated_ranges",
            "degenerate",
            "partial_updates",
            "resets",
            "heading_corrections",
            "heading_rejected",
            "zupts",
        ),
        0,
    )


@dataclass(slots=True)
class _HeadingRef:
    xy: tuple[float, float]
    var_xy: float
    odom: tuple[float, float, float]


def motion_step(
    x5: FloatArray, dxr: float, dyr: float, dth: float, dt: float, noise: OdomNoise
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One odometry increment applied to the fusing state (x, y, θ, b, k): the new state and
    the (5, 5) Jacobian F and process noise Q of x' = f(x) + w.

    (dxr, dyr, dθ) is the increment in the previous odometry frame over ``dt``. With g =
    1/(1 + k): p += g R(θ + δ) (dx, dy); θ += g_h (dθ − b dt), where g_h = g when the heading
    comes from the wheels (the scale error scales their difference too) and 1 for an IMU.

    (dx, dy) is the chord in the previous pose's frame, so it turns with the previous heading
    θ, not the step's mid heading: the chord of a turning step already points half the turn
    off the robot's axis. δ = (g_h (dθ − b dt) − dθ)/2 is what the odometry's own mid-step
    heading got wrong (the bias, a scaled wheel turn), zero for an exact gyro. Turning the
    chord by θ + dθ/2 instead put every step of a turning robot off its path by half its turn:
    at 0.05 rad/s and 0.2 m/s, 4 cm in a minute at 2 Hz steps (``tests/test_replica.py``).
    """
    n = noise
    x = x5.copy()
    b, kk = float(x[3]), float(x[4])
    g = 1.0 / (1.0 + kk)
    wheels = n.heading == "wheels"
    gh = g if wheels else 1.0
    dtt = dth - b * dt
    th_chord = float(x[2]) + 0.5 * (gh * dtt - dth)
    th_mid = float(x[2]) + 0.5 * gh * dtt  # the step's mid heading, for the noise's axes
    c, s_ = math.cos(th_chord), math.sin(th_chord)
    tx, ty = c * dxr - s_ * dyr, s_ * dxr + c * dyr  # odometry displacement, team frame
    x[0] += g * tx
    x[1] += g * ty
    x[2] = wrap_angle(float(x[2]) + gh * dtt)
    F = np.eye(_NX)
    F[0, 2], F[1, 2] = -g * ty, g * tx
    # the chord's turn δ depends on the bias (and, for wheel heading, the scale) too
    dd_b = -0.5 * gh * dt
    dd_k = -0.5 * g * g * dtt if wheels else 0.0
    F[0, 3], F[1, 3] = -g * ty * dd_b, g * tx * dd_b
    F[0, 4] = -g * g * tx - g * ty * dd_k
    F[1, 4] = -g * g * ty + g * tx * dd_k
    F[2, 3] = -gh * dt
    F[2, 4] = -g * g * dtt if wheels else 0.0
    dist = math.hypot(dxr, dyr)
    along = n.along_var_per_m * dist
    across = n.across_var_per_m * dist
    cm, sm = math.cos(th_mid), math.sin(th_mid)  # the chord's direction: along and across
    cc, ss, cs = cm * cm, sm * sm, cm * sm
    Q = np.zeros((_NX, _NX))
    # (along, across) rotated into the team frame: R diag(along, across) Rᵀ
    Q[0, 0] = along * cc + across * ss
    Q[1, 1] = along * ss + across * cc
    Q[0, 1] = Q[1, 0] = (along - across) * cs
    Q[2, 2] = n.turn_var_per_rad * abs(dth) + n.drift_var_per_m * dist + n.gyro_noise_radps**2 * dt
    Q[3, 3] = n.bias_walk_radps**2 * dt
    return x, F, Q


_NX = 5
"""Fusing state: x_m, y_m, theta_rad, yaw-rate bias b (rad/s), wheel scale error k
(odometry distance = (1 + k) × true distance)."""

_ITERATIONS = 3


class _Fusion:
    """The fusing estimator's filter: an iterated EKF on (x, y, θ, b, k), optionally with split
    covariance intersection.

    Motion model (one odometry increment (dx, dy, dθ) in the previous odometry frame, over dt):
    g = 1/(1 + k); p += g R(θ_mid) (dx, dy); θ += g (dθ − b dt). Standing still (no wheel
    travel) the increment measures the bias instead (a zero-velocity update): dθ/dt = b + w.

    Ranges (spec §6.2 model, r_i = ‖p − a_i‖ + n_i) are fused with each anchor's covariance
    C_i (the neighbour's published one) in the range variance. An anchor's estimate came from
    other robots, and in the end partly from this one: their errors are correlated in ways no
    single robot can track, and treating them as independent makes every robot overconfident
    while the whole team drifts. So the covariance is split, P = P_d + P_i, into a part that
    may be correlated with the anchors (P_d: everything that came from ranges) and a part that
    is not (P_i: the initial pose, odometry and UWB noise), and each round is fused by split
    covariance intersection (Julier & Uhlmann 2001; Li & Nashashibi, "Cooperative multi-vehicle
    localization using split covariance intersection filter", IEEE ITS Magazine 2013):
    prior P_d/ω + P_i against ranges with variance u_iᵀC_iu_i/(1 − ω) + σ_i², the ω that
    minimises the position variance taken from a small grid. That is consistent whatever the
    correlation, but it discards information: in the leapfrog benchmark it lowered the NEES by
    ~30x and raised the error ~2x, so it is an option (``intersect=True``); the default adds
    u_iᵀC_iu_i to each range's variance and treats the anchors as independent.
    """

    def __init__(self, noise: OdomNoise, intersect: bool = False) -> None:
        self.noise = noise
        self.intersect = intersect
        self.x = np.zeros(_NX)
        self.P = np.zeros((_NX, _NX))
        self.P[3, 3] = noise.gyro_bias_sigma_radps**2
        self.P[4, 4] = noise.scale_sigma**2
        self.Pi = self.P.copy()

    def set_pose(self, x3: FloatArray, P3: FloatArray, independent: bool = True) -> None:
        """New pose and covariance; the bias and scale estimates are kept, uncorrelated."""
        self.x[:3] = x3
        for M in (self.P, self.Pi):
            M[:3, 3:] = 0.0
            M[3:, :3] = 0.0
        self.P[:3, :3] = P3
        self.Pi[:3, :3] = P3 if independent else 0.0
        self.Pi[3:, 3:] = np.minimum(self.Pi[3:, 3:], self.P[3:, 3:])

    def predict(self, dxr: float, dyr: float, dth: float, dt: float) -> bool:
        """One odometry increment; True when it was a zero-velocity (bias) update."""
        n = self.noise
        x, P = self.x, self.P
        dist = math.hypot(dxr, dyr)
        walk = n.bias_walk_radps**2 * dt
        if dist < 1e-9 and dt > 0.0 and abs(dth) <= n.zupt_max_radps * dt:
            P[3, 3] += walk
            self.Pi[3, 3] += walk
            r_var = max(n.gyro_noise_radps, 1e-9) ** 2 / dt
            s = P[3, 3] + r_var
            k = P[:, 3] / s
            x += k * (dth / dt - x[3])
            x[2] = _wrap(float(x[2]))
            self.P = P - np.outer(k, P[3])
            if self.intersect:
                # Joseph form on the independent part: (I − k e₃ᵀ) P_i (I − k e₃ᵀ)ᵀ + k r kᵀ
                J = np.eye(_NX)
                J[:, 3] -= k
                self.Pi = J @ self.Pi @ J.T + r_var * np.outer(k, k)
            return True
        x5, F, Q = motion_step(x, dxr, dyr, dth, dt, n)
        self.x = x5
        out = []
        for M in (P, self.Pi) if self.intersect else (P,):
            out.append(F @ M @ F.T + Q)
        self.P = out[0]
        if self.intersect:
            self.Pi = out[1]
        return False

    def innovations(
        self, A: FloatArray, r: FloatArray, s2: FloatArray, Ca: FloatArray
    ) -> FloatArray:
        """Normalised innovation squared of each range at the prediction (χ²(1) if LOS)."""
        U, dist = _units(self.x, A)
        s_ii = (
            np.einsum("ki,ij,kj->k", U, self.P[:2, :2], U)
            + np.einsum("ki,kij,kj->k", U, Ca, U)
            + s2
        )
        return cast(FloatArray, (r - dist) ** 2 / s_ii)

    def update(self, A: FloatArray, r: FloatArray, s2: FloatArray, Ca: FloatArray) -> bool:
        """Fuse ranges r (m,) to anchors A (m, 2) with noise variances s2 (m,) and anchor
        covariances Ca (m, 2, 2); False (state untouched) if the result is not finite."""
        x0 = self.x.copy()
        U, _ = _units(x0, A)
        ca = np.einsum("ki,kij,kj->k", U, Ca, U)  # anchor variance along each range
        if self.intersect:
            Pd = self.P - self.Pi
            # ω: position-variance trace of the one-step update over a grid (convex in ω)
            best_w, best_tr = 0.5, math.inf
            for w in _OMEGAS:
                Pw = Pd[:2, :2] / w + self.Pi[:2, :2]
                info = np.linalg.inv(Pw) + (U.T / (ca / (1.0 - w) + s2)) @ U
                tr = float(np.trace(np.linalg.inv(info)))
                if tr < best_tr:
                    best_w, best_tr = w, tr
            Pp = Pd / best_w + self.Pi
            Rv = ca / (1.0 - best_w) + s2
        else:
            Pp, Rv = self.P, ca + s2
        m = r.shape[0]
        Hx = np.zeros((m, _NX))
        K = np.zeros((_NX, m))
        x = x0.copy()
        for _ in range(_ITERATIONS):  # iterated EKF: relinearise at the updated mean
            U, dist = _units(x, A)
            Hx[:, :2] = U
            PH = Pp @ Hx.T
            S = Hx @ PH
            S[np.diag_indices(m)] += Rv
            K = cast(FloatArray, np.linalg.solve(S, PH.T).T)
            x_new = x0 + K @ (r - dist - Hx @ (x0 - x))
            # relinearise only after a large step: δ at range r moves the linearisation error by
            # ~δ²/2r, under 2 mm for 5 cm at 1 m
            done = float(np.hypot(*(x_new[:2] - x[:2]))) < 0.05
            x = x_new
            if done:
                break
        IKH = np.eye(_NX) - K @ Hx
        P = IKH @ Pp @ IKH.T + (K * Rv) @ K.T  # Joseph form keeps P symmetric PSD
        if not (np.isfinite(x).all() and np.isfinite(P).all()):
            return False
        if self.intersect:
            Pi = IKH @ self.Pi @ IKH.T + (K * s2) @ K.T
            self.Pi = 0.5 * (Pi + Pi.T)
        self.x, self.P = x, 0.5 * (P + P.T)
        self.x[2] = _wrap(float(x[2]))
        return True


_OMEGAS = (0.15, 0.3, 0.45, 0.6, 0.75, 0.9)


def _units(x: FloatArray, A: FloatArray) -> tuple[FloatArray, FloatArray]:
    D = x[:2] - A
    dist = np.maximum(np.hypot(D[:, 0], D[:, 1]), 1e-9)
    return D / dist[:, None], dist


class Localizer:
    """Pose of one robot: odometry dead-reckoning fused with range fixes (paper §III-B).

    ``estimator``: ``paper`` the centroid trilateration of the 3 nearest anchors each update,
    odometry in between (the paper's reference); ``fix`` the same with ``method`` fixes (``wls``
    or ``robust``) from all anchors; ``ekf`` (default) the fusing estimator: an iterated
    EKF (:class:`_Fusion`) on (x, y, θ, gyro bias, wheel scale) that takes
    the odometry increments with their covariance as the motion model, the raw ranges as
    measurements with each anchor's own covariance propagated into them, estimates the gyro
    bias whenever the robot stands still, gates NLOS ranges on their innovation (χ²) and resets
    to a robust fix when the prediction is lost. ``intersect=True`` fuses each round by split
    covariance intersection instead (consistent under unknown anchor correlation, less
    accurate). :meth:`mark_stop` gives the bias- and scale-corrected motion since the last stop
    with its covariance, for ``RangesMsg`` and :mod:`teamd.smoother`.

    Heading: ranges give position only. ``paper``/``fix`` correct θ from the direction between
    successive fixes taken while driving (``moving=True``) against the odometry chord; in the
    EKF θ, the bias and the scale are observable through the motion model's cross-covariance.
    """

    def __init__(
        self,
        initial_pose: tuple[float, float, float],
        *,
        estimator: str = "ekf",
        initial_cov: npt.ArrayLike | None = None,
        odom_noise: OdomNoise | None = None,
        method: str = "wls",
        stamp_s: float = 0.0,
        min_sigma_m: float = 0.02,
        heading_correction: bool = True,
        heading_baseline_m: float = 0.3,
        max_odom_step_m: float = 1.0,
        gate_chi2: float = 10.83,
        ekf_partial: bool = True,
        intersect: bool = False,
    ) -> None:
        if estimator not in ESTIMATORS:
            raise ConfigError(f"unknown estimator {estimator!r}; expected one of {ESTIMATORS}")
        if method not in METHODS:
            raise ConfigError(f"unknown trilateration method {method!r}; expected one of {METHODS}")
        if not (
            min_sigma_m > 0 and heading_baseline_m > 0 and max_odom_step_m > 0 and gate_chi2 > 0
        ):
            raise ConfigError(
                "min_sigma_m, heading_baseline_m, max_odom_step_m, gate_chi2 must be > 0"
            )
        self.estimator = estimator
        self.method = method
        self.odom_noise = odom_noise if odom_noise is not None else OdomNoise()
        self.min_sigma_m = min_sigma_m
        self.heading_correction = heading_correction
        self.heading_baseline_m = heading_baseline_m
        self.max_odom_step_m = max_odom_step_m
        self.gate_chi2 = gate_chi2
        self.ekf_partial = ekf_partial
        self.counters: dict[str, int] = _counters()
        self._latch = OdometryLatch(max_odom_step_m)
        # dead-reckoned motion since the last stop, in that stop's frame (the smoother's edge)
        self._rel = np.zeros(3)
        self._rel_P = np.zeros((3, 3))
        self._href: _HeadingRef | None = None
        self._fusion = _Fusion(self.odom_noise, intersect) if estimator == "ekf" else None
        self._x = np.zeros(3)
        self._P = np.zeros((3, 3))
        self._pose: PoseEstimate
        cov = np.diag([0.05**2, 0.05**2, 0.05**2]) if initial_cov is None else initial_cov
        self.reset(initial_pose, cov, stamp_s, "init")

    # -- state ---------------------------------------------------------------------------------

    @property
    def pose(self) -> PoseEstimate:
        return self._pose

    @property
    def gyro_bias_radps(self) -> float:
        """The estimated yaw-rate bias (``ekf``; 0 for the other estimators)."""
        return 0.0 if self._fusion is None else float(self._fusion.x[3])

    @property
    def wheel_scale_error(self) -> float:
        """The estimated wheel scale error k, odometry = (1 + k) × truth (``ekf``; else 0)."""
        return 0.0 if self._fusion is None else float(self._fusion.x[4])

    def systematic(self) -> tuple[float, float, float, float]:
        """(gyro bias rad/s, its variance, wheel scale error, its variance) as ``ekf`` has
        estimated them; the priors (0 and ``OdomNoise`` σ²) for the other estimators."""
        f = self._fusion
        if f is None:
            n = self.odom_noise
            return 0.0, n.gyro_bias_sigma_radps**2, 0.0, n.scale_sigma**2
        return float(f.x[3]), float(f.P[3, 3]), float(f.x[4]), float(f.P[4, 4])

    def reset(
        self,
        pose: tuple[float, float, float] | npt.ArrayLike,
        cov: npt.ArrayLike,
        stamp_s: float,
        source: PoseSource = "init",
    ) -> None:
        x = np.asarray(pose, dtype=np.float64).reshape(-1)
        P = np.asarray(cov, dtype=np.float64)
        if x.shape != (3,) or not np.isfinite(x).all():
            raise ConfigError(f"pose must be finite (x_m, y_m, theta_rad), got {pose!r}")
        if (
            P.shape != (3, 3)
            or not np.isfinite(P).all()
            or np.linalg.eigvalsh(0.5 * (P + P.T))[0] < -1e-12
        ):
            raise ConfigError(
                "covariance must be a finite, symmetric positive semi-definite (3, 3)"
            )
        self._x = x.copy()
        self._x[2] = _wrap(float(x[2]))
        self._P = 0.5 * (P + P.T)
        if self._fusion is not None:
            self._fusion.set_pose(self._x, self._P)
        self._href = None
        self._publish(source, float(stamp_s), 0)

    def _publish(self, source: PoseSource, stamp_s: float, n_anchors: int) -> PoseEstimate:
        if self._fusion is not None:
            self._x = self._fusion.x[:3].copy()
            self._P = self._fusion.P[:3, :3].copy()
        cov = self._P.copy()
        cov.flags.writeable = False
        self._pose = PoseEstimate(
            float(self._x[0]), float(self._x[1]), float(self._x[2]), cov, source, stamp_s, n_anchors
        )
        return self._pose

    # -- odometry ------------------------------------------------------------------------------

    def predict(self, odom: tuple[float, float, float], stamp_s: float) -> PoseEstimate:
        """Apply the odometry increment since the previous call (the first call latches)."""
        jumps = self.counters["odom_jumps"]
        inc = self._latch.step(odom, stamp_s, self.counters)
        if inc is None:
            if self.counters["odom_jumps"] != jumps:
                self._href = None  # the heading chord spans the jump
            return self._pose
        dxr, dyr, dth, dt = inc
        dist = math.hypot(dxr, dyr)
        self.counters["predictions"] += 1
        self._accumulate(dxr, dyr, dth, dt, dist)
        if self._fusion is not None:
            if self._fusion.predict(dxr, dyr, dth, dt):
                self.counters["zupts"] += 1
                return self._publish(self._pose.source, float(stamp_s), self._pose.n_anchors)
            return self._publish("odometry", float(stamp_s), 0)
        if dist == 0.0 and dth == 0.0:
            return self._publish(self._pose.source, float(stamp_s), self._pose.n_anchors)
        th = float(self._x[2])
        ct, st = math.cos(th), math.sin(th)
        self._x[0] += ct * dxr - st * dyr
        self._x[1] += st * dxr + ct * dyr
        self._x[2] = _wrap(th + dth)
        Fx = np.array(
            [[1.0, 0.0, -st * dxr - ct * dyr], [0.0, 1.0, ct * dxr - st * dyr], [0.0, 0.0, 1.0]]
        )
        Fu = np.array([[ct, -st, 0.0], [st, ct, 0.0], [0.0, 0.0, 1.0]])
        n = self.odom_noise
        Q = np.diag(
            [
                n.along_var_per_m * dist,
                n.across_var_per_m * dist,
                n.turn_var_per_rad * abs(dth)
                + n.drift_var_per_m * dist
                + n.gyro_noise_radps**2 * dt,
            ]
        )
        P = Fx @ self._P @ Fx.T + Fu @ Q @ Fu.T
        self._P = 0.5 * (P + P.T)
        return self._publish("odometry", float(stamp_s), 0)

    def _accumulate(self, dxr: float, dyr: float, dth: float, dt: float, dist: float) -> None:
        """Compose one increment into the motion since the last stop, corrected by the
        estimated gyro bias and wheel scale, and grow its covariance (same noise model)."""
        n = self.odom_noise
        g = 1.0 / (1.0 + self.wheel_scale_error)
        dtt = (dth - self.gyro_bias_radps * dt) * (g if n.heading == "wheels" else 1.0)
        if dist == 0.0 and abs(dth) <= n.zupt_max_radps * dt:
            dtt = 0.0  # standing still: the odometry heading moved by the bias alone
        th = float(self._rel[2])
        c, s_ = math.cos(th), math.sin(th)
        tx, ty = g * (c * dxr - s_ * dyr), g * (s_ * dxr + c * dyr)
        self._rel[0] += tx
        self._rel[1] += ty
        self._rel[2] = _wrap(th + dtt)
        if dist == 0.0 and dtt == 0.0:
            return
        F = np.array([[1.0, 0.0, -ty], [0.0, 1.0, tx], [0.0, 0.0, 1.0]])
        cc, ss, cs = c * c, s_ * s_, c * s_
        along = n.along_var_per_m * dist + (n.scale_sigma * dist) ** 2
        across = n.across_var_per_m * dist
        P = F @ self._rel_P @ F.T
        P[0, 0] += along * cc + across * ss
        P[1, 1] += along * ss + across * cc
        P[0, 1] += (along - across) * cs
        P[1, 0] = P[0, 1]
        P[2, 2] += (
            n.turn_var_per_rad * abs(dth) + n.drift_var_per_m * dist + n.gyro_noise_radps**2 * dt
        )
        self._rel_P = P

    def mark_stop(self) -> tuple[tuple[float, float, float], FloatArray]:
        """The dead-reckoned motion (dx_m, dy_m, dtheta_rad) since the previous call, in the
        frame of the pose at that call, and its (3, 3) covariance; starts the next one.

        What a robot puts in ``RangesMsg.odom_increment``/``odom_cov`` at a stop. The gyro bias
        and wheel scale estimated by ``ekf`` are taken out; their remaining uncertainty is in
        the noise model (``scale_sigma``).
        """
        inc = (float(self._rel[0]), float(self._rel[1]), float(self._rel[2]))
        cov = 0.5 * (self._rel_P + self._rel_P.T)
        self._rel = np.zeros(3)
        self._rel_P = np.zeros((3, 3))
        return inc, cov

    # -- ranges --------------------------------------------------------------------------------

    def update_ranges(
        self,
        anchors_xy: npt.ArrayLike,
        ranges_m: npt.ArrayLike,
        sigmas_m: npt.ArrayLike | None,
        stamp_s: float,
        anchor_cov: npt.ArrayLike | None = None,
        moving: bool = False,
    ) -> PoseEstimate:
        """Fuse one round of ranges to anchors at ``anchors_xy`` (k, 2) m, team frame.

        Rows with a NaN/inf/negative range, a non-finite anchor, sigma or anchor covariance are
        dropped and counted (``rejected_ranges``). ``anchor_cov`` (k, 2, 2) is each anchor's own
        position covariance: ``paper``/``fix`` add it along each range direction to that
        range's variance; ``ekf`` also keeps its cross-covariance with this robot's state.
        """
        A = np.asarray(anchors_xy, dtype=np.float64)
        r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
        k = r.shape[0]
        if k == 0 and A.size == 0:  # nobody in range this round
            A = A.reshape(0, 2)
            anchor_cov = None
            sigmas_m = None
        if A.shape != (k, 2):
            raise GeometryError(f"anchors_xy must be ({k}, 2) to match ranges, got {A.shape}")
        s = (
            np.full(k, DEFAULT_SIGMA_M)
            if sigmas_m is None
            else np.broadcast_to(np.asarray(sigmas_m, dtype=np.float64), (k,))
        )
        Ca = None if anchor_cov is None else np.asarray(anchor_cov, dtype=np.float64)
        if Ca is not None and Ca.shape != (k, 2, 2):
            raise GeometryError(f"anchor_cov must be ({k}, 2, 2), got {Ca.shape}")
        ok = (
            np.isfinite(A).all(1)
            & np.isfinite(r)
            & (r >= 0)
            & (r <= MAX_ABS_M)
            & np.isfinite(s)
            & (s > 0)
        )
        if Ca is not None:
            ok &= np.isfinite(Ca).all((1, 2)) & (Ca[:, 0, 0] >= 0) & (Ca[:, 1, 1] >= 0)
        self.counters["updates"] += 1
        self.counters["rejected_ranges"] += int(k - ok.sum())
        A, r, s = A[ok], r[ok], np.maximum(s[ok], self.min_sigma_m)
        stamp = float(stamp_s)
        if self._fusion is not None:
            Cs = (
                np.zeros((r.shape[0], 2, 2))
                if Ca is None
                else 0.5 * (Ca[ok] + Ca[ok].swapaxes(1, 2))
            )
            return self._update_ekf(A, r, s * s, Cs, stamp)
        var = s * s
        if Ca is not None:
            u = self._x[:2] - A
            u /= np.maximum(np.linalg.norm(u, axis=1), 1e-9)[:, None]
            var = var + np.einsum("ki,kij,kj->k", u, Ca[ok], u)
        if r.shape[0] < 3:
            self.counters["fallbacks"] += 1
            return self._publish("odometry", stamp, 0)
        method = "centroid" if self.estimator == "paper" else self.method
        try:
            fix = trilaterate(A, r, np.sqrt(var), method=method, prior=self._x[:2])
        except GeometryError as exc:
            log.debug("no fix: %s", exc)
            fix = None
        if fix is None or fix.degenerate:
            self.counters["degenerate"] += 1
            self.counters["fallbacks"] += 1
            return self._publish("odometry", stamp, 0)
        self._correct_heading(fix.xy, float(np.trace(fix.covariance)), moving)
        self._x[:2] = fix.xy
        self._P[:2, :2] = fix.covariance
        self._P[:2, 2] = self._P[2, :2] = 0.0
        self.counters["fixes"] += 1
        return self._publish("fix", stamp, len(fix.anchors_used))

    def _correct_heading(self, xy: FloatArray, var_xy: float, moving: bool) -> None:
        """θ from the chord between fixes against the odometry chord over the same stretch."""
        odom = self._latch.pose
        if odom is None:
            return
        new = _HeadingRef((float(xy[0]), float(xy[1])), var_xy, odom)
        ref = self._href
        if ref is None or not moving:
            self._href = new
            return
        if not self.heading_correction:
            return
        dx, dy = new.xy[0] - ref.xy[0], new.xy[1] - ref.xy[1]
        ox, oy = new.odom[0] - ref.odom[0], new.odom[1] - ref.odom[1]
        dist, odist = math.hypot(dx, dy), math.hypot(ox, oy)
        if dist < self.heading_baseline_m or odist < self.heading_baseline_m:
            return  # keep the older reference until the baseline is long enough
        self._href = new
        if not 0.5 < dist / odist < 2.0:
            return  # fix or odometry disagree on the distance: not a usable chord
        offset_meas = math.atan2(dy, dx) - math.atan2(oy, ox)
        offset_est = float(self._x[2]) - new.odom[2]
        innov = _wrap(offset_meas - offset_est)
        n = self.odom_noise
        r_var = 0.5 * (ref.var_xy + new.var_xy) / (dist * dist) + n.across_var_per_m / odist
        pth = float(self._P[2, 2])
        if innov * innov > self.gate_chi2 * (pth + r_var):
            self.counters["heading_rejected"] += 1  # an NLOS fix bent the chord
            return
        gain = pth / (pth + r_var)
        self._x[2] = _wrap(float(self._x[2]) + gain * innov)
        self._P[2, 2] = (1.0 - gain) * pth
        self.counters["heading_corrections"] += 1

    def _update_ekf(
        self, A: FloatArray, r: FloatArray, var: FloatArray, Ca: FloatArray, stamp: float
    ) -> PoseEstimate:
        f = self._fusion
        assert f is not None
        m = r.shape[0]
        if m == 0 or (m < 3 and not self.ekf_partial):
            self.counters["fallbacks"] += 1
            return self._publish("odometry", stamp, 0)
        # gate each range on its own innovation at the prediction (NLOS ranges are long)
        nis = f.innovations(A, r, var, Ca)
        keep = nis <= self.gate_chi2
        n_gated = int(m - keep.sum())
        lost = m >= 3 and keep.sum() < max(3, (m + 1) // 2)
        if lost and self._reset_from_fix(A, r, var + np.einsum("kii->k", Ca) / 2.0, stamp):
            return self._publish("fix", stamp, m)
        self.counters["gated_ranges"] += n_gated
        self.counters["rejected_ranges"] += n_gated
        A, r, var, Ca = A[keep], r[keep], var[keep], Ca[keep]
        m = r.shape[0]
        if m == 0:
            self.counters["fallbacks"] += 1
            return self._publish("odometry", stamp, 0)
        if not f.update(A, r, var, Ca):
            self.counters["degenerate"] += 1
            return self._publish("odometry", stamp, 0)
        if m >= 3:
            self.counters["fixes"] += 1
            return self._publish("fix", stamp, m)
        self.counters["partial_updates"] += 1
        self.counters["fallbacks"] += 1
        return self._publish("odometry", stamp, m)

    def _reset_from_fix(self, A: FloatArray, r: FloatArray, var: FloatArray, stamp: float) -> bool:
        """Most ranges disagree with the prediction: if a robust fix agrees with the ranges and
        not with the prediction, the prediction is lost; restart the position from the fix."""
        try:
            fix = trilaterate(A, r, np.sqrt(var), method="robust", prior=self._x[:2])
        except GeometryError:
            return False
        if fix.degenerate or fix.chi2 > _chi2_quantile(max(len(fix.anchors_used) - 2, 1)):
            return False
        dv = fix.xy - self._x[:2]
        S = self._P[:2, :2] + fix.covariance
        if float(dv @ np.linalg.solve(S, dv)) <= 13.8:  # χ²(2) 99.9 %: consistent after all
            return False
        log.info("localizer reset to fix: prediction off by %.2f m", float(np.linalg.norm(dv)))
        x = self._x.copy()
        P = self._P.copy()
        x[:2] = fix.xy
        P[:2, :2] = fix.covariance
        P[:2, 2] = P[2, :2] = 0.0
        if self._fusion is not None:
            self._fusion.set_pose(x, P, independent=False)
        self._x, self._P = x, P
        self._href = None
        self.counters["resets"] += 1
        self.counters["fixes"] += 1
        return True


__all__ = [
    "DEFAULT_SIGMA_M",
    "ESTIMATORS",
    "HEADING_SOURCES",
    "METHODS",
    "BatchFix",
    "Fix",
    "Localizer",
    "OdomNoise",
    "OdometryLatch",
    "PoseEstimate",
    "RangeBias",
    "anchor_at_instant",
    "average_ranges",
    "burst_sigma",
    "crlb",
    "gdop",
    "heading_from_motion",
    "initial_frame",
    "interpolate_pose",
    "motion_step",
    "odom_displacement",
    "odometry_increment",
    "select_anchors",
    "trilaterate",
    "trilaterate_batch",
    "wrap_angle",
]
