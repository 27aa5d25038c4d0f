"""teamd.localize: properties of the trilateration, selection, initialization and Localizer."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from teamd.errors import ConfigError, GeometryError
from teamd.localize import (
    METHODS,
    Localizer,
    OdomNoise,
    RangeBias,
    average_ranges,
    crlb,
    gdop,
    heading_from_motion,
    initial_frame,
    select_anchors,
    trilaterate,
    trilaterate_batch,
)

coord = st.floats(-20.0, 20.0, allow_nan=False)
seeds = st.integers(0, 2**32 - 1)


def _geometry(seed: int, k: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Anchors spread around a point inside their hull-ish box (well conditioned)."""
    rng = np.random.default_rng(seed)
    anchors = rng.uniform(-10.0, 10.0, (k, d))
    point = rng.uniform(-4.0, 4.0, d)
    return anchors, point


def _well_conditioned(anchors: np.ndarray, point: np.ndarray) -> bool:
    dist = np.linalg.norm(anchors - point, axis=1)
    if dist.min() < 0.5:
        return False
    pairs = itertools.combinations(range(len(anchors)), 2)
    if min(np.linalg.norm(anchors[i] - anchors[j]) for i, j in pairs) < 0.5:
        return False
    d = anchors.shape[1]
    return gdop(anchors, point) < 3.0 and gdop(anchors[np.argsort(dist)[: d + 1]], point) < 5.0


# ---------------------------------------------------------------------------------------------
# exact ranges recover the point
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("d", [2, 3])
@given(seed=seeds, extra=st.integers(0, 4))
def test_exact_ranges_recover_point(method: str, d: int, seed: int, extra: int) -> None:
    anchors, point = _geometry(seed, d + 1 + extra, d)
    assume(_well_conditioned(anchors, point))
    ranges = np.linalg.norm(anchors - point, axis=1)
    fix = trilaterate(anchors, ranges, method=method, prior=point + 0.3)
    assert fix.position.shape == (d,)
    assert np.linalg.norm(fix.position - point) < 1e-6
    assert fix.residual_rms_m < 1e-6
    assert not fix.degenerate
    assert np.isfinite(fix.covariance).all()
    assert fix.method == method


@pytest.mark.parametrize("method", METHODS)
def test_batch_exact_and_matches_scalar(method: str) -> None:
    rng = np.random.default_rng(7)
    n, k = 300, 6
    A = rng.uniform(-10, 10, (n, k, 2))
    P = rng.uniform(-4, 4, (n, 2))
    R = np.linalg.norm(A - P[:, None], axis=-1)
    exact = trilaterate_batch(A, R, method=method)
    good = np.array([_well_conditioned(A[i], P[i]) for i in range(n)])
    assert good.sum() > 100
    assert np.abs(exact.positions - P)[good].max() < 1e-6
    noisy = R + rng.normal(0.0, 0.05, R.shape)
    batch = trilaterate_batch(A, noisy, method=method, iterations=10)
    for i in np.flatnonzero(good)[:40]:
        fix = trilaterate(A[i], noisy[i], method=method)
        if fix.twin is not None:
            continue  # flat rows: the batch has no prior to pick the same twin
        assert np.linalg.norm(fix.position - batch.positions[i]) < 1e-3
        np.testing.assert_allclose(fix.covariance, batch.covariances[i], rtol=1e-2, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# error grows with noise, and WLS sits on the CRLB
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["linear", "wls"])
@given(seed=seeds)
def test_error_grows_with_noise(method: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    anchors, point = _geometry(seed, 5, 2)
    assume(_well_conditioned(anchors, point))
    n = 400
    unit = rng.standard_normal((n, 5))  # common random numbers: only the scale changes
    true = np.linalg.norm(anchors - point, axis=1)
    rmse = []
    for sigma in (0.01, 0.05, 0.2):
        fix = trilaterate_batch(anchors, true + sigma * unit, method=method, sigmas=sigma)
        rmse.append(float(np.sqrt(np.mean(np.sum((fix.positions - point) ** 2, 1)))))
    assert rmse[0] < rmse[1] < rmse[2]
    assert 2.5 < rmse[1] / rmse[0] < 7.5


def test_wls_rmse_matches_crlb() -> None:
    rng = np.random.default_rng(3)
    anchors = np.array([[0.0, 0.0], [8.0, 0.5], [7.0, 7.0], [-1.0, 6.0], [3.5, -3.0]])
    point = np.array([3.0, 2.5])
    sigma = 0.1 / math.sqrt(10)
    true = np.linalg.norm(anchors - point, axis=1)
    noisy = true + rng.normal(0.0, sigma, (20000, 5))
    fix = trilaterate_batch(anchors, noisy, sigmas=sigma)
    rmse = float(np.sqrt(np.mean(np.sum((fix.positions - point) ** 2, 1))))
    bound = math.sqrt(np.trace(crlb(anchors, point, sigma)))
    assert 0.97 * bound <= rmse <= 1.1 * bound  # efficient: on the bound within sampling
    # the reported covariance is the bound at the solution
    np.testing.assert_allclose(fix.covariances.mean(0), crlb(anchors, point, sigma), rtol=0.02)


def test_crlb_spec_checks() -> None:
    """Spec §6.2: three anchors 120° apart give per-axis variance 2σ²/3; N uniform 4σ²/N."""
    sigma = 0.1
    ang = np.deg2rad([90.0, 210.0, 330.0])
    three = 5.0 * np.stack((np.cos(ang), np.sin(ang)), 1)
    np.testing.assert_allclose(np.diag(crlb(three, [0.0, 0.0], sigma)), [2 * sigma**2 / 3] * 2)
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = 4.0 * np.stack((np.cos(ang), np.sin(ang)), 1)
    assert math.isclose(np.trace(crlb(ring, [0.0, 0.0], sigma)), 4 * sigma**2 / 8)
    with pytest.raises(GeometryError, match="singular"):
        crlb([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], [5.0, 0.0], sigma)


# ---------------------------------------------------------------------------------------------
# degenerate input
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_too_few_anchors_raises(method: str) -> None:
    with pytest.raises(GeometryError, match="needs >= 3 anchors"):
        trilaterate([[0, 0], [1, 0]], [1.0, 1.0], method=method)
    with pytest.raises(GeometryError, match="needs >= 4 anchors"):
        trilaterate([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [1.0, 1.0, 1.0], method=method)


@pytest.mark.parametrize("method", METHODS)
def test_coincident_anchors_raise(method: str) -> None:
    with pytest.raises(GeometryError, match="coincide"):
        trilaterate([[0, 0], [3, 1], [0, 0]], [2.0, 2.0, 2.0], method=method)
    with pytest.raises(GeometryError, match="coincide"):
        trilaterate([[0, 0, 0], [3, 0, 0], [0, 3, 0], [3, 0, 0]], [2.0] * 4, method=method)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -0.5])
