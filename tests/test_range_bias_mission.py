"""Range-bias auto-calibration (paper §III-A) in a simulated mission with biased radios."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from teamd.mission import MissionSettings, mission
from teamd.sim.devices import uwb_sample
from teamd.sim.robot import SimParams

BIAS_M = 0.17  # the LIAS dataset's median LOS offset (baselines.md §5)


def test_los_bias_offsets_every_range() -> None:
    rng = np.random.default_rng(7)
    p = SimParams(uwb_los_bias_m=BIAS_M)
    samples = np.array([uwb_sample(4.0, True, p, rng) for _ in range(4000)], dtype=float)
    # mean within 4 standard errors of d + bias; sigma unchanged
    assert abs(samples.mean() - (4.0 + BIAS_M)) < 4 * 0.10 / np.sqrt(4000)
    assert samples.std() == pytest.approx(0.10, rel=0.06)


@pytest.mark.parametrize(
    ("world", "mode"),
    [
        ("corridor", "tdma"),
        # the first robots drive off while the last calibrates: its ranges to a moving peer
        # must not count (before, robot 3 put the offset at -0.14 m against a true 0)
        ("lavatube", "concurrent"),
    ],
)
def test_agents_estimate_and_remove_a_range_bias(tmp_path: Path, world: str, mode: str) -> None:
    settings = MissionSettings(
        world=world,
        mode=mode,  # type: ignore[arg-type]
        duration_s=40.0,
        speedup=10.0,
        out_dir=tmp_path,
        progress=False,
        write_logs=False,
        sim=SimParams(uwb_los_bias_m=BIAS_M),
    )
    result = asyncio.run(mission(settings))
    agents = result.metrics["agents"]
    assert isinstance(agents, dict)
    for rid, status in agents.items():
        # one 10-sample average per peer: the median of 3 offsets is within ~0.05 m
        assert status["range_bias_m"] == pytest.approx(BIAS_M, abs=0.06), rid
        assert status["range_bias_applied"], rid
        # everyone stood while the others calibrated: no range had to be skipped
        assert status["counters"]["bias_ranges_skipped"] == 0, rid
    loc = result.metrics["localization"]
    assert isinstance(loc, dict)
    # with the offset removed, the team localises as well as with unbiased radios
    # (corridor 40 s runs: RMSE 0.02-0.06 m unbiased)
    assert loc["overall"]["rmse_m"] < 0.15
