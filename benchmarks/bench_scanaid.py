"""LiDAR aid (issue #7): what a scan-to-own-map match costs and what it buys.

For the corridor and the lava tube: maps drawn from true poses along the robots' route plus
independent pose errors (σ 2 cm, 0.005 rad per mapping scan, the "robot's own uncertain past
poses"), then scans from random true poses near the route, each matched from a prior off by
σ (10 cm, 10 cm, 0.05 rad). Prints

* CPU per match (``time.process_time``, median and p90) for beam_step 1, 2 (default), 4,
  next to the CPU of integrating one scan into the grid;
* cross-track and heading error (RMS against truth) of the prior, of the match, and of the
  prior fused with the constraint through ``TeamFilter.update_pose_info``;
* the NEES ``eᵀ info e`` of the kept directions against their rank (consistent: NEES ≈
  rank), for the default information and for two less inflated ones (no map term; the
  naive ``JᵀJ/σ²`` with one patch per beam).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_scanaid.py [--quick]``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from teamd.grid import OccupancyGrid
from teamd.scanaid import ScanAidSettings, ScanAligner
from teamd.sim.world import World, load_world
from teamd.teamfilter import TeamFilter

FloatArray = npt.NDArray[np.float64]

MAX_RANGE_M, MIN_RANGE_M, BEAMS, RANGE_SIGMA_M = 3.5, 0.12, 360, 0.01
ANGLES_RAD = np.arange(BEAMS) * (2.0 * math.pi / BEAMS)
MAP_SIGMA = (0.02, 0.02, 0.005)  # pose error of each mapping scan
PRIOR_SIGMA = np.array([0.1, 0.1, 0.05])


def scan(world: World, pose: FloatArray, rng: np.random.Generator) -> FloatArray:
    """360 ranges (m) from ``pose`` with 1 cm noise; inf for no return."""
    r = world.raycast(pose[0], pose[1], ANGLES_RAD + pose[2], MAX_RANGE_M)
    r = r + RANGE_SIGMA_M * rng.standard_normal(BEAMS)
    r[~np.isfinite(r) | (r >= MAX_RANGE_M)] = np.inf
    return r


def route(world: World, step_m: float = 0.2) -> list[tuple[float, float, float]]:
    """Poses along robot 0's route (the corridor: a gentle weave along its axis)."""
    if world.name == "corridor":
        xy = [(x, 0.4 * math.sin(x / 2.0)) for x in np.arange(1.0, 40.0, step_m)]
    else:
        start = world.scenario.robots[0]
        wps = [(start.x_m, start.y_m), *start.waypoints]
        xy = []
        for (ax, ay), (bx, by) in itertools.pairwise(wps):
            n = max(1, int(math.hypot(bx - ax, by - ay) / step_m))
            xy += [(ax + (bx - ax) * k / n, ay + (by - ay) * k / n) for k in range(n)]
    return [(ax, ay, math.atan2(by - ay, bx - ax)) for (ax, ay), (bx, by) in itertools.pairwise(xy)]


def build_map(
    world: World, poses: list[tuple[float, float, float]], rng: np.random.Generator
) -> tuple[OccupancyGrid, list[float]]:
    """The robot's own map, and the CPU seconds of each scan integration."""
    grid = OccupancyGrid()
    cpu = []
    for pose in poses:
        ranges = scan(world, np.array(pose), rng)
        noisy = np.array(pose) + rng.normal(0.0, MAP_SIGMA)
        t0 = time.process_time()
        grid.integrate_scan(tuple(noisy), ranges, ANGLES_RAD, MAX_RANGE_M, MIN_RANGE_M)
        cpu.append(time.process_time() - t0)
    return grid, cpu


@dataclass
class Case:
    grid_index: int
    truth: FloatArray
    prior: FloatArray
    ranges: FloatArray
    track_rad: float  # route direction: cross-track is normal to it


