"""Raycast, line-of-sight and collision timings of the simulated worlds.

Run: ``.venv/bin/python benchmarks/bench_world.py`` (add ``--quick`` for fewer repeats).
Prints medians of wall time over many calls, per built-in world: one 360-beam scan (the
≤ 0.3 ms target), a batched scan of 64 robots (``raycast_many``), line of sight for all pairs
of 64 robots, and the 64-robot collision test. Timings rise when other jobs share the CPU;
the ``load`` line says how busy the machine was.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from collections.abc import Callable

import numpy as np

from teamd.sim.world import builtin_worlds, load_world


def _median_s(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm caches
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def _bench(name: str, reps_single: int, reps_batch: int) -> None:
    beams = np.arange(360) * (math.pi / 180)
    t0 = time.perf_counter()
    load_world(name, seed=12345)  # a seed not cached yet: generation + tables
    build_s = time.perf_counter() - t0
    world = load_world(name, n_robots=64)
    robots = world.scenario.robots
    xs = np.array([r.x_m for r in robots])
    ys = np.array([r.y_m for r in robots])
    angles = np.array([r.theta_rad for r in robots])[:, None] + beams[None, :]
    h, w = world.occupied.shape
    print(f"{name}: {w}x{h} cells, build {build_s * 1e3:.0f} ms")
    for max_r in (3.5, 8.0):
        turn = iter(range(10**9))

        def one_scan(max_r: float = max_r) -> object:
            k = next(turn) % 64  # noqa: B023 - used within this iteration only
            return world.raycast(float(xs[k]), float(ys[k]), angles[k], max_r)

        single = _median_s(one_scan, reps_single)
        batch = _median_s(lambda m=max_r: world.raycast_many(xs, ys, angles, m), reps_batch)
        print(
            f"  raycast 360 beams, max {max_r} m: {single * 1e6:7.1f} us/scan | "
            f"raycast_many 64x360: {batch * 1e3:6.2f} ms ({batch / 64 * 1e6:5.1f} us/scan)"
        )
    marched = _median_s(lambda: world.raycast_many(xs, ys, angles[:, :359], 3.5), reps_batch)
    print(f"  raycast_many 64x359 (uneven: marched), max 3.5 m: {marched * 1e3:6.2f} ms")
    iu, ju = np.triu_indices(64, 1)
    ps = np.stack([xs[iu], ys[iu]], axis=1)
    qs = np.stack([xs[ju], ys[ju]], axis=1)
    los = _median_s(lambda: world.line_of_sight_many(ps, qs), reps_batch)
    free = _median_s(lambda: world.is_free_many(xs, ys), reps_single)
    print(
        f"  line_of_sight_many {len(iu)} pairs: {los * 1e3:6.2f} ms | "
        f"is_free_many 64: {free * 1e6:6.1f} us"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for name in builtin_worlds():
        _bench(name, 100 if args.quick else 1000, 10 if args.quick else 60)


if __name__ == "__main__":
    main()
