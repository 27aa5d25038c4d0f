"""Drift of the team over a leapfrog traverse (teamd.sim.leapfrog): seeded, short runs.

The issue's error budget (``drift_params``: 1 % wheel scale, gyro bias 0.05 °/s, UWB σ 0.1 m,
IMU heading), known initial poses, 20 m of progress. Bounds are from measured runs (seeds 0, 1;
benchmarks/leapfrog.py gives the long ones, which README quotes).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from teamd.errors import ConfigError
from teamd.localize import Localizer
from teamd.sim.leapfrog import (
    LeapfrogConfig,
    LeapfrogResult,
    SmootherObserver,
    drift_params,
    run_leapfrog,
)

# six 20 m traverses in the module fixture: ~70 s on a loaded 2-core machine, more under load
pytestmark = pytest.mark.timeout(900)

INIT_COV = np.diag([0.01**2, 0.01**2, math.radians(0.1) ** 2])


def _run(estimator: str, seed: int, intersect: bool = False, **kw: object) -> LeapfrogResult:
    cfg = LeapfrogConfig(estimator=estimator, seed=seed, progress_m=20.0, params=drift_params())
    kind = "ekf" if estimator == "team" else estimator

    def make(rid: int, pose: tuple[float, float, float]) -> Localizer:
        return Localizer(pose, estimator=kind, initial_cov=INIT_COV, intersect=intersect)

    return run_leapfrog(cfg, make, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def corridor() -> dict[str, list[LeapfrogResult]]:
    return {est: [_run(est, s) for s in (0, 1)] for est in ("paper", "ekf", "team")}


def test_fusion_beats_the_paper_estimator_in_the_corridor(
    corridor: dict[str, list[LeapfrogResult]],
) -> None:
    paper = [r.final_worst_m for r in corridor["paper"]]
    # measured (seeds 0, 1): paper 0.80, 2.47 m; ekf 0.061, 0.013 m; team 0.067, 0.045 m
    for est in ("ekf", "team"):
        fused = [r.final_worst_m for r in corridor[est]]
        assert max(fused) < 0.15, (est, fused)
        assert np.mean(fused) < 0.1 * np.mean(paper), (est, fused, paper)


def test_the_team_filter_covariance_covers_its_error(
    corridor: dict[str, list[LeapfrogResult]],
) -> None:
    team = corridor["team"]
    # measured NEES mean 0.87, 0.91 (2-D: 2 if exact), none above the χ²(2) 95 % quantile;
    # the per-robot EKF's was 14.2 and 2.8 with 60 % and 10 % above it
    for r in team:
        assert 0.3 < r.nees_mean < 2.5, r.nees_mean
        assert r.nees_outside <= 0.05, r.nees_outside
    assert max(r.nees_outside for r in corridor["ekf"]) > 0.2


def test_the_harness_is_deterministic_and_paired(
    corridor: dict[str, list[LeapfrogResult]],
) -> None:
    again = _run("paper", 0)
    first = corridor["paper"][0]
    assert again.worst_err_m == first.worst_err_m
    assert again.hops == first.hops == corridor["ekf"][0].hops == corridor["team"][0].hops
    assert first.failed_hops == 0
    assert first.progress_m[-1] == pytest.approx(20.0)


def test_gyro_bias_is_learnt_while_standing(corridor: dict[str, list[LeapfrogResult]]) -> None:
    r = corridor["ekf"][0]
    assert r.counters["zupts"] > 1000
    assert r.counters["fixes"] > 100


def test_intersection_keeps_the_covariance_closer_to_the_error(
    corridor: dict[str, list[LeapfrogResult]],
) -> None:
    sci = _run("ekf", 0, intersect=True)
    plain = corridor["ekf"][0]
    # measured: NEES mean 1.0 with intersection, 14.2 without (seed 0, 20 m); error 0.15 m
    assert sci.nees_mean < 0.3 * plain.nees_mean, (sci.nees_mean, plain.nees_mean)
    assert sci.nees_mean < 3.0
    assert sci.final_worst_m < 0.3


def test_smoother_in_the_loop_runs_and_bounds_the_error() -> None:
    obs = SmootherObserver()
    r = _run("ekf", 0, observer=obs)
    assert obs.smoother.solves == r.hops
    assert r.final_worst_m < 0.2  # measured 0.093 m


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ConfigError, match="4 robots"):
        LeapfrogConfig(n_robots=3)
    with pytest.raises(ConfigError, match="ahead_m"):
        LeapfrogConfig(ahead_m=0.0)
    assert np.isfinite(drift_params().gyro_bias_radps)