def test_bad_ranges_raise_naming_the_index(method: str, bad: float) -> None:
    with pytest.raises(GeometryError, match="range 2 is"):
        trilaterate([[0, 0], [5, 0], [0, 5], [5, 5]], [3.0, 4.0, bad, 4.0], method=method)
    with pytest.raises(GeometryError, match="anchor 1 is"):
        trilaterate([[0, 0], [math.nan, 0], [0, 5]], [3.0, 4.0, 4.0], method=method)


@given(
    point_x=st.floats(-3.0, 8.0),
    point_y=st.floats(0.5, 6.0),
    wobble=st.floats(0.0, 0.05),
    side=st.sampled_from([-1.0, 1.0]),
)
def test_corridor_mirror_twin_resolved_by_prior(
    point_x: float, point_y: float, wobble: float, side: float
) -> None:
    """Robots lined up in a corridor: the solution's mirror fits as well; the prior decides."""
    anchors = np.array([[0.0, 0.0], [2.5, wobble], [5.0, -wobble]])
    point = np.array([point_x, side * point_y])
    ranges = np.linalg.norm(anchors - point, axis=1)
    for method in METHODS:
        prior = point + np.array([0.4, -0.3 * side])
        fix = trilaterate(anchors, ranges, method=method, prior=prior)
        assert np.linalg.norm(fix.position - point) < 1e-3, method
        assert not fix.ambiguous
        blind = trilaterate(anchors, ranges, method=method)
        assert np.isfinite(blind.covariance).all()
        if wobble == 0.0:
            # exact line: both twins fit exactly, so without a prior it must say so honestly
            assert blind.ambiguous
            assert blind.degenerate
            assert blind.twin is not None
            assert {round(blind.position[1], 6), round(blind.twin[1], 6)} == {
                round(point[1], 6),
                round(-point[1], 6),
            }
            across = blind.covariance[1, 1]
            assert across >= point[1] ** 2 * 4 * 0.99  # spans the distance to the twin


