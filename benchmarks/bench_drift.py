"""CPU cost of the fusing estimator and of the team smoother.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_drift.py

Per-call process CPU time (time.process_time over blocks of calls; medians of blocks), which
other processes on a shared machine disturb less than wall time. The smoother is timed per
solve on a synthetic leapfrog (4 robots, ranges σ 3 cm) for several window sizes.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np

from teamd import fastcore
from teamd.localize import Localizer
from teamd.smoother import SmootherSettings, Stop, TeamSmoother
from teamd.teamfilter import TeamFilter


def _cpu_us(fn: Callable[[], object], calls: int, blocks: int = 7) -> float:
    out = []
    for _ in range(blocks):
        c0 = time.process_time()
        for _ in range(calls):
            fn()
        out.append((time.process_time() - c0) / calls * 1e6)
    return statistics.median(out)


def bench_localizer() -> None:
    rng = np.random.default_rng(0)
    for est in ("paper", "ekf"):
        for k in (3, 6):
            ang = np.linspace(0, 2 * math.pi, k, endpoint=False)
            A = np.stack((3 * np.cos(ang), 3 * np.sin(ang)), 1) + 10.0
            truth = np.array([10.3, 10.2])
            r = np.linalg.norm(A - truth, axis=1) + rng.normal(0, 0.03, k)
            cov = np.tile(np.eye(2) * 0.05**2, (k, 1, 1))
            loc = Localizer((10.3, 10.2, 0.0), estimator=est)
            sig = np.full(k, 0.03)

            def fix(
                loc: Localizer = loc,
                A: np.ndarray = A,
                r: np.ndarray = r,
                sig: np.ndarray = sig,
                cov: np.ndarray = cov,
            ) -> None:
                loc.update_ranges(A, r, sig, 1.0, anchor_cov=cov)

            us = _cpu_us(fix, 300)
            print(f"update_ranges {est:5s} k={k}: {us:6.0f} µs CPU per fix")
        loc = Localizer((0.0, 0.0, 0.0), estimator=est)
        state = {"t": 0.0, "x": 0.0}

        def step(loc: Localizer = loc, state: dict[str, float] = state) -> None:
            state["t"] += 0.05
            state["x"] += 0.01
            loc.predict((state["x"], 0.0, 0.001 * state["t"]), state["t"])

        print(f"predict       {est:5s}    : {_cpu_us(step, 1000):6.0f} µs CPU per odometry step")


def bench_team_filter() -> None:
    """The joint filter for n robots: one stationary round of 3 ranges (a fix), one odometry
    step of the mover, one zero-velocity step of a standing robot. The fix is timed on the
    compiled kernel (teamd.fastcore; "nan" when it is not built) and on the numpy path."""
    rng = np.random.default_rng(2)
    kernel = fastcore.AVAILABLE
    for n in (4, 8, 16):
        poses = {r: (1.0 * r, 0.6 * (-1) ** r, 0.0) for r in range(n)}
        covs = {r: np.diag([1e-4, 1e-4, 1e-6]) for r in range(n)}
        f = TeamFilter(poses, covs)
        me = n - 1
        peers = [n - 2, n - 3, n - 4]
        truth = np.array(poses[me][:2])
        r = np.array([np.hypot(*(truth - np.array(poses[p][:2]))) for p in peers])

        def fix(
            f: TeamFilter = f, r: np.ndarray = r, peers: list[int] = peers, me: int = me
        ) -> None:
            f.update_ranges(me, peers, r + rng.normal(0, 0.03, 3), np.full(3, 0.0316))

        def drive(f: TeamFilter = f, me: int = me) -> None:
            f.predict(me, 0.011, 0.0, 0.001, 0.05)

        def stand(f: TeamFilter = f) -> None:
            f.predict(0, 0.0, 0.0, 4e-5, 0.05)

        fix_us = {}
        for path, on in (("C", True), ("Python", False)):
            # update_ranges reads the switch per call; off, it runs the numpy fallback
            fastcore.AVAILABLE = on and kernel
            fix_us[path] = _cpu_us(fix, 200) if kernel or not on else math.nan
        fastcore.AVAILABLE = kernel
        print(f"team filter n={n:2d} ({5 * n} states): fix C {fix_us['C']:5.0f} µs, Python "
              f"{fix_us['Python']:5.0f} µs; odometry step {_cpu_us(drive, 1000):5.0f} µs, "
              f"standing step {_cpu_us(stand, 1000):5.0f} µs CPU")  # fmt: skip


def bench_smoother() -> None:
    for window in (12, 24, 48):
        rng = np.random.default_rng(1)
        sm = TeamSmoother(SmootherSettings(window_stops=window))
        true = {r: np.array([r * 1.0, (-1) ** r * 0.6, 0.0]) for r in range(4)}
        for r in range(4):
            sm.add(Stop(r, 0, 0.0, (true[r][0], true[r][1], true[r][2]), np.eye(3) * 1e-4))
        cpu = []
        for hop in range(1, 3 * window):
            k = min(true, key=lambda q: true[q][0])
            lead = max(true.values(), key=lambda p: p[0])
            new = np.array([lead[0] + 1.0, -lead[1], 0.0])
            d = new - true[k]
            true[k] = new
            ranges = tuple(
                (p, float(np.hypot(*(new[:2] - true[p][:2]))) + rng.normal(0, 0.03), 0.03)
                for p in true
                if p != k
            )
            guess = new + rng.normal(0, 0.05, 3)
            sm.add(
                Stop(k, hop, float(hop), (guess[0], guess[1], guess[2]), np.eye(3) * 0.0025,
                     ranges, (d[0], d[1], 0.0), np.diag([1e-4, 1e-3, 1e-3]))
            )  # fmt: skip
            c0 = time.process_time()
            sm.solve()
            cpu.append(time.process_time() - c0)
        print(
            f"smoother window {window:3d} stops ({3 * sm.n_nodes} unknowns): "
            f"{1e3 * statistics.median(cpu[window:]):6.1f} ms CPU per solve"
        )


if __name__ == "__main__":
    bench_localizer()
    bench_team_filter()
    bench_smoother()
