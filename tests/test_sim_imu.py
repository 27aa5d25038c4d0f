"""Odometry heading from the IMU (the TurtleBot3 default) against heading from the wheels."""

from __future__ import annotations

import asyncio
import math

import pytest

from teamd.sim.robot import SimParams
from teamd.sim.simulation import Simulation
from teamd.sim.world import load_world


def _heading_error_after(params: SimParams, seconds: float, seed: int = 0) -> float:
    async def run() -> float:
        sim = Simulation(load_world("corridor"), params, seed=seed, n_robots=1, record=False)
        base = sim.base(0)
        async with base:
            await base.set_velocity(0.2, 0.0)
            for _ in range(round(seconds / params.physics_dt_s)):
                sim.step()
            odom = await base.read_odometry()
        true_th = sim.true_pose(0)[2]
        start_th = load_world("corridor").scenario.robots[0].theta_rad
        err = (odom.theta_rad + start_th) - true_th
        return abs(math.atan2(math.sin(err), math.cos(err)))

    return asyncio.run(run())


def test_imu_heading_drifts_far_less_than_wheel_heading() -> None:
    wheels = [
        _heading_error_after(SimParams(odom_heading="wheels"), 60.0, seed) for seed in range(4)
    ]
    imu = [_heading_error_after(SimParams(odom_heading="imu"), 60.0, seed) for seed in range(4)]
    # 12 m driven: wheel heading random-walks ~1.6 deg/sqrt(m); the IMU's walk is 1.7e-4 rad/s/√Hz
    assert max(imu) < 0.01
    assert sum(imu) < 0.2 * sum(wheels)


def test_imu_heading_follows_the_gyro_bias() -> None:
    bias = math.radians(0.05)  # issue 7's realistic gyro bias, 0.05 deg/s
    p = SimParams(odom_heading="imu", gyro_bias_radps=bias, gyro_noise_radps_rt_hz=0.0)
    assert _heading_error_after(p, 100.0) == pytest.approx(bias * 100.0, rel=0.02)
