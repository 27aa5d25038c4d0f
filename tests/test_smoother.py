"""Team smoother: a sliding-window pose graph over the robots' stops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teamd.errors import GeometryError
from teamd.smoother import SmootherSettings, Stop, TeamSmoother, odometry_increment


def _leapfrog(
    hops: int, range_sigma: float, seed: int, window: int = 24
) -> tuple[TeamSmoother, dict[int, np.ndarray], list[float]]:
    rng = np.random.default_rng(seed)
    sm = TeamSmoother(SmootherSettings(window_stops=window))
    true = {r: np.array([1.0 * r, 0.6 * (-1) ** r, 0.0]) for r in range(4)}
    for r in range(4):
        sm.add(Stop(r, 0, 0.0, tuple(true[r]), np.eye(3) * 1e-6))
    guess_err = []
    for hop in range(1, hops + 1):
        k = min(true, key=lambda q: true[q][0])
        lead = max(true.values(), key=lambda p: p[0])
        new = np.array([lead[0] + 1.0, -lead[1], 0.1 * rng.standard_normal()])
        inc = odometry_increment(true[k], new)
        true[k] = new
        ranges = tuple(
            (p, float(np.hypot(*(new[:2] - true[p][:2]))) + range_sigma * rng.standard_normal(),
             max(range_sigma, 1e-3))
            for p in true if p != k
        )  # fmt: skip
        guess = new + rng.normal(0.0, 0.05, 3)
        guess_err.append(float(np.hypot(*(guess[:2] - new[:2]))))
        sm.add(
            Stop(k, hop, float(hop), tuple(guess), np.eye(3) * 0.05**2, ranges, inc,
                 np.diag([1e-4, 1e-4, 1e-4]))
        )  # fmt: skip
        sm.solve()
    return sm, true, guess_err


def test_exact_ranges_and_odometry_recover_the_truth() -> None:
    sm, true, _ = _leapfrog(hops=12, range_sigma=0.0, seed=0)
    out = sm.solve()
    for rid, sp in out.items():
        assert np.allclose(sp.pose[:2], true[rid][:2], atol=2e-3), rid
        assert abs(math.remainder(sp.pose[2] - true[rid][2], 2 * math.pi)) < 2e-3


def test_smoothing_beats_the_initial_guesses_and_covers_the_error() -> None:
    sm, true, guess_err = _leapfrog(hops=30, range_sigma=0.03, seed=3)
    out = sm.solve()
    errs = [float(np.hypot(*(np.array(sp.pose[:2]) - true[r][:2]))) for r, sp in out.items()]
    assert max(errs) < 0.5 * float(np.mean(guess_err[-4:])) + 0.05
    nees = [
        float((np.array(sp.pose[:2]) - true[r][:2]) @ np.linalg.solve(sp.cov[:2, :2],
              np.array(sp.pose[:2]) - true[r][:2]))
        for r, sp in out.items()
    ]  # fmt: skip
    assert np.mean(nees) < 15.0


def test_window_slides_but_keeps_every_robots_latest_stop() -> None:
    sm, _, _ = _leapfrog(hops=20, range_sigma=0.03, seed=1, window=6)
    assert sm.n_nodes == 6
    assert set(sm.solve()) == {0, 1, 2, 3}


def test_malformed_stops_raise_and_unknown_peers_are_counted() -> None:
    sm = TeamSmoother()
    with pytest.raises(GeometryError, match="pose"):
        sm.add(Stop(0, 0, 0.0, (0.0, math.nan, 0.0), np.eye(3)))
    with pytest.raises(GeometryError, match="odom"):
        sm.add(Stop(0, 1, 0.0, (0.0, 0.0, 0.0), np.eye(3), (), (1.0, 0.0, 0.0), None))
    sm.add(Stop(0, 0, 0.0, (0.0, 0.0, 0.0), np.eye(3), ((7, 1.0, 0.1),)))
    assert sm.counters == {"stops": 1, "rejected_stops": 2, "dropped_ranges": 1}
    assert sm.solve()[0].pose == pytest.approx((0.0, 0.0, 0.0))


@given(
    st.tuples(*[st.floats(-20, 20)] * 2, st.floats(-3.1, 3.1)),
    st.tuples(*[st.floats(-20, 20)] * 2, st.floats(-3.1, 3.1)),
)
def test_odometry_increment_composes_back(
    a: tuple[float, float, float], b: tuple[float, float, float]
) -> None:
    dx, dy, dth = odometry_increment(a, b)
    c, s = math.cos(a[2]), math.sin(a[2])
    assert a[0] + c * dx - s * dy == pytest.approx(b[0], abs=1e-9)
    assert a[1] + s * dx + c * dy == pytest.approx(b[1], abs=1e-9)
    assert math.remainder(a[2] + dth - b[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
