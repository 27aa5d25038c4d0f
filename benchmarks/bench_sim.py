"""How fast the simulator runs: physics + sensors + the simple drive control, no agents.

Runs :func:`teamd.sim.simulation.drive_standalone` for several team sizes in both driving
modes and prints the real-time factor (simulated seconds per wall second; median of the
repeats) and the wall cost per simulated second, so the growth with the number of robots
shows: first for the whole loop (simulator + every robot's drive control), then for the
simulator alone (``Simulation.step``: physics, odometry, LiDAR scans, logging).

    .venv/bin/python benchmarks/bench_sim.py                      # 4..64 robots, lavatube
    .venv/bin/python benchmarks/bench_sim.py --robots 64 --duration 120 --repeats 5

Set-up (loading the world, the clearance tables) is timed apart and not counted.
``tdma`` is the paper's testbed protocol (one robot drives at a time; the others' scans reuse
their wall raycasts); ``concurrent`` is the paper's simulation setting (everyone drives, every
scan is a fresh raycast), the worst case.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from teamd.sim.simulation import Simulation, drive_standalone
from teamd.sim.world import load_world


def _one(world_name: str, n: int, mode: str, duration_s: float, seed: int) -> dict[str, float]:
    world = load_world(world_name, seed=seed, n_robots=n)
    t0 = time.perf_counter()
    sim = Simulation(world, seed=seed)
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    drive_standalone(sim, duration_s, mode)  # type: ignore[arg-type]
    run_s = time.perf_counter() - t0
    return {
        "init_s": init_s,
        "run_s": run_s,
        "factor": duration_s / run_s,
        "sim_factor": duration_s / sim.busy_s,
        "sim_ms_per_sim_s": 1e3 * sim.busy_s / duration_s,
        "ms_per_sim_s": 1e3 * run_s / duration_s,
        "rays_per_sim_s": sim.rays_cast / duration_s,
        "scans_per_sim_s": sim.scans_made / duration_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--world", default="lavatube")
    ap.add_argument("--robots", default="4,16,32,64", help="comma-separated team sizes")
    ap.add_argument("--modes", default="tdma,concurrent")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sizes = [int(s) for s in args.robots.split(",")]
    modes = args.modes.split(",")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"world={args.world} duration={args.duration:g} s repeats={args.repeats} "
        f"cpus={os.cpu_count()} load1={load:.2f}"
    )
    print(
        f"{'mode':<11}{'robots':>7}{'x real time':>13}{'ms/sim s':>10}{'ms/robot/sim s':>16}"
        f"{'sim only x':>12}{'sim ms/sim s':>14}{'rays/sim s':>12}{'scans/sim s':>13}"
        f"{'init s':>8}"
    )
    for mode in modes:
        for n in sizes:
            runs = [
                _one(args.world, n, mode, args.duration, args.seed) for _ in range(args.repeats)
            ]
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            print(
                f"{mode:<11}{n:>7}{med['factor']:>13.1f}{med['ms_per_sim_s']:>10.1f}"
                f"{med['ms_per_sim_s'] / n:>16.2f}{med['sim_factor']:>12.1f}"
                f"{med['sim_ms_per_sim_s']:>14.1f}{med['rays_per_sim_s']:>12.0f}"
                f"{med['scans_per_sim_s']:>13.0f}{med['init_s']:>8.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