def cases(
    world: World, n_maps: int, n_trials: int, seed: int
) -> tuple[list[OccupancyGrid], list[Case], list[float]]:
    rng = np.random.default_rng(seed)
    poses = route(world)
    grids, out, cpu = [], [], []
    for m in range(n_maps):
        grid, c = build_map(world, poses, rng)
        grids.append(grid)
        cpu += c
        while sum(1 for k in out if k.grid_index == m) < n_trials:
            base = np.array(poses[rng.integers(len(poses) // 5, len(poses) - len(poses) // 10)])
            truth = base + np.array([*rng.normal(0.0, 0.15, 2), rng.normal(0.0, 0.2)])
            if not world.is_free(truth[0], truth[1]):
                continue
            prior = truth + rng.normal(0.0, PRIOR_SIGMA)
            out.append(Case(m, truth, prior, scan(world, truth, rng), float(base[2])))
    return grids, out, cpu


def cross_heading(e: FloatArray, track_rad: float) -> tuple[float, float]:
    return -math.sin(track_rad) * e[0] + math.cos(track_rad) * e[1], e[2]


def err(pose: FloatArray, truth: FloatArray) -> FloatArray:
    e = np.asarray(pose, dtype=np.float64) - truth
    e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
    return e


def rms(values: list[float]) -> float:
    return math.sqrt(float(np.mean(np.square(values)))) if values else float("nan")


def evaluate(
    grids: list[OccupancyGrid], items: list[Case], settings: ScanAidSettings
) -> dict[str, object]:
    aligner = ScanAligner(settings)
    cpu, nees, ranks = [], [], []
    prior_ct, prior_h, match_ct, match_h, fused_ct, fused_h = [], [], [], [], [], []
    fused_ranks, gated = [], 0
    for c in items:
        t0 = time.process_time()
        got = aligner.match(
            grids[c.grid_index], c.prior, c.ranges, ANGLES_RAD, MAX_RANGE_M, MIN_RANGE_M
        )
        cpu.append(time.process_time() - t0)
        ct, h = cross_heading(err(c.prior, c.truth), c.track_rad)
        prior_ct.append(ct)
        prior_h.append(h)
        if got is None:
            continue
        e = err(got.pose, c.truth)
        nees.append(float(e @ got.info @ e))
        ranks.append(got.rank)
        ct, h = cross_heading(e, c.track_rad)
        match_ct.append(ct)
        match_h.append(h)
        team = TeamFilter({0: tuple(c.prior)}, {0: np.diag(PRIOR_SIGMA**2)})
        r = team.update_pose_info(0, got.pose, got.info, settings.min_info)
        gated += team.counters["gated"]
        fused_ranks.append(r)
        ct, h = cross_heading(err(team.x[:3], c.truth), c.track_rad)
        fused_ct.append(ct)
        fused_h.append(h)
    return {
        "counters": aligner.counters,
        "cpu_ms": np.array(cpu) * 1e3,
        "nees": float(np.mean(nees)) if nees else float("nan"),
        "rank": float(np.mean(ranks)) if ranks else float("nan"),
        "prior": (rms(prior_ct), rms(prior_h)),
        "match": (rms(match_ct), rms(match_h)),
        "fused": (rms(fused_ct), rms(fused_h)),
        "fused_rank": float(np.mean(fused_ranks)) if fused_ranks else float("nan"),
        "gated": gated,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 map x 20 scans per world")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    n_maps, n_trials = (1, 20) if args.quick else (4, 40)
    base = ScanAidSettings()
    print(
        f"maps from true poses + N(0, {MAP_SIGMA}) per scan; prior off by N(0, "
        f"{tuple(PRIOR_SIGMA.tolist())}); {n_maps} maps x {n_trials} scans per world"
    )
    for name in ("corridor", "lavatube"):
        world = load_world(name)
        grids, items, integrate_cpu = cases(world, n_maps, n_trials, args.seed)
        print(f"\n== {name}: {len(items)} scans")
        print(f"  integrate_scan CPU per scan: median {np.median(integrate_cpu) * 1e3:.2f} ms")
        res = evaluate(grids, items, base)
        for step in (1, 4):
            other = evaluate(grids, items, replace(base, beam_step=step))
            cpu = other["cpu_ms"]
            assert isinstance(cpu, np.ndarray)
            print(
                f"  beam_step {step}: CPU per match median {np.median(cpu):.2f} ms, "
                f"p90 {np.percentile(cpu, 90):.2f} ms; NEES {other['nees']:.2f} "
                f"(rank {other['rank']:.2f})"
            )
        cpu = res["cpu_ms"]
        assert isinstance(cpu, np.ndarray)
        print(
            f"  beam_step {base.beam_step} (default): CPU per match median "
            f"{np.median(cpu):.2f} ms, p90 {np.percentile(cpu, 90):.2f} ms"
        )
        print(f"  outcomes: {res['counters']}")
        for label in ("prior", "match", "fused"):
            ct, h = res[label]  # type: ignore[misc]
            print(
                f"  {label:>5}: cross-track RMS {ct * 100:.2f} cm, heading RMS "
                f"{math.degrees(h):.3f} deg"
            )
        print(
            f"  fused rank {res['fused_rank']:.2f}, gated {res['gated']}; "
            f"NEES of kept directions {res['nees']:.2f} for mean rank {res['rank']:.2f}"
        )
        for label, settings in (
            ("no map term", replace(base, map_sigma_m=0.0, map_sigma_rad=0.0)),
            (
                "naive JtJ/sigma^2",
                replace(
                    base,
                    map_sigma_m=0.0,
                    map_sigma_rad=0.0,
                    residual_floor_cells=0.0,
                    correlation_length_m=1e-4,
                    min_patches=1.0,
                ),
            ),
        ):
            other = evaluate(grids, items, settings)
            print(f"  NEES with {label}: {other['nees']:.1f} for mean rank {other['rank']:.2f}")


if __name__ == "__main__":
    main()
