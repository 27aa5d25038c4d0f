"""Team smoother: a sliding-window pose graph over the robots' recent stops.

Pure numerics (numpy, scipy): no asyncio, Zenoh or devices. Frames and units as in
:mod:`teamd.localize`: team frame, metres, radians; a pose is ``(x_m, y_m, theta_rad)``.

Nodes are the robots' stationary poses, one per stop (the end of a TDMA window, when the robot
stands and serves as an anchor). Factors, each a residual whitened by its own covariance:

- range: ``(‖p_i − p_j‖ − r) / σ`` between a stop of robot i and the stop robot j stood at
  when i ranged to it (spec §6.2 model);
- odometry: the SE(2) motion between a robot's consecutive stops, expressed in the frame of
  the earlier stop (``teamd.wire.RangesMsg.odom_increment``), against the relative pose of the
  two nodes, whitened by ``odom_cov``;
- prior: each robot's oldest node in the window at its last estimate, whitened by that
  estimate's covariance (inflated by ``prior_inflation``): the weak prior that fixes the
  team frame and stands in for the stops that slid out of the window.

Solved by :func:`scipy.optimize.least_squares` (trust-region reflective, analytic Jacobian
assembled from sparse blocks, Huber loss so a biased NLOS range that survived the robots'
gates costs linearly).
The covariance of each robot's newest pose is the (d, d) block of (JᵀJ)⁻¹ at the solution.

Where it runs: at the sink. It needs every robot's ranges and odometry (``RangesMsg``), which
the sink already receives; a window of 24 stops (6 per robot for 4 robots) is ≈ 75 unknowns and
≈ 100 residuals, a few milliseconds per solve here (``benchmarks/bench_drift.py``) and so well
under 0.1 s on a Raspberry Pi 3B+, once per TDMA window (5 s). Running it on each robot too
would cost every robot the same CPU for the same answer; the robots keep their real-time
filter (:class:`teamd.localize.Localizer`) and take the sink's corrections when they come.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from scipy import sparse
from scipy.optimize import least_squares

from teamd.errors import GeometryError
from teamd.localize import odometry_increment

log = logging.getLogger(__name__)

__all__ = ["SmoothedPose", "SmootherSettings", "Stop", "TeamSmoother", "odometry_increment"]

FloatArray = npt.NDArray[np.float64]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class SmootherSettings(BaseModel):
    """``window_stops``: stops kept in the graph (all robots together); ``huber_sigmas``:
    whitened residual beyond which a factor costs linearly; ``prior_inflation``: factor on the
    covariance of each robot's oldest-node prior (> 1 keeps it weak); ``max_nfev``: solver
    function evaluations per solve."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    window_stops: int = Field(24, ge=2, le=10_000)
    huber_sigmas: float = Field(3.0, gt=0)
    prior_inflation: float = Field(2.0, ge=1.0)
    max_nfev: int = Field(30, ge=1)
    min_sigma_m: float = Field(0.01, gt=0)


@dataclass(frozen=True)
class Stop:
    """One robot standing at the end of a window: what it measured there.

    ``pose`` (x_m, y_m, theta_rad) and ``cov`` (3, 3) its own estimate (the initial guess and,
    for its first stop, the prior); ``ranges`` (peer id, range m, sigma m) to robots standing
    at their latest stops; ``odom_increment`` (dx_m, dy_m, dtheta_rad) the motion since this
    robot's previous stop in that stop's frame, ``odom_cov`` (3, 3) its covariance, both None
    for a first stop.
    """

    robot: int
    window: int
    t_s: float
    pose: tuple[float, float, float]
    cov: FloatArray
    ranges: tuple[tuple[int, float, float], ...] = ()
    odom_increment: tuple[float, float, float] | None = None
    odom_cov: FloatArray | None = None


@dataclass(frozen=True)
class SmoothedPose:
    """A robot's newest pose after smoothing, with its (3, 3) marginal covariance."""

    robot: int
    pose: tuple[float, float, float]
    cov: FloatArray


@dataclass
class _Node:
    stop: Stop
    x: FloatArray  # current estimate (3,)
    cov: FloatArray  # covariance of the current estimate (3, 3)
    peers: dict[int, int] = field(default_factory=dict)  # peer robot -> node id ranged to


def _inv_chol(cov: FloatArray, floor: float) -> FloatArray:
    """W with WᵀW = cov⁻¹ (whitening), after flooring the eigenvalues at ``floor``."""
    mu, V = np.linalg.eigh(0.5 * (cov + cov.T))
    mu = np.maximum(mu, floor)
    out: FloatArray = (V / np.sqrt(mu)).T
    return out


