"""Drift of the team over a leapfrog traverse (teamd.sim.leapfrog): seeded, short runs.

Bounds are from measured runs (benchmarks/leapfrog.py gives the long ones). The corridor runs
use the issue note's heading budget (about 1° of odometry heading noise per hop: wheel-travel
variance 1e-6 m²/m), where the fusion's advantage is clear after 20 m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from teamd.errors import ConfigError
from teamd.localize import Localizer, OdomNoise
from teamd.sim.leapfrog import (
    LeapfrogConfig,
    LeapfrogResult,
    SmootherObserver,
    drift_params,
    run_leapfrog,
)

WHEEL_VAR = 1e-6
NOISE = OdomNoise(
    along_var_per_m=WHEEL_VAR / 2,
    turn_var_per_rad=WHEEL_VAR / 0.16,
    drift_var_per_m=2 * WHEEL_VAR / 0.0256,
)


def _run(estimator: str, seed: int, intersect: bool = False, **kw: object) -> LeapfrogResult:
    cfg = LeapfrogConfig(
        estimator=estimator,
        seed=seed,
        progress_m=20.0,
        params=drift_params(odom_noise_var_m2=WHEEL_VAR),
    )

    def make(rid: int, pose: tuple[float, float, float]) -> Localizer:
        return Localizer(pose, estimator=estimator, odom_noise=NOISE, intersect=intersect)

    return run_leapfrog(cfg, make, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def corridor() -> dict[str, list[LeapfrogResult]]:
    return {est: [_run(est, s) for s in (0, 1)] for est in ("paper", "ekf")}


def test_fusion_beats_the_paper_estimator_in_the_corridor(
    corridor: dict[str, list[LeapfrogResult]],
) -> None:
    paper = [r.final_worst_m for r in corridor["paper"]]
    ekf = [r.final_worst_m for r in corridor["ekf"]]
    # measured (seeds 0, 1): paper 0.80, 2.47 m; ekf 0.18, 0.49 m
    assert np.mean(ekf) < 0.4 * np.mean(paper), (ekf, paper)
    assert max(ekf) < 0.6


def test_the_harness_is_deterministic_and_paired(
    corridor: dict[str, list[LeapfrogResult]],
) -> None:
    again = _run("paper", 0)
    first = corridor["paper"][0]
    assert again.worst_err_m == first.worst_err_m
    assert again.hops == first.hops == corridor["ekf"][0].hops  # same path for every estimator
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
    # measured: NEES mean 3.2 with intersection, 26.9 without (seed 0, 20 m)
    assert sci.nees_mean < 0.3 * plain.nees_mean, (sci.nees_mean, plain.nees_mean)
    assert sci.nees_mean < 6.0
    assert math.isfinite(sci.final_worst_m)


def test_smoother_in_the_loop_runs_and_bounds_the_error() -> None:
    obs = SmootherObserver()
    r = _run("ekf", 0, observer=obs)
    assert obs.smoother.solves == r.hops
    assert r.final_worst_m < 0.9  # measured 0.61 m


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ConfigError, match="4 robots"):
        LeapfrogConfig(n_robots=3)
    with pytest.raises(ConfigError, match="ahead_m"):
        LeapfrogConfig(ahead_m=0.0)
    assert np.isfinite(drift_params().gyro_bias_radps)