def test_point_on_the_anchor_line_is_flagged_with_inflated_covariance() -> None:
    anchors = np.array([[0.0, 0.0], [2.0, 0.0], [5.0, 0.0]])
    point = np.array([3.0, 0.0])
    fix = trilaterate(anchors, np.linalg.norm(anchors - point, axis=1))
    assert fix.degenerate
    assert np.linalg.norm(fix.position - point) < 1e-6
    # across the line the ranges only bound the position by the nearest circle (1 m)
    assert 0.9 < fix.covariance[1, 1] < 1.5
    assert fix.covariance[0, 0] < 0.01


@given(
    anchors=st.lists(st.tuples(coord, coord), min_size=3, max_size=7),
    ranges=st.lists(st.floats(0.0, 50.0), min_size=7, max_size=7),
    method=st.sampled_from(METHODS),
)
def test_never_nan_on_arbitrary_input(
    anchors: list[tuple[float, float]], ranges: list[float], method: str
) -> None:
    A = np.array(anchors)
    r = np.array(ranges[: len(anchors)])
    try:
        fix = trilaterate(A, r, method=method)
    except GeometryError:
        return
    assert np.isfinite(fix.position).all()
    assert np.isfinite(fix.covariance).all()
    assert np.all(np.linalg.eigvalsh(fix.covariance) > 0)
    assert math.isfinite(fix.residual_rms_m)


def test_batch_flags_bad_rows_without_nan() -> None:
    A = np.tile(np.array([[0.0, 0.0], [6.0, 0.0], [0.0, 6.0], [6.0, 6.0]]), (4, 1, 1))
    R = np.array(
        [
            [4.243, 4.243, 4.243, 4.243],
            [np.nan, 4.243, np.nan, np.nan],  # one usable range
            [4.243, -1.0, 4.243, np.inf],  # two usable
            [4.243, 4.243, np.nan, 4.243],  # three usable: still a fix
        ]
    )
    for method in METHODS:
        out = trilaterate_batch(A, R, method=method)
        assert np.isfinite(out.positions).all()
        assert np.isfinite(out.covariances).all()
        assert out.degenerate.tolist() == [False, True, True, False], method
        assert out.n_used.tolist() == [3 if method == "centroid" else 4, 1, 2, 3]
        # centroid: two of the circles are nearly tangent, so rounding moves a corner by 6 cm
        assert np.linalg.norm(out.positions[3] - 3.0) < (0.03 if method == "centroid" else 0.005)


# ---------------------------------------------------------------------------------------------
# NLOS rejection
# ---------------------------------------------------------------------------------------------


def test_robust_rejects_one_nlos_anchor() -> None:
    rng = np.random.default_rng(11)
    n, k, sigma = 2000, 6, 0.1 / math.sqrt(10)
    ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
    A = 8.0 * np.stack((np.cos(ang), np.sin(ang)), 1)
    P = rng.uniform(-3, 3, (n, 2))
    R = np.linalg.norm(A - P[:, None], axis=-1) + rng.normal(0, sigma, (n, k))
    R[np.arange(n), rng.integers(0, k, n)] += rng.uniform(0.5, 2.0, n)
    errs = {}
    for method in ("wls", "robust"):
        out = trilaterate_batch(A, R, method=method, sigmas=sigma)
        errs[method] = float(np.sqrt(np.mean(np.sum((out.positions - P) ** 2, 1))))
    clean = np.mean([np.trace(crlb(np.delete(A, 0, 0), p, sigma)) for p in P[:200]])
    assert errs["robust"] < 1.5 * math.sqrt(clean)
    assert errs["wls"] > 3 * errs["robust"]
    for i in range(20):  # the scalar path drops the same anchor
        fix = trilaterate(A, R[i], sigmas=sigma, method="robust")
        assert len(fix.anchors_used) == k - 1
        assert np.linalg.norm(fix.position - P[i]) < 0.2


def test_robust_keeps_short_ranges() -> None:
    """NLOS lengthens ranges; a short outlier is not what robust is for (kept, one-sided)."""
    A = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 8.0], [0.0, 8.0], [4.0, -4.0]])
    p = np.array([3.0, 3.0])
    r = np.linalg.norm(A - p, axis=1)
    r[2] += 1.5
    assert 2 not in trilaterate(A, r, method="robust", sigmas=0.03).anchors_used


# ---------------------------------------------------------------------------------------------
# anchor selection
# ---------------------------------------------------------------------------------------------


