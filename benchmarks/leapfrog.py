"""Leapfrog drift benchmark: the worst robot's error against the team's progress.

Reproduces the issue's finding on teamd's simulator (teamd.sim.leapfrog: no agents, no Zenoh)
and measures the estimators side by side on the same sensor readings (paired seeds): ``paper``
(centroid of the 3 nearest anchors, odometry in between), ``ekf`` (the per-robot fusing filter,
teamd.localize) and ``team`` (the joint filter handed from mover to mover, teamd.teamfilter).

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/leapfrog.py
        [--world corridor|ymaze|lavatube] [--seeds 10] [--progress 100] [--duration S]
        [--robots 4] [--estimators paper,ekf,team] [--odom-heading imu|wheels]
        [--nlos] [--team-standing] [--noise default|matched] [--smoother]

Errors: the issue's budget (teamd.sim.leapfrog.drift_params: 1 % wheel-radius scale error per
robot, gyro bias 0.05 °/s, UWB σ 0.1 m, 10 samples, LiDAR σ 0.01 m), IMU heading with the
MPU-9250's 0.01 °/s/√Hz. Known initial poses (σ 1 cm, 0.1°). Prints, every checkpoint, the
median and p90 over seeds of the worst robot's position error, then the final and maximum
errors, NEES statistics (2-D, every robot after every hop) and the CPU time per range update.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.stats import chi2

from teamd.localize import Localizer, OdomNoise
from teamd.sim.leapfrog import (
    LeapfrogConfig,
    SmootherObserver,
    drift_params,
    matched_noise,
    nees_mc_band,
    run_leapfrog,
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", default="corridor")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--progress", type=float, default=100.0)
    ap.add_argument("--duration", type=float, default=math.inf)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--estimators", default="paper,ekf,team")
    ap.add_argument("--odom-heading", choices=("imu", "wheels"), default="imu")
    ap.add_argument("--nlos", action="store_true", help="UWB NLOS bias behind walls")
    ap.add_argument(
        "--team-standing",
        action="store_true",
        help="team: fuse only the standing round of each hop",
    )
    ap.add_argument(
        "--noise",
        choices=("default", "matched"),
        default="default",
        help="filters' motion model: OdomNoise() or the simulator's own",
    )
    ap.add_argument("--smoother", action="store_true", help="ekf: team smoother in the loop")
    a = ap.parse_args()
    params = drift_params(uwb_nlos=a.nlos, odom_heading=a.odom_heading)
    noise = OdomNoise() if a.odom_heading == "imu" else OdomNoise.wheels()
    if a.noise == "matched":
        noise = matched_noise(params)
    init_cov = np.diag([0.01**2, 0.01**2, math.radians(0.1) ** 2])
    print(f"world {a.world}, {a.robots} robots, seeds {a.seed0}..{a.seed0 + a.seeds - 1}, "
          f"progress {a.progress} m, duration {a.duration} s, heading {a.odom_heading}, "
          f"nlos {a.nlos}")  # fmt: skip
    for est in a.estimators.split(","):
        worst, nees, cpu, final, mx = [], [], [], [], []
        nees_runs: list[np.ndarray] = []
        t0 = time.perf_counter()
        smooth_ms: list[float] = []
        sim_s: list[float] = []
        for seed in range(a.seed0, a.seed0 + a.seeds):
            cfg = LeapfrogConfig(
                world=a.world, n_robots=a.robots, seed=seed, estimator=est,
                progress_m=a.progress, duration_s=a.duration, params=params,
                team_moving_rounds=not a.team_standing,
            )  # fmt: skip
            obs = SmootherObserver() if a.smoother and est == "ekf" else None
            kind = "ekf" if est == "team" else est

            def make(rid: int, pose: tuple[float, float, float], kind: str = kind) -> Localizer:
                return Localizer(pose, estimator=kind, odom_noise=noise, initial_cov=init_cov)

            r = run_leapfrog(cfg, make, obs)
            worst.append(r.worst_err_m)
            nees += r.hop_nees
            nees_runs.append(np.asarray(r.hop_nees).reshape(-1, a.robots))
            cpu.append(r.cpu_per_update_s)
            final.append(r.final_worst_m)
            mx.append(r.max_err_m)
            sim_s.append(r.sim_time_s)
            if obs is not None:
                sm = obs.smoother
                smooth_ms.append(1e3 * sm.solve_s / max(sm.solves, 1))
        n = min(len(w) for w in worst)
        W = np.array([w[:n] for w in worst])
        prog = [i * LeapfrogConfig().checkpoint_m for i in range(n)]
        label = (
            est
            + (" standing-only" if a.team_standing and est == "team" else "")
            + (" matched-noise" if a.noise == "matched" else "")
            + (" +smoother" if smooth_ms else "")
        )
        print(f"\n== {label} ({time.perf_counter() - t0:.0f} s wall, "
              f"{np.median(sim_s):.0f} simulated s per run)")  # fmt: skip
        print("progress_m  " + " ".join(f"{p:6.0f}" for p in prog))
        print("median_m    " + " ".join(f"{v:6.2f}" for v in np.median(W, 0)))
        print("p90_m       " + " ".join(f"{v:6.2f}" for v in np.percentile(W, 90, 0)))
        N = np.asarray(nees)
        lo, hi = chi2.ppf([0.025, 0.975], 2 * N.size) / N.size
        print(f"final worst: median {np.median(final):.2f} m, p90 {np.percentile(final, 90):.2f}"
              f" m; max over run: median {np.median(mx):.2f} m, worst {max(mx):.2f} m")  # fmt: skip
        print(f"NEES (2-D): mean {N.mean():.2f} (95 % bounds for the mean {lo:.2f}..{hi:.2f}), "
              f"median {np.median(N):.2f}, {np.mean(N > 5.991):.1%} above χ²(2) 95 %")  # fmt: skip
        # the Monte-Carlo test: at each (hop, robot), the mean NEES over the seeds
        h = min(x.shape[0] for x in nees_runs)
        mc, mlo, mhi, inside = nees_mc_band(np.stack([x[:h].ravel() for x in nees_runs]))
        print(
            f"NEES Monte-Carlo test ({len(nees_runs)} runs, {h} hops x {a.robots} robots): "
            f"mean over runs inside the 95 % band {mlo:.2f}..{mhi:.2f} at {inside:.0%} of "
            f"instants (95 % if consistent); mean {mc.mean():.2f}, "
            f"first/last third {mc[: mc.size // 3].mean():.2f}/{mc[-mc.size // 3 :].mean():.2f}"
        )
        print(f"CPU per range update: median {1e6 * np.median(cpu):.0f} µs")
        if smooth_ms:
            print(f"smoother: median {np.median(smooth_ms):.1f} ms per solve (one per stop)")


if __name__ == "__main__":
    main()
