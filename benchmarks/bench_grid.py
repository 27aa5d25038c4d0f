"""Grid benchmarks: scan integration, tile encode/decode, sink merge. Prints medians.

    .venv/bin/python benchmarks/bench_grid.py [--repeats N]

Scans are 360 beams at 1°, 3.5 m max range, 0.05 m cells (TurtleBot3 LDS-01), cast from
random poses in a 6 m × 4 m room (analytic ray/box ranges, σ 1 cm noise) so some beams hit
walls and some exceed the max range, plus a worst case where every beam runs to 3.5 m.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np

from teamd import fastcore
from teamd.grid import MergedGrid, OccupancyGrid

ANGLES = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)
ROOM = (0.0, 0.0, 6.0, 4.0)  # x0, y0, x1, y1 m


def room_ranges(pose: tuple[float, float, float], rng: np.random.Generator) -> np.ndarray:
    """Distances from ``pose`` to the walls of its room along every beam (ray/box exit).

    The world is an office of 6 m × 4 m rooms tiling the plane; a pose sees its own room.
    """
    x, y, theta = pose
    w, h = ROOM[2] - ROOM[0], ROOM[3] - ROOM[1]
    x0, y0 = np.floor(x / w) * w, np.floor(y / h) * h
    phi = theta + ANGLES
    c, s = np.cos(phi), np.sin(phi)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (x0 + w - x) / c, (x0 - x) / c)
        ty = np.where(s > 0, (y0 + h - y) / s, (y0 - y) / s)
    return np.minimum(tx, ty) + rng.normal(0.0, 0.01, ANGLES.size)


_cpu: list[float] = []


def timed(fn: Callable[[], object], repeats: int) -> list[float]:
    """Wall-clock seconds per call; the process CPU seconds per call go to ``_cpu``, which
    on a machine shared with other jobs is the fairer figure."""
    out = []
    _cpu.clear()
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
        _cpu.append(time.process_time() - c0)
    return out


def report(name: str, seconds: list[float], unit: float = 1e3, label: str = "ms") -> None:
    s = sorted(seconds)
    p90 = s[int(0.9 * (len(s) - 1))]
    print(
        f"{name:44s} median {statistics.median(s) * unit:8.3f} {label}   "
        f"p90 {p90 * unit:8.3f} {label}   min {s[0] * unit:8.3f} {label}   "
        f"cpu median {statistics.median(_cpu) * unit:8.3f} {label}   n={len(s)}"
    )


def bench_scans(repeats: int) -> None:
    rng = np.random.default_rng(0)
    poses = [
        (float(rng.uniform(0.5, 5.5)), float(rng.uniform(0.5, 3.5)), float(rng.uniform(-3, 3)))
        for _ in range(repeats)
    ]
    scans = [room_ranges(p, rng) for p in poses]
    grid = OccupancyGrid()
    for pose, ranges in zip(poses[:50], scans[:50], strict=True):  # a map already exists
        grid.integrate_scan(pose, ranges, ANGLES, 3.5, 0.12)

    it = iter(zip(poses, scans, strict=True))
    report(
        "integrate_scan, room (360 beams)",
        timed(lambda: grid.integrate_scan(*next(it), ANGLES, 3.5, 0.12), repeats),
    )
    it = iter(zip(poses, scans, strict=True))
    traced = []
    report(
        "  of which trace_scan",
        timed(lambda: traced.append(grid.trace_scan(*next(it), ANGLES, 3.5, 0.12)), repeats),
    )
    cells = iter(traced)
    report("  of which apply", timed(lambda: grid.apply(next(cells)), repeats))

    open_space = np.full(360, np.inf)
    it_pose = iter(poses)
    report(
        "integrate_scan, every beam to 3.5 m",
        timed(lambda: grid.integrate_scan(next(it_pose), open_space, ANGLES, 3.5, 0.12), repeats),
    )
    print(f"{'':44s} tiles in map: {len(grid.tiles)}, beams {grid.beam_counts}")


def bench_tiles(repeats: int) -> None:
    rng = np.random.default_rng(1)
    robots: dict[str, OccupancyGrid] = {}
    for r in range(4):
        grid = OccupancyGrid()
        for _ in range(1500):
            pose = (float(rng.uniform(-15, 15)), float(rng.uniform(-15, 15)), 0.0)
            grid.integrate_scan(pose, room_ranges(pose, rng), ANGLES, 3.5, 0.12)
        robots[f"robot{r}"] = grid
    msgs = [
        (name, key, grid.version(key), grid.encode_tile(key))
        for name, grid in robots.items()
        for key in grid.tiles
    ]
    sizes = [len(m[3]) for m in msgs]
    print(
        f"{'tile bytes (64x64, real scans)':44s} median {statistics.median(sizes):8.0f} B     "
        f"max {max(sizes)} B   raw int8 4096 B   tiles={len(msgs)}"
    )
    sample_grid = robots["robot0"]
    keys = list(sample_grid.tiles)
    report(
        "encode_tile",
        timed(lambda: [sample_grid.encode_tile(k) for k in keys], repeats // 10 or 1),
        unit=1e6 / len(keys),
        label="us",
    )
    rates = []
    for _ in range(max(3, repeats // 100)):
        sink = MergedGrid()
        t0 = time.perf_counter()
        for msg in msgs:
            sink.apply(*msg)
        rates.append(len(msgs) / (time.perf_counter() - t0))
    print(
        f"{'MergedGrid.apply (decode + fuse), tiles/s':44s} median {statistics.median(rates):8.0f}"
        f"        min {min(rates):8.0f}   ({len(msgs)} tiles from {len(robots)} robots)"
    )
    dup = []
    for _ in range(max(3, repeats // 100)):
        t0 = time.perf_counter()
        for msg in msgs:
            sink.apply(*msg)  # every one already held: the idempotence check only
        dup.append(len(msgs) / (time.perf_counter() - t0))
    print(f"{'MergedGrid.apply of duplicates, tiles/s':44s} median {statistics.median(dup):8.0f}")
    report("MergedGrid.merged() (whole fused map)", timed(sink.merged, 20))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=1000)
    args = parser.parse_args()
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs, numpy {np.__version__}, "
        f"compiled kernels {fastcore.AVAILABLE} (TEAMD_FASTCORE=0 for the numpy path)"
    )
    bench_scans(args.repeats)
    bench_tiles(args.repeats)


if __name__ == "__main__":
    main()
