"""Leapfrog drift benchmark: the worst robot's error against the team's progress.

Reproduces the issue's finding on teamd's simulator (teamd.sim.leapfrog: no agents, no Zenoh)
and measures the estimators side by side on the same sensor readings (paired seeds).

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/leapfrog.py
        [--world corridor] [--seeds 10] [--progress 100] [--robots 4]
        [--estimators paper,ekf] [--wheel-var 1e-5] [--intersect] [--smoother]

``--wheel-var`` is the simulator's wheel-travel variance per metre (SimParams.odom_noise_var_m2,
default 1e-5: the paper's "0.01 mm", 1.6°/√m of heading random walk); the Localizer's motion
model is set to match it. Prints, every checkpoint, the median and p90 over seeds of the worst
robot's position error, then NEES statistics (2-D, every robot after every hop) and the CPU
time per range update.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.stats import chi2

from teamd.localize import Localizer, OdomNoise
from teamd.sim.leapfrog import LeapfrogConfig, SmootherObserver, drift_params, run_leapfrog


def _noise(var: float) -> OdomNoise:
    # the simulator's wheel model: along σ²/2, turn σ²/sep, drift 2σ²/sep² (sep 0.16 m)
    return OdomNoise(
        along_var_per_m=var / 2, turn_var_per_rad=var / 0.16, drift_var_per_m=2 * var / 0.0256
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", default="corridor")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--progress", type=float, default=100.0)
    ap.add_argument("--duration", type=float, default=math.inf)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--estimators", default="paper,ekf")
    ap.add_argument("--wheel-var", type=float, default=1e-5)
    ap.add_argument("--intersect", action="store_true", help="ekf: split covariance intersection")
    ap.add_argument("--smoother", action="store_true", help="ekf: team smoother in the loop")
    ap.add_argument("--nlos", action="store_true")
    ap.add_argument(
        "--odom-heading",
        choices=("wheels", "imu"),
        default="wheels",
        help="odometry heading source",
    )
    a = ap.parse_args()
    noise = _noise(a.wheel_var)
    params = drift_params(
        odom_noise_var_m2=a.wheel_var, uwb_nlos=a.nlos, odom_heading=a.odom_heading
    )
    print(f"world {a.world}, {a.robots} robots, {a.seeds} seeds, progress {a.progress} m, "
          f"wheel var {a.wheel_var:g} m²/m, nlos {a.nlos}")  # fmt: skip
    for est in a.estimators.split(","):
        worst, nees, cpu, final, mx = [], [], [], [], []
        t0 = time.perf_counter()
        smooth_ms: list[float] = []
        for seed in range(a.seeds):
            cfg = LeapfrogConfig(
                world=a.world, n_robots=a.robots, seed=seed, estimator=est,
                progress_m=a.progress, duration_s=a.duration, params=params,
            )  # fmt: skip
            obs = SmootherObserver() if a.smoother and est == "ekf" else None

            def make(rid: int, pose: tuple[float, float, float], est: str = est) -> Localizer:
                return Localizer(pose, estimator=est, odom_noise=noise, intersect=a.intersect)

            r = run_leapfrog(cfg, make, obs)
            worst.append(r.worst_err_m)
            nees += r.hop_nees
            cpu.append(r.cpu_per_update_s)
            final.append(r.final_worst_m)
            mx.append(r.max_err_m)
            if obs is not None:
                sm = obs.smoother
                smooth_ms.append(1e3 * sm.solve_s / max(sm.solves, 1))
        n = min(len(w) for w in worst)
        W = np.array([w[:n] for w in worst])
        prog = [i * LeapfrogConfig().checkpoint_m for i in range(n)]
        label = (
            est
            + (" +sci" if a.intersect and est == "ekf" else "")
            + (" +smoother" if smooth_ms else "")
        )
        print(f"\n== {label} ({time.perf_counter() - t0:.0f} s wall)")
        print("progress_m  " + " ".join(f"{p:6.0f}" for p in prog))
        print("median_m    " + " ".join(f"{v:6.2f}" for v in np.median(W, 0)))
        print("p90_m       " + " ".join(f"{v:6.2f}" for v in np.percentile(W, 90, 0)))
        N = np.asarray(nees)
        lo, hi = chi2.ppf([0.025, 0.975], 2 * N.size) / N.size
        p90 = np.percentile(final, 90)
        print(f"final worst: median {np.median(final):.2f} m, p90 {p90:.2f} m; "
              f"max over run: median {np.median(mx):.2f} m")  # fmt: skip
        print(f"NEES (2-D): mean {N.mean():.2f} (95 % bounds for the mean {lo:.2f}..{hi:.2f}), "
              f"median {np.median(N):.2f}, {np.mean(N > 5.991):.0%} above χ²(2) 95 %")  # fmt: skip
        print(f"CPU per range update: median {1e6 * np.median(cpu):.0f} µs")
        if smooth_ms:
            print(f"smoother: median {np.median(smooth_ms):.1f} ms per solve (one per stop)")


if __name__ == "__main__":
    main()