@given(seed=seeds, n=st.integers(3, 30), k=st.integers(1, 5))
def test_select_nearest_matches_sorting(seed: int, n: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    C = rng.uniform(-10, 10, (n, 2))
    C[rng.random(n) < 0.2] = np.nan
    p = rng.uniform(-5, 5, 2)
    got = select_anchors(p, C, k)
    usable = [i for i in np.argsort(np.linalg.norm(C - p, axis=1)) if np.isfinite(C[i]).all()]
    assert got.tolist() == usable[:k]


def test_select_gdop_prefers_spread_anchors() -> None:
    C = np.array([[1.0, 0.0], [1.1, 0.2], [1.2, -0.2], [-3.0, 0.1], [0.0, 3.5], [0.5, -3.0]])
    p = np.zeros(2)
    near = select_anchors(p, C, 3)
    best = select_anchors(p, C, 3, prefer="gdop", pool=6)
    assert near.tolist() == [0, 1, 2]
    assert gdop(C[best], p) < 0.5 * gdop(C[near], p)
    # coincident candidates count once
    assert select_anchors(p, np.array([[1.0, 0], [1.0, 0], [2.0, 0]]), 3).tolist() == [0, 2]


# ---------------------------------------------------------------------------------------------
# averaging
# ---------------------------------------------------------------------------------------------


def test_average_ranges_trims_outliers_and_spread_is_sigma() -> None:
    rng = np.random.default_rng(5)
    samples = 4.0 + rng.normal(0, 0.1, 10)
    samples[3] = 9.0  # one multipath spike
    mean, spread = average_ranges(samples)
    assert abs(mean - 4.0) < 0.1
    assert 0.02 < spread < 0.25
    means, spreads = zip(
        *(average_ranges(4.0 + rng.normal(0, 0.1, 10)) for _ in range(3000)), strict=False
    )
    assert abs(float(np.mean(spreads)) - 0.1) < 0.02
    assert abs(float(np.std(means)) - 0.1 / math.sqrt(10)) < 0.01
    # quantised to 0.01 m with most samples equal: MAD is 0, spread falls back to the std
    assert average_ranges([2.0] * 7 + [2.01, 1.99, 2.02])[1] > 0.0
    assert average_ranges([3.0]) == (3.0, 0.0)
    with pytest.raises(ValueError, match="no finite"):
        average_ranges([])
    with pytest.raises(ValueError, match="no finite"):
        average_ranges([math.nan])
    with pytest.raises(ValueError, match="trim"):
        average_ranges([1.0], trim=0.5)


# ---------------------------------------------------------------------------------------------
# initialization
# ---------------------------------------------------------------------------------------------


def _to_team_frame(P: np.ndarray) -> np.ndarray:
    """Express true positions in the paper's gauge: 0 at origin, 1 on +y, 2 at x > 0."""
    Q = P - P[0]
    ang = math.pi / 2 - math.atan2(Q[1, 1], Q[1, 0])
    c, s = math.cos(ang), math.sin(ang)
    Q = Q @ np.array([[c, s], [-s, c]])
    if Q[2, 0] < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


@given(seed=seeds, n=st.integers(3, 8))
def test_initial_frame_exact(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    P = rng.uniform(-6, 6, (n, 2))
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    Q = _to_team_frame(P)
    assume(abs(Q[2, 0]) > 0.3 and D[np.triu_indices(n, 1)].min() > 0.3)
    assume(all(_well_conditioned(Q[:i], Q[i]) for i in range(3, n)))
    got = initial_frame(D)
    assert got[0].tolist() == [0.0, 0.0]
    assert got[1, 0] == 0.0
    assert got[1, 1] > 0
    assert got[2, 0] > 0
    np.testing.assert_allclose(got, Q, atol=1e-6)


def test_initial_frame_noisy_refinement_and_missing_pairs() -> None:
    rng = np.random.default_rng(2)
    P = np.array([[0.0, 0.0], [0.0, 5.0], [4.0, 2.0], [5.0, 6.0], [-3.0, 3.0], [2.0, -3.0]])
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    seed_err, ref_err, seed_res, ref_res = [], [], [], []
    iu = np.triu_indices(len(P), 1)
    for _ in range(30):
        N = D + rng.normal(0, 0.05, D.shape)
        S, Rf = initial_frame(N, refine=False), initial_frame(N)
        sym = 0.5 * (N + N.T)
        for est, err, res in ((S, seed_err, seed_res), (Rf, ref_err, ref_res)):
            err.append(np.sqrt(np.mean((est - P) ** 2)))
            fit = np.linalg.norm(est[:, None] - est[None], axis=-1)
            res.append(np.sqrt(np.mean((fit - sym)[iu] ** 2)))
    # the refinement fits every measured pair, not just each robot's first three
    assert np.mean(ref_res) < 0.8 * np.mean(seed_res)
    assert np.mean(ref_err) < np.mean(seed_err)
    D2 = D.copy()
    D2[4, 5] = D2[5, 4] = np.nan
    D2[3, 5] = np.nan  # one direction missing: the other is used
    np.testing.assert_allclose(initial_frame(D2), P, atol=1e-6)
    with pytest.raises(GeometryError, match="collinear"):
        initial_frame(
            np.linalg.norm(
                np.array([[0, 0], [0, 2], [0, 5.0]])[:, None]
                - np.array([[0, 0], [0, 2], [0, 5.0]])[None],
                axis=-1,
            )
        )
    D3 = D.copy()
    D3[5, :3] = D3[:3, 5] = np.nan
    D3[5, 3] = D3[3, 5] = np.nan
    with pytest.raises(GeometryError, match=r"robots \[5\]"):
        initial_frame(D3)


def test_heading_from_motion() -> None:
    assert math.isclose(heading_from_motion([1.0, 1.0], [1.0, 3.0]), math.pi / 2)
    assert math.isclose(heading_from_motion([0.0, 0.0], [-1.0, -1.0]), -3 * math.pi / 4)
    with pytest.raises(GeometryError, match="not observable"):
        heading_from_motion([0.0, 0.0], [0.01, 0.0])


def test_range_bias_per_pair_and_per_radio() -> None:
    rng = np.random.default_rng(4)
    radio_bias = {0: 0.05, 1: 0.12, 2: 0.08, 3: 0.02}
    P = {i: rng.uniform(-5, 5, 2) for i in radio_bias}
    pair = RangeBias("pair")
    radio = RangeBias("radio")
    for i, j in itertools.combinations(radio_bias, 2):
        true = float(np.linalg.norm(P[i] - P[j]))
        meas = true + radio_bias[i] + radio_bias[j] + rng.normal(0, 0.05, 40)
        for b in (pair, radio):
            b.add(i, j, meas, true)
    for b in (pair, radio):
        b.fit()
    for i, j in itertools.combinations(radio_bias, 2):
        want = radio_bias[i] + radio_bias[j]
        assert abs(pair.bias(j, i) - want) < 0.03
        assert abs(radio.bias(i, j) - want) < 0.02
    assert float(pair.correct(0, 1, 5.17)) == pytest.approx(5.17 - pair.bias(0, 1))
    np.testing.assert_allclose(
        pair.correct_many(0, [1, 2], [3.0, 4.0]), [3.0 - pair.bias(0, 1), 4.0 - pair.bias(0, 2)]
    )
    with pytest.raises(ConfigError):
        RangeBias("per-antenna")  # type: ignore[arg-type]


def test_range_bias_from_known_positions() -> None:
    P = np.array([[0.0, 0.0], [0.0, 4.0], [3.0, 1.0]])
    D = np.linalg.norm(P[:, None] - P[None], axis=-1) + 0.15
    b = RangeBias("global")
    b.add_known_positions([10, 11, 12], P, D)
    b.fit()
    assert b.bias(10, 99) == pytest.approx(0.15)


# ---------------------------------------------------------------------------------------------
# Localizer
# ---------------------------------------------------------------------------------------------

ANCHORS = np.array([[-4.0, -4.0], [5.0, -4.0], [5.0, 5.0], [-4.0, 5.0]])


def test_unknown_estimator_or_method_is_config_error() -> None:
    with pytest.raises(ConfigError, match="estimator"):
        Localizer((0.0, 0.0, 0.0), estimator="particle")
    with pytest.raises(ConfigError, match="method"):
        Localizer((0.0, 0.0, 0.0), estimator="fix", method="lsq")
    with pytest.raises(ConfigError, match="OdomNoise"):
        OdomNoise(along_var_per_m=-1.0)


@given(steps=st.lists(st.tuples(st.floats(0, 0.2), st.floats(-0.3, 0.3)), min_size=1, max_size=30))
def test_predict_composes_odometry_and_covariance_grows(steps: list[tuple[float, float]]) -> None:
    start = (1.0, 2.0, 0.7)
    loc = Localizer(start, estimator="fix")
    odom = np.array([10.0, -3.0, 2.0])  # its own frame, unrelated to the team frame
    loc.predict(tuple(odom), 0.0)  # latches
    truth = np.array(start)
    last_trace = np.trace(loc.pose.covariance)
    for i, (v, w) in enumerate(steps):
        for state in (odom, truth):
            state[0] += v * math.cos(state[2])
            state[1] += v * math.sin(state[2])
            state[2] += w
        est = loc.predict(tuple(odom), float(i + 1))
        assert trace_ge(est.covariance, last_trace)
        last_trace = np.trace(est.covariance)
    est = loc.pose
    assert math.hypot(est.x_m - truth[0], est.y_m - truth[1]) < 1e-9
    assert abs(math.remainder(est.theta_rad - truth[2], 2 * math.pi)) < 1e-9
    assert loc.counters["predictions"] == len(steps)


def trace_ge(cov: np.ndarray, last: float) -> bool:
    return bool(np.trace(cov) >= last - 1e-12)


def test_fallback_and_dropped_rows_are_counted() -> None:
    for estimator in ("paper", "fix", "ekf"):
        loc = Localizer((0.45, 0.22, 0.0), estimator=estimator)
        truth = np.array([0.5, 0.2])
        r = np.linalg.norm(ANCHORS - truth, axis=1)
        r[1] = np.nan
        r[2] = -1.0
        est = loc.update_ranges(ANCHORS, r, None, 1.0)
        assert est.source == "odometry"
        assert loc.counters["rejected_ranges"] == 2
        assert loc.counters["fallbacks"] == 1
        r = np.linalg.norm(ANCHORS - truth, axis=1)
        est = loc.update_ranges(ANCHORS, r, np.full(4, 0.03), 2.0)
        assert est.source == "fix"
        assert est.n_anchors >= 3
        assert np.linalg.norm(est.xy - truth) < 0.05, estimator
        assert loc.counters["fixes"] == 1
        assert np.isfinite(est.covariance).all()


def test_empty_round_is_a_fallback() -> None:
    loc = Localizer((0.0, 0.0, 0.0), estimator="fix")
    est = loc.update_ranges(np.array([]), np.array([]), np.array([]), 1.0, anchor_cov=np.array([]))
    assert est.source == "odometry"
    assert loc.counters["fallbacks"] == 1
    assert select_anchors([0.0, 0.0], np.array([]), 3).tolist() == []


def test_odometry_jump_relatches() -> None:
    loc = Localizer((0.0, 0.0, 0.0))
    loc.predict((0.0, 0.0, 0.0), 0.0)
    loc.predict((0.1, 0.0, 0.0), 0.1)
    loc.predict((50.0, 0.0, 0.0), 0.2)  # controller rebooted: odometry restarted elsewhere
    est = loc.predict((50.1, 0.0, 0.0), 0.3)
    assert loc.counters["odom_jumps"] == 1
    assert est.x_m == pytest.approx(0.2)
    loc.predict((math.nan, 0.0, 0.0), 0.4)
    assert loc.counters["odom_rejected"] == 1


def test_an_odometry_reading_older_than_the_last_is_skipped() -> None:
    # two readers (the odometry task and a ranging round) may hand in their readings out of
    # order: the older one must neither move the pose back nor count the way twice
    loc = Localizer((0.0, 0.0, 0.0))
    loc.predict((0.0, 0.0, 0.0), 0.0)
    loc.predict((0.2, 0.0, 0.0), 0.2)
    assert loc.predict((0.1, 0.0, 0.0), 0.1).x_m == pytest.approx(0.2)
    assert loc.predict((0.3, 0.0, 0.0), 0.3).x_m == pytest.approx(0.3)
    assert (loc.counters["odom_rejected"], loc.counters["odom_jumps"]) == (0, 0)
    assert loc.counters["odom_stale"] == 1


# matches _drive's odometry: 3 % scale noise, 0.02 rad/m heading bias, 0.016 rad/√m noise
ODOM_NOISE = OdomNoise(
    along_var_per_m=0.01**2,
    across_var_per_m=0.005**2,
    turn_var_per_rad=0.01**2,
    drift_var_per_m=0.03**2,
)


def _drive(
    estimator: str, seed: int, heading_error: float = 0.0, steps: int = 300
) -> tuple[float, float]:
    """A robot drives a loop with drifting odometry among 4 standing anchors, ranging at 2 Hz.
    Returns (position RMSE, final |heading error|)."""
    rng = np.random.default_rng(seed)
    truth = np.array([0.0, 0.0, 0.3])
    odom = np.zeros(3)
    loc = Localizer(
        (0.0, 0.0, 0.3 + heading_error),
        estimator=estimator,
        initial_cov=np.diag([0.01, 0.01, max(heading_error, 0.05) ** 2]),
        odom_noise=ODOM_NOISE,
    )
    loc.predict(tuple(odom), 0.0)
    sq = []
    for i in range(1, steps + 1):
        v, w = 0.1, 0.12 * math.sin(i / 40.0)
        truth += (v * math.cos(truth[2]), v * math.sin(truth[2]), w)
        v_o, w_o = v * (1 + rng.normal(0, 0.03)), w + 0.002 + rng.normal(0, 0.005)  # drift
        odom += (v_o * math.cos(odom[2]), v_o * math.sin(odom[2]), w_o)
        loc.predict(tuple(odom), i * 0.5)
        if i % 5 == 0:
            sigma = 0.1 / math.sqrt(10)
            r = np.linalg.norm(ANCHORS - truth[:2], axis=1) + rng.normal(0, sigma, 4)
            if rng.random() < 0.2:
                r[rng.integers(0, 4)] += rng.uniform(0.5, 1.5)  # NLOS
            loc.update_ranges(ANCHORS, r, np.full(4, sigma), i * 0.5, moving=True)
        sq.append(float(np.sum((loc.pose.xy - truth[:2]) ** 2)))
    return math.sqrt(float(np.mean(sq))), abs(
        math.remainder(loc.pose.theta_rad - truth[2], 2 * math.pi)
    )


def test_heading_corrected_from_fixes_while_driving() -> None:
    for estimator in ("fix", "ekf"):
        _, heading = _drive(estimator, seed=1, heading_error=0.4)
        assert heading < 0.08, estimator
    loc_free = Localizer((0.0, 0.0, 0.0), estimator="fix", heading_correction=False)
    assert not loc_free.heading_correction


def test_ekf_beats_paper_on_synthetic_loop() -> None:
    rmse = {e: np.mean([_drive(e, seed=s)[0] for s in range(3)]) for e in ("paper", "fix", "ekf")}
    # 20 % of the rounds carry an NLOS range: the fix estimators take it, the EKF gates it
    assert rmse["ekf"] < 0.3 * min(rmse["fix"], rmse["paper"])
    assert rmse["ekf"] < 0.05


def test_ekf_recovers_from_a_wrong_prior() -> None:
    loc = Localizer((0.0, 0.0, 0.0), estimator="ekf", initial_cov=np.diag([1e-4, 1e-4, 1e-4]))
    truth = np.array([3.0, 2.0])
    r = np.linalg.norm(ANCHORS - truth, axis=1)
    est = loc.update_ranges(ANCHORS, r, np.full(4, 0.03), 1.0)
    assert loc.counters["resets"] == 1
    assert np.linalg.norm(est.xy - truth) < 0.05


def test_anchor_covariance_inflates_fix_covariance() -> None:
    truth = np.array([0.5, 0.5])
    r = np.linalg.norm(ANCHORS - truth, axis=1)
    a = Localizer((0.5, 0.5, 0.0), estimator="fix")
    b = Localizer((0.5, 0.5, 0.0), estimator="fix")
    ea = a.update_ranges(ANCHORS, r, np.full(4, 0.03), 1.0)
    eb = b.update_ranges(
        ANCHORS, r, np.full(4, 0.03), 1.0, anchor_cov=np.tile(np.eye(2) * 0.04, (4, 1, 1))
    )
    assert np.trace(eb.covariance[:2, :2]) > 10 * np.trace(ea.covariance[:2, :2])


def test_reset_and_pose_is_read_only() -> None:
    loc = Localizer((0.0, 0.0, 0.0))
    loc.reset((1.0, 2.0, 4.0), np.eye(3) * 0.1, 5.0, source="fix")
    pose = loc.pose
    assert (pose.x_m, pose.y_m, pose.source, pose.stamp_s) == (1.0, 2.0, "fix", 5.0)
    assert pose.theta_rad == pytest.approx(4.0 - 2 * math.pi)
    with pytest.raises(ValueError, match="read-only"):
        pose.covariance[0, 0] = 1.0
    with pytest.raises(ConfigError):
        loc.reset((0.0, math.nan, 0.0), np.eye(3), 0.0)


# --- fusing estimator (ekf): drift-bounded cooperative localisation ---------------------------


def _ring_anchors(k: int = 4, radius: float = 4.0) -> np.ndarray:
    ang = np.linspace(0.0, 2.0 * math.pi, k, endpoint=False) + 0.2
    return np.stack((radius * np.cos(ang), radius * np.sin(ang)), 1)


def test_ekf_known_motion_and_exact_ranges_recover_the_truth() -> None:
    anchors = _ring_anchors()
    loc = Localizer((0.0, 0.0, 0.0), estimator="ekf", initial_cov=np.diag([1e-4, 1e-4, 1e-4]))
    truth = np.zeros(3)
    loc.predict((0.0, 0.0, 0.0), 0.0)
    for i in range(1, 41):  # an arc at 0.2 m/s, exact odometry, exact ranges every second
        truth += (0.01 * math.cos(truth[2]), 0.01 * math.sin(truth[2]), 0.005)
        loc.predict(tuple(truth), 0.05 * i)
        if i % 20 == 0:
            r = np.linalg.norm(anchors - truth[:2], axis=1)
            loc.update_ranges(anchors, r, np.full(4, 0.02), 0.05 * i)
    est = loc.pose
    assert math.hypot(est.x_m - truth[0], est.y_m - truth[1]) < 1e-3
    assert abs(math.remainder(est.theta_rad - truth[2], 2 * math.pi)) < 1e-3
    assert loc.counters["fixes"] == 2


def test_ekf_inflated_anchor_covariance_lowers_its_weight() -> None:
    anchors = _ring_anchors()
    truth = np.array([0.4, -0.3])
    r = np.linalg.norm(anchors - truth, axis=1)
    wrong = anchors.copy()
    wrong[0] += (0.25, 0.0)  # this anchor's published position is 0.25 m off
    errs = []
    for var in (1e-4, 0.25):
        cov = np.tile(np.eye(2) * 1e-4, (4, 1, 1))
        cov[0] = np.eye(2) * var
        loc = Localizer((0.4, -0.3, 0.0), estimator="ekf", initial_cov=np.eye(3) * 1.0)
        est = loc.update_ranges(wrong, r, np.full(4, 0.02), 1.0, anchor_cov=cov)
        errs.append(float(np.linalg.norm(est.xy - truth)))
    assert errs[1] < 0.2 * errs[0]
    assert errs[0] > 0.05


def test_ekf_rejects_an_nlos_range_on_its_innovation() -> None:
    anchors = _ring_anchors(5)
    truth = np.array([0.5, 0.2])
    r = np.linalg.norm(anchors - truth, axis=1)
    r[2] += 0.8  # NLOS: a positive bias far outside the predicted spread
    loc = Localizer((0.52, 0.21, 0.0), estimator="ekf", initial_cov=np.diag([4e-4, 4e-4, 1e-3]))
    est = loc.update_ranges(anchors, r, np.full(5, 0.03), 1.0)
    assert loc.counters["gated_ranges"] == 1
    assert np.linalg.norm(est.xy - truth) < 0.03
    plain = Localizer((0.52, 0.21, 0.0), estimator="ekf", gate_chi2=1e9)
    bad = plain.update_ranges(anchors, r, np.full(5, 0.03), 1.0)
    assert np.linalg.norm(bad.xy - truth) > 0.1


def test_ekf_estimates_gyro_bias_standing_still() -> None:
    bias = math.radians(0.05)
    loc = Localizer((1.0, 2.0, 0.3), estimator="ekf")
    for i in range(1201):  # 60 s standing, odometry heading drifting by the bias alone
        loc.predict((0.0, 0.0, bias * 0.05 * i), 0.05 * i)
    assert loc.gyro_bias_radps == pytest.approx(bias, rel=0.02)
    assert loc.pose.theta_rad == pytest.approx(0.3, abs=1e-4)
    assert loc.counters["zupts"] == 1200


def test_mark_stop_returns_the_corrected_motion_and_a_growing_covariance() -> None:
    loc = Localizer((0.0, 0.0, 0.0), estimator="ekf")
    loc.predict((0.0, 0.0, 0.0), 0.0)
    loc.mark_stop()
    for i in range(1, 101):  # 1 m straight along the odometry x axis
        loc.predict((0.01 * i, 0.0, 0.0), 0.05 * i)
    inc, cov = loc.mark_stop()
    assert inc == pytest.approx((1.0, 0.0, 0.0), abs=1e-9)
    assert cov[1, 1] > 0.0
    # 1 m over 5 s with the IMU heading: the gyro's angle random walk only
    assert cov[2, 2] == pytest.approx(OdomNoise().gyro_noise_radps ** 2 * 5.0, rel=1e-6)
    assert loc.mark_stop()[0] == (0.0, 0.0, 0.0)


def test_ekf_intersection_is_never_more_confident_than_plain() -> None:
    anchors = _ring_anchors()
    truth = np.array([0.3, 0.1])
    r = np.linalg.norm(anchors - truth, axis=1)
    cov = np.tile(np.eye(2) * 0.01, (4, 1, 1))
    out = []
    for intersect in (False, True):
        loc = Localizer((0.3, 0.1, 0.0), estimator="ekf", intersect=intersect)
        for t in range(5):  # the same anchors five times: their errors are not independent
            est = loc.update_ranges(anchors, r, np.full(4, 0.03), float(t), anchor_cov=cov)
        out.append(float(np.trace(est.covariance[:2, :2])))
    assert out[1] > 2.0 * out[0]