class TeamSmoother:
    """Sliding-window least squares over all robots' recent stops (see the module doc)."""

    def __init__(self, settings: SmootherSettings | None = None) -> None:
        self.settings = settings if settings is not None else SmootherSettings()
        self._nodes: dict[int, _Node] = {}
        self._order: deque[int] = deque()
        self._latest: dict[int, int] = {}
        self._next_id = 0
        self.solves = 0
        self.solve_s = 0.0
        self.last_cost = 0.0
        self.counters: dict[str, int] = {"stops": 0, "rejected_stops": 0, "dropped_ranges": 0}

    # -- input ----------------------------------------------------------------------------------
    def add(self, stop: Stop) -> None:
        """Add one stop; its ranges bind to each peer's latest stop. A malformed stop raises
        :class:`GeometryError` naming the problem and leaves the graph unchanged."""
        x = np.asarray(stop.pose, dtype=np.float64)
        P = np.asarray(stop.cov, dtype=np.float64)
        if x.shape != (3,) or not np.isfinite(x).all():
            self.counters["rejected_stops"] += 1
            raise GeometryError(f"stop of robot {stop.robot}: pose must be finite (3,), got {x}")
        if P.shape != (3, 3) or not np.isfinite(P).all():
            self.counters["rejected_stops"] += 1
            raise GeometryError(f"stop of robot {stop.robot}: cov must be a finite (3, 3)")
        if stop.odom_increment is not None:
            inc = np.asarray(stop.odom_increment, dtype=np.float64)
            oc = None if stop.odom_cov is None else np.asarray(stop.odom_cov, dtype=np.float64)
            if inc.shape != (3,) or not np.isfinite(inc).all() or oc is None or oc.shape != (3, 3):
                self.counters["rejected_stops"] += 1
                raise GeometryError(
                    f"stop of robot {stop.robot}: odom_increment (3,) and odom_cov (3, 3) "
                    "must both be finite and given together"
                )
        peers: dict[int, int] = {}
        for peer, r, s in stop.ranges:
            if peer == stop.robot or peer not in self._latest:
                self.counters["dropped_ranges"] += 1
                continue
            if not (math.isfinite(r) and r >= 0.0 and math.isfinite(s) and s > 0.0):
                self.counters["dropped_ranges"] += 1
                continue
            peers[peer] = self._latest[peer]
        nid = self._next_id
        self._next_id += 1
        self._nodes[nid] = _Node(stop, x.copy(), 0.5 * (P + P.T), peers)
        self._order.append(nid)
        self._latest[stop.robot] = nid
        self.counters["stops"] += 1
        self._slide()

    def _slide(self) -> None:
        """Drop the oldest stops beyond the window, but never a robot's latest one."""
        keep = set(self._latest.values())
        while len(self._order) > self.settings.window_stops:
            old = next((n for n in self._order if n not in keep), None)
            if old is None:
                break
            self._order.remove(old)
            del self._nodes[old]

    # -- solve ----------------------------------------------------------------------------------
    def solve(self) -> dict[int, SmoothedPose]:
        """Re-estimate every node in the window; returns each robot's newest pose."""
        t0 = time.perf_counter()
        ids = list(self._order)
        col = {nid: 3 * k for k, nid in enumerate(ids)}
        x0 = np.concatenate([self._nodes[n].x for n in ids])
        s = self.settings
        ranges: list[tuple[int, int, float, float]] = []  # (col i, col j, r, sigma)
        odoms: list[tuple[int, int, FloatArray, FloatArray]] = []  # (col a, col b, inc, W)
        priors: list[tuple[int, FloatArray, FloatArray]] = []  # (col, mean, W)
        first: dict[int, int] = {}
        prev: dict[int, int] = {}
        for nid in ids:
            node = self._nodes[nid]
            rid = node.stop.robot
            for peer, r, sig in node.stop.ranges:
                j = node.peers.get(peer)
                if j is not None and j in col:
                    ranges.append((col[nid], col[j], r, max(sig, s.min_sigma_m)))
            if rid in prev and node.stop.odom_increment is not None:
                assert node.stop.odom_cov is not None
                W = _inv_chol(np.asarray(node.stop.odom_cov, dtype=np.float64), 1e-10)
                inc = np.asarray(node.stop.odom_increment, dtype=np.float64)
                odoms.append((col[prev[rid]], col[nid], inc, W))
            elif rid in prev:
                priors.append(
                    (col[nid], node.x.copy(), _inv_chol(node.cov * s.prior_inflation, 1e-10))
                )
            if rid not in first:
                first[rid] = nid
                priors.append(
                    (col[nid], node.x.copy(), _inv_chol(node.cov * s.prior_inflation, 1e-10))
                )
            prev[rid] = nid
        n_res = len(ranges) + 3 * len(odoms) + 3 * len(priors)
        if n_res == 0:
            return self._result()
        ri = np.array([a for a, _, _, _ in ranges], dtype=np.intp)
        rj = np.array([b for _, b, _, _ in ranges], dtype=np.intp)
        rr = np.array([r for _, _, r, _ in ranges], dtype=np.float64)
        rs = np.array([q for _, _, _, q in ranges], dtype=np.float64)

        def fun(z: FloatArray) -> FloatArray:
            out = np.empty(n_res)
            k = len(ranges)
            if k:
                dx = z[ri] - z[rj]
                dy = z[ri + 1] - z[rj + 1]
                out[:k] = (np.hypot(dx, dy) - rr) / rs
            for a, b, inc, W in odoms:
                out[k : k + 3] = W @ _rel_err(z[a : a + 3], z[b : b + 3], inc)
                k += 3
            for c, mean, W in priors:
                e = z[c : c + 3] - mean
                e[2] = _wrap(float(e[2]))
                out[k : k + 3] = W @ e
                k += 3
            return out

        def jac(z: FloatArray) -> FloatArray:
            rows: list[npt.NDArray[np.intp]] = []
            cols: list[npt.NDArray[np.intp]] = []
            vals: list[FloatArray] = []
            k = len(ranges)
            if k:
                dx = z[ri] - z[rj]
                dy = z[ri + 1] - z[rj + 1]
                dist = np.maximum(np.hypot(dx, dy), 1e-9)
                ux, uy = dx / dist / rs, dy / dist / rs
                rk = np.arange(k)
                rows += [rk, rk, rk, rk]
                cols += [ri, ri + 1, rj, rj + 1]
                vals += [ux, uy, -ux, -uy]
            for a, b, _, W in odoms:
                Ja, Jb = _rel_jac(z[a : a + 3], z[b : b + 3])
                blk = np.concatenate((W @ Ja, W @ Jb), axis=1)  # (3, 6)
                rr3 = np.repeat(np.arange(k, k + 3), 6)
                cc3 = np.tile(np.r_[a : a + 3, b : b + 3], 3)
                rows.append(rr3)
                cols.append(cc3)
                vals.append(blk.reshape(-1))
                k += 3
            for c, _, W in priors:
                rows.append(np.repeat(np.arange(k, k + 3), 3))
                cols.append(np.tile(np.arange(c, c + 3), 3))
                vals.append(W.reshape(-1))
                k += 3
            # assembled sparse, solved dense: a window is small enough for the exact TR solver
            out: FloatArray = sparse.csr_matrix(
                (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                shape=(n_res, x0.size),
            ).toarray()
            return out

        sol = least_squares(
            fun, x0, jac=jac, method="trf", loss="huber", f_scale=s.huber_sigmas,
            max_nfev=s.max_nfev, x_scale=1.0,
        )  # fmt: skip
        z = sol.x
        if not np.isfinite(z).all():
            log.warning("smoother: non-finite solution; keeping the previous estimates")
            return self._result()
        J = jac(z)
        info = J.T @ J
        try:
            cov = np.linalg.inv(info + 1e-12 * np.eye(info.shape[0]))
        except np.linalg.LinAlgError:
            log.warning("smoother: singular information; keeping the previous estimates")
            return self._result()
        for nid in ids:
            c = col[nid]
            node = self._nodes[nid]
            node.x = z[c : c + 3].copy()
            node.x[2] = _wrap(float(node.x[2]))
            node.cov = 0.5 * (cov[c : c + 3, c : c + 3] + cov[c : c + 3, c : c + 3].T)
        self.solves += 1
        self.last_cost = float(sol.cost)
        self.solve_s += time.perf_counter() - t0
        return self._result()

    def _result(self) -> dict[int, SmoothedPose]:
        out = {}
        for rid, nid in self._latest.items():
            node = self._nodes[nid]
            x = node.x
            out[rid] = SmoothedPose(rid, (float(x[0]), float(x[1]), float(x[2])), node.cov.copy())
        return out

    @property
    def n_nodes(self) -> int:
        return len(self._order)


def _rel_err(a: FloatArray, b: FloatArray, inc: FloatArray) -> FloatArray:
    """Relative pose of b in a's frame minus the odometry increment (heading wrapped)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array(
        [c * dx + s * dy - inc[0], -s * dx + c * dy - inc[1], _wrap(float(b[2] - a[2] - inc[2]))]
    )


def _rel_jac(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    Ja = np.array([[-c, -s, -s * dx + c * dy], [s, -c, -c * dx - s * dy], [0.0, 0.0, -1.0]])
    Jb = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return Ja, Jb
