"""The grid's free-space evidence and free class against the LiDAR rate: map error at 5 Hz
and with the scans throttled to 0.1 Hz, by the harness's own rule, for several
(``l_free``, ``free_probability``).

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_throttled_map.py [RUN_DIR WORLD]

RUN_DIR is a mission directory of ``teamd eval`` (``teamd-eval/runs/<world>-team-tdma-5hz``,
with its ``logs/`` and ``seen_truth.npz``). Without one, a 600 s lava-tube TDMA mission is run
first (about a minute). Each robot's scans are replayed at TEAM's own poses by the agents' rule
(:meth:`teamd.eval.metrics.ScanReplay.agent_rule`) into a grid with the given ``l_free``; the
throttled log keeps the scans a 0.1 Hz LiDAR delivers (:func:`teamd.eval.harness._throttled`).
Printed per variant: the absolute pixel error and coverage of both maps against the
seen-region truth, their ratio (the target is ≤ 1.5) and the occupied-cell F1.
"""

from __future__ import annotations

import asyncio
import sys
import tempfile
from pathlib import Path

import numpy as np

from teamd.eval import harness as h
from teamd.eval import metrics as em
from teamd.grid import GridConfig
from teamd.mission import MissionSettings, mission
from teamd.sim.logs import SensorLog, read_sensor_log
from teamd.sim.world import load_world

# (l_free, free_probability): the old default, stronger free evidence, a looser free class.
VARIANTS = ((-0.375, 0.35), (-0.625, 0.35), (-0.75, 0.35), (-0.375, 0.41))


def _map(
    truths: h.Truths, slog: SensorLog, traj: dict[int, np.ndarray], l_free: float, p_free: float
) -> dict[str, float]:
    poses = {
        rid: em.interp_poses(slog.robots[rid].scan_t_s, traj[rid][:, 0], traj[rid][:, 4:7])
        for rid in slog.robot_ids
    }
    cfg = GridConfig(resolution_m=truths.seen.resolution_m, l_free=l_free, free_probability=p_free)
    end = max(float(r.scan_t_s[-1]) for r in slog.robots.values() if r.n_scans)
    _, replay = h._replay(truths.seen, slog, poses, np.array([end]), agent_rule=True, config=cfg)
    return h._map_final_dict(replay.merged(), truths)


def main(run_dir: Path, world: str) -> None:
    slog = read_sensor_log(run_dir / "logs")
    whole = h.world_truth(load_world(world, seed=0, n_robots=len(slog.robot_ids)))
    seen_path = run_dir / "seen_truth.npz"
    seen = h._load_seen(seen_path, whole) if seen_path.is_file() else h.seen_truth(whole, slog)
    truths = h.Truths(whole, seen)
    traj = h._read_trajectories(run_dir / "trajectories.csv")
    lo = h._throttled(slog, 0.1)
    n5, n01 = (sum(r.n_scans for r in g.robots.values()) for g in (slog, lo))
    print(f"{run_dir.name}: {n5} scans at 5 Hz, {n01} at 0.1 Hz")
    for lf, pf in VARIANTS:
        a, b = _map(truths, slog, traj, lf, pf), _map(truths, lo, traj, lf, pf)
        print(
            f"l_free {lf:+.4f}, free below p {pf:.2f}: 5 Hz "
            f"{a['absolute_pixel_error']:6.0f} cells wrong, coverage "
            f"{a['coverage']:.3f}, F1 {a['occupied_f1']:.3f} | 0.1 Hz "
            f"{b['absolute_pixel_error']:6.0f}, {b['coverage']:.3f}, F1 {b['occupied_f1']:.3f}"
            f" | ratio {b['absolute_pixel_error'] / a['absolute_pixel_error']:.2f}"
        )


if __name__ == "__main__":
    if len(sys.argv) == 3:
        main(Path(sys.argv[1]), sys.argv[2])
    else:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "lavatube-team-tdma-5hz"
            ms = MissionSettings(
                world="lavatube",
                duration_s=600.0,
                speedup=40.0,
                out_dir=out,
                progress=False,
                sample_hz=10.0,
            )
            asyncio.run(mission(ms))
            main(out, "lavatube")
