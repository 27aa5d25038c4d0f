"""Benchmarks for teamd.localize: single-fix latency, batch throughput, accuracy vs the CRLB,
NLOS rejection, and the Localizer estimators on a synthetic drive.

Run: .venv/bin/python benchmarks/bench_localize.py [--quick]

Latencies are medians of per-call process CPU time (time.process_time over blocks of calls),
which other processes sharing the machine disturb less than wall time; wall-clock medians are
printed beside them.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable

import numpy as np

from teamd import fastcore
from teamd.localize import Localizer, OdomNoise, crlb, trilaterate, trilaterate_batch

SIGMA_M = 0.1 / math.sqrt(10)  # paper: 10 cm per sample, 10 samples averaged


def _median_us(fn: Callable[[], object], calls: int, blocks: int) -> tuple[float, float]:
    cpu, wall = [], []
    for _ in range(blocks):
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(calls):
            fn()
        cpu.append((time.process_time() - c0) / calls * 1e6)
        wall.append((time.perf_counter() - w0) / calls * 1e6)
    return statistics.median(cpu), statistics.median(wall)


def _ring(k: int, radius: float = 6.0, d: int = 2) -> np.ndarray:
    ang = np.linspace(0, 2 * np.pi, k, endpoint=False) + 0.3
    ring = radius * np.stack((np.cos(ang), np.sin(ang)), 1)
    if d == 3:
        ring = np.column_stack((ring, np.where(np.arange(k) % 2, 2.5, 0.2)))
    return ring


def bench_single(quick: bool) -> None:
    print("## one fix (median per call)")
    rng = np.random.default_rng(0)
    calls, blocks = (300, 5) if quick else (2000, 15)
    for d in (2, 3):
        for k in (3, 4, 6, 8) if d == 2 else (4, 6, 8):
            A = _ring(k, d=d) + rng.normal(0, 0.3, (k, d))
            p = rng.uniform(-2, 2, d)
            r = np.linalg.norm(A - p, axis=1) + rng.normal(0, SIGMA_M, k)
            methods = ("wls", "linear", "centroid", "robust") if d == 2 else ("wls",)
            for method in methods:
                n = calls if d == 2 else calls // 10

                def one(A: np.ndarray = A, r: np.ndarray = r, method: str = method) -> object:
                    return trilaterate(A, r, method=method)

                cpu, wall = _median_us(one, n, blocks)
                print(f"  {d}-D k={k} {method:8s} {cpu:8.1f} µs cpu  {wall:8.1f} µs wall")


def bench_batch(quick: bool) -> None:
    print("## trilaterate_batch throughput (2-D unless noted)")
    rng = np.random.default_rng(1)
    n = 20_000 if quick else 200_000
    for d, k, method, iters in [
        (2, 3, "wls", 3),
        (2, 4, "wls", 3),
        (2, 4, "wls", 2),
        (2, 6, "wls", 3),
        (2, 8, "wls", 3),
        (2, 4, "linear", 3),
        (2, 3, "centroid", 3),
        (2, 6, "robust", 3),
        (3, 6, "wls", 3),
    ]:
        A = _ring(k, d=d)[None] + rng.normal(0, 0.3, (n, k, d))
        P = rng.uniform(-2, 2, (n, d))
        R = np.linalg.norm(A - P[:, None], axis=-1) + rng.normal(0, SIGMA_M, (n, k))
        rates = []
        for _ in range(3):
            t0 = time.process_time()
            trilaterate_batch(A, R, method=method, sigmas=SIGMA_M, iterations=iters)
            rates.append(n / (time.process_time() - t0))
        rate = statistics.median(rates) / 1e6
        print(f"  {d}-D k={k} {method:8s} iterations={iters} {rate:6.2f} M fixes/s (n={n})")


def bench_accuracy(quick: bool) -> None:
    print("## accuracy vs CRLB (σ = 0.1/√10 m)")
    rng = np.random.default_rng(2)
    geoms = 100 if quick else 400
    draws = 200
    ratios = {"wls": [], "linear": [], "centroid": []}
    for _ in range(geoms):
        k = int(rng.integers(3, 9))
        A = _ring(k, radius=rng.uniform(4, 10)) + rng.normal(0, 0.5, (k, 2))
        p = rng.uniform(-2, 2, 2)
        bound = math.sqrt(np.trace(crlb(A, p, SIGMA_M)))
        if bound > 3 * SIGMA_M:  # keep well-conditioned geometries
            continue
        R = np.linalg.norm(A - p, axis=1) + rng.normal(0, SIGMA_M, (draws, k))
        for method in ratios:
            out = trilaterate_batch(A, R, method=method, sigmas=SIGMA_M)
            rmse = math.sqrt(float(np.mean(np.sum((out.positions - p) ** 2, 1))))
            ratios[method].append(rmse / bound)
    for method, v in ratios.items():
        print(
            f"  {method:8s} RMSE/√tr(CRLB): median {statistics.median(v):.3f}  "
            f"p95 {np.percentile(v, 95):.3f}  pooled {math.sqrt(np.mean(np.square(v))):.3f} "
            f"({len(v)} geometries)"
        )
    print("## NLOS: one of 6 anchors +0.5..2 m")
    n, k = (5000, 6) if quick else (50_000, 6)
    A = _ring(k, radius=7.0)
    P = rng.uniform(-3, 3, (n, 2))
    R = np.linalg.norm(A - P[:, None], axis=-1) + rng.normal(0, SIGMA_M, (n, k))
    bad = rng.integers(0, k, n)
    R[np.arange(n), bad] += rng.uniform(0.5, 2.0, n)
    clean = math.sqrt(
        np.mean(
            [
                np.trace(crlb(np.delete(A, b, 0), p, SIGMA_M))
                for b, p in zip(bad[:2000], P, strict=False)
            ]
        )
    )
    for method in ("wls", "robust"):
        out = trilaterate_batch(A, R, method=method, sigmas=SIGMA_M)
        rmse = math.sqrt(float(np.mean(np.sum((out.positions - P) ** 2, 1))))
        print(f"  {method:8s} RMSE {rmse:.4f} m = {rmse / clean:.2f} × CRLB of the 5 clean anchors")


def _drive(
    estimator: str, seed: int, steps: int, nlos: float, method: str = "wls"
) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    anchors = np.array([[-4.0, -4.0], [5.0, -4.0], [5.0, 5.0], [-4.0, 5.0], [0.5, 6.0]])
    truth = np.array([0.0, 0.0, 0.3])
    odom = np.zeros(3)
    noise = OdomNoise(0.01**2, 0.005**2, 0.01**2, 0.03**2)
    loc = Localizer((0.0, 0.0, 0.3), estimator=estimator, method=method, odom_noise=noise)
    loc.predict(tuple(odom), 0.0)
    sq, hd = [], []
    for i in range(1, steps + 1):
        v, w = 0.1, 0.12 * math.sin(i / 40.0)
        truth += (v * math.cos(truth[2]), v * math.sin(truth[2]), w)
        v_o, w_o = v * (1 + rng.normal(0, 0.03)), w + 0.002 + rng.normal(0, 0.005)
        odom += (v_o * math.cos(odom[2]), v_o * math.sin(odom[2]), w_o)
        loc.predict(tuple(odom), i * 0.5)
        if i % 5 == 0:
            r = np.linalg.norm(anchors - truth[:2], axis=1) + rng.normal(0, SIGMA_M, len(anchors))
            if rng.random() < nlos:
                r[rng.integers(0, len(anchors))] += rng.uniform(0.5, 1.5)
            if rng.random() < 0.1:
                r[:3] = np.nan  # anchors out of range: dead reckoning
            loc.update_ranges(anchors, r, np.full(len(anchors), SIGMA_M), i * 0.5, moving=True)
        sq.append(float(np.sum((loc.pose.xy - truth[:2]) ** 2)))
        hd.append(math.remainder(loc.pose.theta_rad - truth[2], 2 * math.pi) ** 2)
    return math.sqrt(float(np.mean(sq))), math.sqrt(float(np.mean(hd)))


def bench_localizer(quick: bool) -> None:
    print("## Localizer on a synthetic drive (5 anchors, 0.2 m/s, fixes at 0.4 Hz, 10 % outages)")
    seeds = range(3 if quick else 10)
    steps = 300 if quick else 600
    for nlos in (0.0, 0.2):
        for estimator, method in (
            ("paper", "wls"),
            ("fix", "wls"),
            ("fix", "robust"),
            ("ekf", "wls"),
        ):
            res = [_drive(estimator, s, steps, nlos, method) for s in seeds]
            pos = statistics.mean(r[0] for r in res)
            head = statistics.mean(r[1] for r in res)
            label = estimator if estimator != "fix" else f"fix/{method}"
            print(
                f"  NLOS {nlos:.0%} {label:10s} position RMSE {pos:.3f} m  "
                f"heading RMSE {head:.3f} rad"
            )
    loc = Localizer((0.0, 0.0, 0.0), estimator="ekf")
    anchors = _ring(5)
    r = np.linalg.norm(anchors, axis=1)
    cpu, wall = _median_us(lambda: loc.update_ranges(anchors, r, None, 0.0), 300, 5)
    print(f"  ekf update_ranges (5 anchors) {cpu:.1f} µs cpu  {wall:.1f} µs wall")
    cpu, wall = _median_us(lambda: loc.predict((0.0, 0.0, 0.0), 0.0), 300, 5)
    print(f"  predict {cpu:.1f} µs cpu  {wall:.1f} µs wall")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    print(f"compiled kernels {fastcore.AVAILABLE} (TEAMD_FASTCORE=0 for the Python path)")
    bench_single(args.quick)
    bench_batch(args.quick)
    bench_accuracy(args.quick)
    bench_localizer(args.quick)


if __name__ == "__main__":
    main()
