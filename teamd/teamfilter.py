"""The team filter: one EKF over every robot's state, handed from mover to mover.

Pure numerics (numpy): nothing here touches asyncio, Zenoh or a device.

Why a joint filter. Each robot's anchors are robots whose positions came from earlier fixes
against other robots, and in the end partly from this one: the errors are correlated, and a
per-robot filter that treats the anchors as independent (:class:`teamd.localize.Localizer`
``ekf``) grows overconfident while the team's frame drifts (its NEES is 10²–10³ in the leapfrog
benchmark). Tracking the cross-covariances is exact, and in TDMA it is cheap: only the mover's
state changes during its window (the standing robots only measure their gyro bias), so the joint
mean and covariance can travel with the turn. The mover runs the filter during its window and
publishes it at the end (``teamd.wire.TeamStateMsg``); the next mover starts from it. Ranges
then weigh every anchor by what the team really knows about it, the wheel/IMU motion is a prior
with its own covariance, and the team's heading follows all the gyros together.

State per robot (``STATE`` = 5): x_m, y_m, theta_rad, yaw-rate bias b (rad/s), wheel scale
error k (odometry distance = (1 + k) × true distance); the motion model is the per-robot
filter's (:func:`teamd.localize.motion_step`). Size: 5N states, (5N)² covariance: 4 robots
400 floats, 16 robots 6,400 (51 kB as float64); one range round costs O(N²).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from teamd import fastcore
from teamd.errors import ConfigError, GeometryError
from teamd.localize import OdometryLatch, OdomNoise, PoseEstimate, motion_step, wrap_angle

__all__ = ["STATE", "TeamFilter"]

FloatArray = npt.NDArray[np.float64]

STATE = 5
_ITERATIONS = 3
# relinearise only after a correction this large: a step δ at range r moves the linearisation
# error by ~δ²/2r, under 2 mm for 5 cm at 1 m, against a 3 cm range σ
_RELINEARISE_M = 0.05
_XY = np.arange(2)
_XYT = np.arange(3)
_CHI2_999 = {1: 10.83, 2: 13.82, 3: 16.27}  # χ²(r) 99.9 % quantiles


@dataclass(frozen=True, slots=True)
class RoundResult:
    """What one range round did: ranges fused and gated (NIS above the gate)."""

    used: int
    gated: int


def mask_other(i: int, n: int) -> npt.NDArray[np.bool_]:
    """Every state but robot block ``i`` (the consider states of a Schmidt update)."""
    out = np.ones(n, dtype=bool)
    out[i : i + STATE] = False
    return out


class TeamFilter:
    """Joint EKF over robots ``ids``; see the module docstring.

    ``poses`` maps robot id to (x_m, y_m, theta_rad) and ``covs`` to its (3, 3) covariance
    (uncorrelated at the start, as known initial poses are). ``noise`` is the motion model
    shared by all robots; ``gate_chi2`` the per-range innovation gate (χ²(1) 99.9 %).
    """

    def __init__(
        self,
        poses: Mapping[int, tuple[float, float, float]],
        covs: Mapping[int, npt.ArrayLike],
        noise: OdomNoise | None = None,
        gate_chi2: float = 10.83,
    ) -> None:
        if len(poses) < 1:
            raise ConfigError("TeamFilter needs at least one robot")
        if set(poses) != set(covs):
            raise ConfigError("TeamFilter: poses and covs must name the same robots")
        if not gate_chi2 > 0:
            raise ConfigError(f"gate_chi2 must be > 0, got {gate_chi2}")
        self.noise = noise if noise is not None else OdomNoise()
        self.gate_chi2 = gate_chi2
        self.ids: tuple[int, ...] = tuple(sorted(poses))
        self._slot = {rid: i for i, rid in enumerate(self.ids)}
        n = STATE * len(self.ids)
        self.x = np.zeros(n)
        self.P = np.zeros((n, n))
        for rid in self.ids:
            p = np.asarray(poses[rid], dtype=np.float64).reshape(-1)
            c = np.asarray(covs[rid], dtype=np.float64)
            if p.shape != (3,) or not np.isfinite(p).all():
                raise ConfigError(f"robot {rid}: pose must be finite (x, y, theta)")
            if c.shape != (3, 3) or not np.isfinite(c).all():
                raise ConfigError(f"robot {rid}: covariance must be a finite (3, 3)")
            i = self._base(rid)
            self.x[i : i + 3] = p
            self.P[i : i + 3, i : i + 3] = 0.5 * (c + c.T)
            self.P[i + 3, i + 3] = self.noise.gyro_bias_sigma_radps**2
            self.P[i + 4, i + 4] = self.noise.scale_sigma**2
        self.counters = dict.fromkeys(
            (
                "predictions",
                "zupts",
                "rounds",
                "used",
                "gated",
                "dropped",
                "poses",
                "refreshed",
            ),
            0,
        )

    # -- state ---------------------------------------------------------------------------------

    def _base(self, rid: int) -> int:
        try:
            return STATE * self._slot[rid]
        except KeyError:
            raise GeometryError(f"robot {rid} is not in the team filter {self.ids}") from None

    def __contains__(self, rid: object) -> bool:
        return rid in self._slot

    def pose(self, rid: int, stamp_s: float = 0.0, n_anchors: int = 0) -> PoseEstimate:
        i = self._base(rid)
        cov = self.P[i : i + 3, i : i + 3].copy()
        cov.flags.writeable = False
        x = self.x
        return PoseEstimate(
            float(x[i]), float(x[i + 1]), float(x[i + 2]), cov, "fix", stamp_s, n_anchors
        )

    def bias(self, rid: int) -> float:
        return float(self.x[self._base(rid) + 3])

    def scale(self, rid: int) -> float:
        return float(self.x[self._base(rid) + 4])

    def cross_cov(self, a: int, b: int) -> FloatArray:
        """The (3, 3) covariance between robot a's and robot b's poses."""
        i, j = self._base(a), self._base(b)
        return self.P[i : i + 3, j : j + 3].copy()

    # -- motion --------------------------------------------------------------------------------

    def predict(self, rid: int, dxr: float, dyr: float, dth: float, dt: float) -> bool:
        """One odometry increment of robot ``rid`` (in its previous odometry frame, over
        ``dt``); a standing robot's increment is a zero-velocity measurement of its gyro bias
        instead. Returns True for that case."""
        i = self._base(rid)
        n = self.noise
        dist = math.hypot(dxr, dyr)
        walk = n.bias_walk_radps**2 * dt
        if dist < 1e-9 and dt > 0.0 and abs(dth) <= n.zupt_max_radps * dt:
            self.P[i + 3, i + 3] += walk
            r_var = max(n.gyro_noise_radps, 1e-9) ** 2 / dt
            self._scalar_update(i + 3, dth / dt - self.x[i + 3], r_var)
            self.counters["zupts"] += 1
            return True
        blk = slice(i, i + STATE)
        x5, F, Q = motion_step(self.x[blk], dxr, dyr, dth, dt, n)
        self.x[blk] = x5
        P = self.P
        # P ← F P Fᵀ + Q with F the identity outside this robot's block
        P[blk, :] = F @ P[blk, :]
        P[:, blk] = P[:, blk] @ F.T
        P[blk, blk] += Q
        self.counters["predictions"] += 1
        return False

    def _scalar_update(self, idx: int, innov: float, r_var: float) -> None:
        P = self.P
        s = P[idx, idx] + r_var
        k = P[:, idx] / s
        self.x += k * innov
        self.P = P - np.outer(k, P[idx])
        self._wrap()

    def _wrap(self) -> None:
        th = self.x[2::STATE]
        self.x[2::STATE] = (th + math.pi) % (2.0 * math.pi) - math.pi

    # -- ranges --------------------------------------------------------------------------------

    def update_ranges(
        self,
        rid: int,
        peers: Sequence[int],
        ranges_m: npt.ArrayLike,
        sigmas_m: npt.ArrayLike,
        offsets_xy: npt.ArrayLike | None = None,
        consider_peers: bool = False,
        peer_offsets_xy: npt.ArrayLike | None = None,
    ) -> RoundResult:
        """Fuse ranges from robot ``rid`` to robots ``peers``: r_j = ‖p_rid − p_j − o_j‖ + n_j.

        ``offsets_xy`` (k, 2) m: where the ranges were taken relative to now (the virtual-
        anchor shift of :func:`teamd.localize.anchor_at_instant`: Δp_self − Δp_anchor);
        zero for a stationary round. Each displacement turns with its own robot's heading:
        without ``peer_offsets_xy`` (TDMA: the anchors stand) the whole offset is the mover's;
        with it (k, 2), the peers' own Δp_anchor, which turns with the peer's heading (in
        concurrent mode everyone drives: booking a peer's motion to the mover's heading makes
        the round look informative about the team's rotation). Rows with an unknown peer, a
        non-finite or negative range or sigma are dropped and counted; each remaining range
        is gated on its innovation against the joint prediction (an NLOS range is long)."""
        if not consider_peers and peer_offsets_xy is None and fastcore.AVAILABLE:
            # the same round in C (numpy's per-call overhead dominates at 5N = 20 states);
            # None when it declines, and then the code below decides or raises
            slot = self._slot
            try:
                base = STATE * slot[rid]
                bases = [STATE * slot[p] if p in slot and p != rid else -1 for p in peers]
            except (KeyError, TypeError):
                bases = None
            fast = None
            if bases is not None:
                fast = fastcore.team_range_update(
                    self.x, self.P, base, bases, ranges_m, sigmas_m, offsets_xy, self.gate_chi2
                )
            if fast is not None:
                c = self.counters
                c["rounds"] += 1
                c["dropped"] += fast.dropped
                c["gated"] += fast.gated
                c["used"] += fast.used
                if fast.x is not None and fast.P is not None:
                    self.x, self.P = fast.x, fast.P
                return RoundResult(fast.used, fast.gated)
        r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
        s = np.asarray(sigmas_m, dtype=np.float64).reshape(-1)
        k = r.shape[0]
        if s.shape != (k,) or len(peers) != k:
            raise GeometryError(f"peers, ranges_m and sigmas_m must have one entry each ({k})")
        i = self._base(rid)
        ok = np.isfinite(r) & (r >= 0) & np.isfinite(s) & (s > 0)
        if offsets_xy is None:
            off = np.zeros((k, 2))
        else:
            off = np.asarray(offsets_xy, np.float64)
            if off.shape != (k, 2):
                raise GeometryError(f"offsets_xy must be ({k}, 2), got {off.shape}")
            ok &= np.isfinite(off).all(1)
        poff: FloatArray | None = None
        if peer_offsets_xy is not None:
            poff = np.asarray(peer_offsets_xy, np.float64)
            if poff.shape != (k, 2):
                raise GeometryError(f"peer_offsets_xy must be ({k}, 2), got {poff.shape}")
            ok &= np.isfinite(poff).all(1)
        ok &= np.array([p in self._slot and p != rid for p in peers], dtype=bool)
        self.counters["rounds"] += 1
        idx = np.flatnonzero(ok)
        self.counters["dropped"] += int(k - idx.size)
        if idx.size == 0:
            return RoundResult(0, 0)
        cols = np.array([self._base(int(peers[int(j)])) for j in idx])
        r, var, off = r[idx], s[idx] ** 2, off[idx]
        if poff is not None:
            poff = poff[idx]
        x0 = self.x.copy()
        nz, Hs, d, PH, S = self._linearise(x0, i, cols, off, var, poff)
        # gate each range on its own innovation at the prediction
        keep = (r - d) ** 2 <= self.gate_chi2 * np.diag(S)
        gated = int(idx.size - keep.sum())
        self.counters["gated"] += gated
        if gated == idx.size:
            return RoundResult(0, gated)
        if gated:
            cols, r, var, off = cols[keep], r[keep], var[keep], off[keep]
            if poff is not None:
                poff = poff[keep]
            nz, Hs, d, PH, S = self._linearise(x0, i, cols, off, var, poff)
        m = r.size
        x = x0
        for it in range(_ITERATIONS):  # iterated EKF: relinearise at the updated mean
            if it:
                nz, Hs, d, PH, S = self._linearise(x, i, cols, off, var, poff)
            K = np.linalg.solve(S, PH.T).T
            if consider_peers:
                K[mask_other(i, x.size)] = 0.0
            step = K @ (r - d - Hs @ (x0[nz] - x[nz]))
            x_new = x0 + step
            done = float(np.max(np.abs(x_new[nz] - x[nz]))) < _RELINEARISE_M
            x = x_new
            if done:
                break
        if consider_peers:
            # Schmidt (consider) update: the Joseph form, since K is not the optimal gain
            H = np.zeros((m, x.size))
            H[:, nz] = Hs
            IKH = np.eye(x.size) - K @ H
            P = IKH @ self.P @ IKH.T + (K * var) @ K.T
        else:
            P = self.P - K @ PH.T  # optimal gain: P − K S Kᵀ = P − K (P Hᵀ)ᵀ
        if not (np.isfinite(step).all() and np.isfinite(P).all()):
            return RoundResult(0, gated)
        self.x, self.P = x, 0.5 * (P + P.T)
        self._wrap()
        self.counters["used"] += m
        return RoundResult(m, gated)

    def _linearise(
        self,
        x: FloatArray,
        i: int,
        cols: npt.NDArray[np.intp],
        off: FloatArray,
        var: FloatArray,
        poff: FloatArray | None = None,
    ) -> tuple[npt.NDArray[np.intp], FloatArray, FloatArray, FloatArray, FloatArray]:
        """The round linearised at ``x``: the state columns H touches (``nz``: the mover's
        x, y, θ and the peers' x, y, and θ with peer offsets), H on them, the predicted
        ranges, P Hᵀ and the innovation covariance S = H P Hᵀ + R."""
        if poff is None:
            nz = np.concatenate(([i, i + 1, i + 2], (cols[:, None] + _XY).ravel()))
            Hs, d = self._jacobian(x, i, cols, off)
        else:
            nz = np.concatenate(([i, i + 1, i + 2], (cols[:, None] + _XYT).ravel()))
            Hs, d = self._jacobian_moving(x, i, cols, off, poff)
        PH = self.P[:, nz] @ Hs.T
        S = Hs @ PH[nz]
        S[np.diag_indices(cols.size)] += var
        return nz, Hs, d, PH, S

    def _jacobian(
        self, x: FloatArray, i: int, cols: npt.NDArray[np.intp], off: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Ranges predicted at ``x`` and their Jacobian on the columns (mover x, y, θ, then each
        peer's x, y): (m, 3 + 2m).

        The offsets are the mover's odometry displacement turned into the team frame by its
        heading (o = R(θ) Δ), so ∂r/∂θ = −u·(J o). Leaving that column out makes a moving
        round look informative about the team's rotation, which ranges cannot observe: the
        filter then grows overconfident in its heading and drifts (measured in the leapfrog
        benchmark before this term: fusing moving rounds doubled the 50 m error)."""
        D = x[i : i + 2] - x[cols[:, None] + _XY] - off
        d = np.maximum(np.hypot(D[:, 0], D[:, 1]), 1e-9)
        U = D / d[:, None]
        m = cols.size
        Hs = np.zeros((m, 3 + 2 * m))
        Hs[:, :2] = U
        Hs[:, 2] = U[:, 0] * off[:, 1] - U[:, 1] * off[:, 0]
        # peer j's (x, y) in row j, columns 3 + 2j and 4 + 2j (flat indices of contiguous Hs)
        j = np.arange(m)
        at = (j * (3 + 2 * m) + 3 + 2 * j)[:, None] + _XY
        Hs.reshape(-1)[at.ravel()] = -U.ravel()
        return Hs, d

    def _jacobian_moving(
        self,
        x: FloatArray,
        i: int,
        cols: npt.NDArray[np.intp],
        off: FloatArray,
        poff: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`_jacobian` with moving peers: columns (mover x, y, θ, then each peer's x,
        y, θ), (m, 3 + 3m). The mover's part of the offset is off + poff = R(θ_i) Δ_i and the
        peer's is poff = R(θ_j) Δ_j, so ∂r/∂θ_i = −u·(J (off + poff)) and ∂r/∂θ_j = u·(J poff):
        a rotation of the whole team, headings included, leaves every range as it is."""
        D = x[i : i + 2] - x[cols[:, None] + _XY] - off
        d = np.maximum(np.hypot(D[:, 0], D[:, 1]), 1e-9)
        U = D / d[:, None]
        m = cols.size
        mine = off + poff
        Hs = np.zeros((m, 3 + 3 * m))
        Hs[:, :2] = U
        Hs[:, 2] = U[:, 0] * mine[:, 1] - U[:, 1] * mine[:, 0]
        j = np.arange(m)
        Hs[j, 3 + 3 * j] = -U[:, 0]
        Hs[j, 4 + 3 * j] = -U[:, 1]
        Hs[j, 5 + 3 * j] = -(U[:, 0] * poff[:, 1] - U[:, 1] * poff[:, 0])
        return Hs, d

    # -- pose constraints (the LiDAR aid) --------------------------------------------------------

    def update_pose_info(
        self, rid: int, z_pose: npt.ArrayLike, info: npt.ArrayLike, min_info: float = 1e-6
    ) -> int:
        """Fuse a measurement of robot ``rid``'s (x_m, y_m, theta_rad) given as its information
        matrix ``info`` (3, 3), which may be rank-deficient: a scan matched in a corridor fixes
        the cross-track position and the heading, not the along-track one. Only the
        eigen-directions with information above ``min_info`` are fused (H = Eᵀ, R = Λ⁻¹), and
        they are gated together on χ²(rank) 99.9 %. Returns the rank fused; 0 when nothing
        was informative, the input was not finite (counted ``dropped``) or the gate refused it
        (counted ``gated``)."""
        z = np.asarray(z_pose, dtype=np.float64).reshape(-1)
        A = np.asarray(info, dtype=np.float64)
        if z.shape != (3,) or A.shape != (3, 3):
            raise GeometryError(f"pose measurement needs (3,) and (3, 3), got {z.shape}, {A.shape}")
        if not (np.isfinite(z).all() and np.isfinite(A).all()):
            self.counters["dropped"] += 1
            return 0
        i = self._base(rid)
        lam, E = np.linalg.eigh(0.5 * (A + A.T))
        keep = lam > min_info
        r = int(keep.sum())
        if r == 0:
            return 0
        H3, R = E[:, keep].T, np.diag(1.0 / lam[keep])
        e = z - self.x[i : i + 3]
        e[2] = wrap_angle(float(e[2]))
        y = H3 @ e
        PH = self.P[:, i : i + 3] @ H3.T
        S = H3 @ PH[i : i + 3] + R
        if float(y @ np.linalg.solve(S, y)) > _CHI2_999[r]:
            self.counters["gated"] += 1
            return 0
        K = np.linalg.solve(S, PH.T).T
        self.x += K @ y
        P = self.P - K @ PH.T
        self.P = 0.5 * (P + P.T)
        self._wrap()
        self.counters["poses"] += 1
        return r

    # -- hand-over -------------------------------------------------------------------------------

    def state(self) -> tuple[tuple[int, ...], FloatArray, FloatArray]:
        """(ids, mean (5N,), covariance (5N, 5N)): what travels to the next mover."""
        return self.ids, self.x.copy(), self.P.copy()

    @classmethod
    def from_state(
        cls,
        ids: Iterable[int],
        mean: npt.ArrayLike,
        cov: npt.ArrayLike,
        noise: OdomNoise | None = None,
        gate_chi2: float = 10.83,
    ) -> TeamFilter:
        """Rebuild a filter from :meth:`state` (as received); bad shapes or values raise
        :class:`GeometryError` naming the problem."""
        ids_t = tuple(int(r) for r in ids)
        n = STATE * len(ids_t)
        x = np.asarray(mean, dtype=np.float64).reshape(-1)
        P = np.asarray(cov, dtype=np.float64)
        if len(set(ids_t)) != len(ids_t) or list(ids_t) != sorted(ids_t) or not ids_t:
            raise GeometryError(f"team state ids must be sorted and unique, got {ids_t}")
        if x.shape != (n,) or P.shape != (n, n):
            raise GeometryError(f"team state of {len(ids_t)} robots needs ({n},) and ({n}, {n})")
        if not (np.isfinite(x).all() and np.isfinite(P).all()):
            raise GeometryError("team state has non-finite values")
        if np.min(np.diag(P)) < 0.0 or float(np.max(np.abs(P - P.T))) > 1e-9 * max(
            1.0, float(np.max(np.abs(P)))
        ):
            raise GeometryError("team state covariance is not symmetric with a >= 0 diagonal")
        zero = np.zeros((3, 3))
        f = cls(dict.fromkeys(ids_t, (0.0, 0.0, 0.0)), dict.fromkeys(ids_t, zero), noise, gate_chi2)
        f.x, f.P = x.copy(), 0.5 * (P + P.T)
        f._wrap()
        return f

    def set_systematic(
        self, rid: int, bias_radps: float, bias_var: float, scale: float, scale_var: float
    ) -> None:
        """Replace one robot's gyro bias and wheel scale with its own estimates (measured while
        it stood, outside the joint filter), uncorrelated with the rest."""
        vals = (bias_radps, bias_var, scale, scale_var)
        if not all(math.isfinite(v) for v in vals) or bias_var < 0 or scale_var < 0:
            raise GeometryError(f"robot {rid}: bias/scale estimates must be finite, got {vals}")
        i = self._base(rid)
        for j, (v, var) in enumerate(((bias_radps, bias_var), (scale, scale_var)), start=3):
            self.P[i + j, :] = 0.0
            self.P[:, i + j] = 0.0
            self.P[i + j, i + j] = var
            self.x[i + j] = v

    def set_bias(self, rid: int, bias_radps: float, bias_var: float) -> None:
        """Replace one robot's gyro bias with its own estimate (it measures the bias while it
        stands, outside the joint filter), uncorrelated with the rest; its wheel scale stays
        the joint filter's, which only the fixes of its own windows inform."""
        if not (math.isfinite(bias_radps) and math.isfinite(bias_var)) or bias_var < 0:
            raise GeometryError(
                f"robot {rid}: gyro bias estimate must be finite, got {bias_radps}, {bias_var}"
            )
        j = self._base(rid) + 3
        self.P[j, :] = 0.0
        self.P[:, j] = 0.0
        self.P[j, j] = bias_var
        self.x[j] = bias_radps

    def with_robots(
        self,
        poses: Mapping[int, tuple[float, float, float]],
        covs: Mapping[int, npt.ArrayLike],
    ) -> TeamFilter:
        """This filter grown by the robots in ``poses`` (pose and (3, 3) covariance each, as
        their marginals are known), uncorrelated with the others; the robots already here keep
        their joint mean and covariance, cross-covariances included. Robots are never dropped:
        a robot that left stands where it stopped (or is gone), and its estimate stays the
        best the team has; rebuilding the whole state from marginals instead throws away
        every correlation, which under liveliness flaps cost the team its accuracy."""
        new = sorted(set(poses) - set(self.ids))
        if set(covs) < set(new):
            raise ConfigError("with_robots: every new robot needs a covariance")
        ids = tuple(sorted(set(self.ids) | set(new)))
        g = TeamFilter(
            {r: poses[r] if r in new else (0.0, 0.0, 0.0) for r in ids},
            {r: covs[r] if r in new else np.zeros((3, 3)) for r in ids},
            self.noise,
            self.gate_chi2,
        )
        old = np.concatenate([np.arange(g._base(r), g._base(r) + STATE) for r in self.ids])
        g.x[old] = self.x
        g.P[np.ix_(old, old)] = self.P
        g.counters = self.counters
        return g

    def refresh(
        self,
        rid: int,
        pose: tuple[float, float, float],
        cov: npt.ArrayLike,
        keep_heading: bool = False,
        slack_m: float = 0.05,
    ) -> bool:
        """Replace robot ``rid``'s block with a fresher estimate of it (``pose``, (3, 3)
        ``cov``) when this state's disagrees beyond chance: χ²(2) 99.9 % on the position with
        both covariances, and more than ``slack_m``. A state that missed a robot's window (a
        hand-over that came late) still holds where it was before it drove: ranged against
        that, the next mover would be pulled a window's drive off, and gating would then keep
        it there. ``keep_heading``: the report's heading is not known (another robot's pose
        report), so this state's stays. True when replaced."""
        i = self._base(rid)
        p = np.asarray(pose, dtype=np.float64).reshape(-1)
        c = np.asarray(cov, dtype=np.float64)
        if (
            p.shape != (3,)
            or c.shape != (3, 3)
            or not (np.isfinite(p).all() and np.isfinite(c).all())
        ):
            raise GeometryError(f"robot {rid}: a refresh needs a finite pose and (3, 3) covariance")
        e = self.x[i : i + 2] - p[:2]
        S = self.P[i : i + 2, i : i + 2] + c[:2, :2]
        try:
            d2 = float(e @ np.linalg.solve(S, e))
        except np.linalg.LinAlgError:
            d2 = math.inf
        if d2 <= _CHI2_999[2] or float(np.hypot(*e)) <= slack_m:
            return False
        if keep_heading:
            p[2] = self.x[i + 2]
            c = c.copy()
            c[2, :] = c[:, 2] = 0.0
            c[2, 2] = self.P[i + 2, i + 2]
        self.set_pose(rid, (float(p[0]), float(p[1]), float(p[2])), c)
        self.counters["refreshed"] += 1
        return True

    def set_pose(self, rid: int, pose: tuple[float, float, float], cov: npt.ArrayLike) -> None:
        """Replace one robot's pose (a re-initialised robot): uncorrelated with the rest."""
        i = self._base(rid)
        c = np.asarray(cov, dtype=np.float64)
        self.P[i : i + 3, :] = 0.0
        self.P[:, i : i + 3] = 0.0
        self.P[i : i + 3, i : i + 3] = 0.5 * (c + c.T)
        self.x[i : i + 3] = pose
        self.x[i + 2] = wrap_angle(float(pose[2]))


class TeamMember:
    """One robot's view of a :class:`TeamFilter`: the :class:`teamd.localize.Localizer`
    calls a daemon makes (``predict`` from raw odometry poses, ``pose``), ranges by peer id.

    ``max_odom_step_m``: a larger jump between odometry poses is a reset or glitch; it relatches
    and is counted (``odom_jumps``), as the Localizer does."""

    def __init__(self, team: TeamFilter, robot_id: int, max_odom_step_m: float = 1.0) -> None:
        if robot_id not in team:
            raise ConfigError(f"robot {robot_id} is not in the team filter {team.ids}")
        self.team = team
        self.robot_id = robot_id
        self._latch = OdometryLatch(max_odom_step_m)
        self._stamp = 0.0
        self._n_anchors = 0
        self.counters = {"odom_rejected": 0, "odom_jumps": 0, "odom_stale": 0}

    @property
    def pose(self) -> PoseEstimate:
        return self.team.pose(self.robot_id, self._stamp, self._n_anchors)

    def predict(self, odom: tuple[float, float, float], stamp_s: float) -> PoseEstimate:
        """Apply the odometry increment since the previous call (the first call latches)."""
        inc = self._latch.step(odom, stamp_s, self.counters)
        if self._latch.stamp_s == stamp_s:  # taken (not rejected, not stale)
            self._stamp = float(stamp_s)
        if inc is not None:
            self.team.predict(self.robot_id, *inc)
        return self.pose

    def update_peers(
        self,
        peers: Sequence[int],
        ranges_m: npt.ArrayLike,
        sigmas_m: npt.ArrayLike,
        stamp_s: float,
        offsets_xy: npt.ArrayLike | None = None,
        consider_peers: bool = False,
    ) -> PoseEstimate:
        res = self.team.update_ranges(
            self.robot_id, peers, ranges_m, sigmas_m, offsets_xy, consider_peers
        )
        self._stamp = float(stamp_s)
        self._n_anchors = res.used
        return self.pose
