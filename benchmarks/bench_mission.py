"""`teamd sim` as a benchmark: wall time, simulation lag, localisation, map, radio traffic.

    .venv/bin/python benchmarks/bench_mission.py               # 4 robots, lavatube, 25 min
    .venv/bin/python benchmarks/bench_mission.py --robots 16 --duration 300 --speedup 5
    .venv/bin/python benchmarks/bench_mission.py --robots 4 --duration 300 --profile prof.out

Target: 4 robots in ``lavatube`` for 25 simulated minutes in under 2 minutes of wall time,
at the default speed-up of 20.

It runs :func:`teamd.mission.mission` unchanged, with two probes patched in from outside:

- the physics' delay behind the requested pace: the agents and the sink wait on simulated
  time (``teamd.sim.clock.SimClock``), so a machine that cannot keep up slows the whole mission
  (never desynchronises it); ``pace.now() - sim.t_s`` sampled every 50 ms says by how much;
- radio traffic: every ``Mesh.put`` of an agent (poses, tiles, ranges), counted in payload
  bytes per robot. "Whole map every second" is, per robot and simulated second, the sum of the
  latest encoded size of every tile it has, i.e. what it would send if it sent its whole map
  at the map rate instead of the tiles that changed. (Map-query replies and Zenoh framing are
  not counted; benchmarks/bench_mesh.py measures framing.)
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import csv
import math
import pstats
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import teamd.mission as mission_mod
from teamd.mesh import Mesh
from teamd.mission import MissionSettings, mission
from teamd.sim.simulation import Simulation
from teamd.tdma_clock import Clock
from teamd.wire import InvalidMessage, KeyKind, Keys

KEYS = Keys("team")


BEHIND_S: list[float] = []  # pace.now() - sim.t_s every 50 ms: how far the physics trails
SIM_T_S: list[float] = []


async def _probed_step(sim: Simulation, pace: Clock) -> None:
    """teamd.mission.step_simulation with the physics' delay behind the pace clock sampled."""

    async def sample() -> None:
        while True:
            BEHIND_S.append(max(0.0, pace.now() - sim.t_s))
            SIM_T_S.append(sim.t_s)
            await asyncio.sleep(0.05)

    sampler = asyncio.ensure_future(sample())
    try:
        await _STEP(sim, pace)
    finally:
        sampler.cancel()


_STEP = mission_mod.step_simulation


class Traffic:
    """Payload bytes put by each robot, by kind, and the whole-map equivalent."""

    def __init__(self) -> None:
        self.bytes: dict[int, dict[KeyKind, int]] = defaultdict(lambda: defaultdict(int))
        self.count: dict[int, dict[KeyKind, int]] = defaultdict(lambda: defaultdict(int))
        self.tile_sizes: dict[int, dict[tuple[int, int], int]] = defaultdict(dict)
        self.whole_map: dict[int, int] = defaultdict(int)
        self.second: dict[int, int] = {}
        self.t_last: dict[int, float] = {}

    def put(self, key: str, payload: bytes) -> None:
        try:
            parsed = KEYS.parse(key)
        except InvalidMessage:
            return
        r = parsed.robot
        self.bytes[r][parsed.kind] += len(payload)
        self.count[r][parsed.kind] += 1
        if parsed.kind is KeyKind.TILE and parsed.tile is not None:
            self.tile_sizes[r][parsed.tile] = len(payload)
        elif parsed.kind is KeyKind.POSE:
            t = float(msgpack.unpackb(payload)["t"])
            self.t_last[r] = t
            sec = math.floor(t)
            if self.second.get(r) != sec:
                self.second[r] = sec
                self.whole_map[r] += sum(self.tile_sizes[r].values())


def error_timeline(path: Path, duration_s: float) -> dict[int, list[float]]:
    """Per robot, the largest position error in each fifth of the mission."""
    out: dict[int, list[float]] = defaultdict(lambda: [0.0] * 5)
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            t = float(row["t"])
            dx = float(row["est_x"]) - float(row["true_x"])
            err = math.hypot(dx, float(row["est_y"]) - float(row["true_y"]))
            k = min(4, int(5 * t / duration_s))
            out[int(row["robot"])][k] = max(out[int(row["robot"])][k], err)
    return dict(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", default="lavatube")
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--duration", type=float, default=1500.0, help="simulated seconds")
    ap.add_argument("--speedup", type=float, default=20.0, help="as `teamd sim` (default 20)")
    ap.add_argument("--estimator", default="ekf")
    ap.add_argument(
        "--range-bias",
        choices=["off", "global", "pair"],
        default=None,
        help="override AgentConfig.range_bias (off skips the bias calibration window, which "
        "with 11+ robots never fits a 5 s window: see docs/pending/team.md)",
    )
    ap.add_argument("--profile", type=Path, default=None, help="write cProfile stats here")
    a = ap.parse_args()

    traffic = Traffic()
    original_put = Mesh.put

    def counting_put(self: Mesh, key: str, payload: bytes, **kw: Any) -> None:
        traffic.put(key, payload)
        original_put(self, key, payload, **kw)

    Mesh.put = counting_put  # type: ignore[method-assign]
    if a.range_bias is not None:
        agent_config = mission_mod.AgentConfig

        def with_bias(**kw: Any) -> Any:
            return agent_config(**kw, range_bias=a.range_bias)

        mission_mod.AgentConfig = with_bias  # type: ignore[misc,assignment]
    mission_mod.step_simulation = _probed_step

    with tempfile.TemporaryDirectory() as tmp:
        s = MissionSettings(
            world=a.world, robots=a.robots, duration_s=a.duration, speedup=a.speedup,
            estimator=a.estimator, out_dir=Path(tmp), progress=False, write_logs=False,
        )  # fmt: skip
        prof = cProfile.Profile() if a.profile else None
        w0, c0 = time.monotonic(), time.process_time()
        if prof is not None:
            prof.enable()
        result = asyncio.run(mission(s))
        if prof is not None:
            prof.disable()
        wall, cpu = time.monotonic() - w0, time.process_time() - c0
        timeline = error_timeline(Path(tmp) / "trajectories.csv", a.duration)
    m = result.metrics
    behind = BEHIND_S or [0.0]
    loc = m["localization"]["overall"]  # type: ignore[index]
    mp = m["map"]
    assert isinstance(mp, dict)
    print(
        f"{a.world}, {a.robots} robots, {a.duration:.0f} s simulated at {a.speedup:g}x "
        f"(estimator {a.estimator}, range bias {a.range_bias or 'default'})"
    )
    agents = m["agents"]
    assert isinstance(agents, dict)
    fixes = [v["counters"]["fixes"] for v in agents.values()]
    print(f"fixes per robot: min {min(fixes)}, median {statistics.median(fixes):.0f}")
    print(
        f"wall {wall:.1f} s (mission's own wall_s {m['wall_s']:.1f} s; ideal "
        f"{a.duration / a.speedup:.1f} s), CPU {cpu:.1f} s = {cpu / wall:.2f} cores"
    )
    # The agents wait on simulated time (SimClock): a machine that cannot keep up slows the
    # whole mission rather than letting the physics lag the agents; this is that slowdown.
    growth = [b - a for a, b in zip(behind, behind[20:], strict=False)] or [0.0]
    print(
        f"achieved {a.duration / m['wall_s']:.1f}x overall (incl. opening routers); physics "
        f"behind the {a.speedup:g}x pace by {max(behind):.1f} s at the end "
        f"(worst 1-s slip {max(growth):.2f} s)"
    )
    print(
        f"localisation: RMSE {loc['rmse_m']:.3f} m, p95 {loc['p95_m']:.3f} m, "
        f"max {loc['max_m']:.3f} m"
    )
    print("localisation error by robot, max over each fifth of the run (m):")
    for rid, maxes in sorted(timeline.items()):
        print(f"  robot {rid}: " + "  ".join(f"{e:6.2f}" for e in maxes))
    print(
        f"map: known error {mp['known_error']:.4f}, coverage {mp['coverage']:.4f}, "
        f"occupied precision {mp['occupied_precision']:.3f}, explored "
        f"{mp['explored_area_m2']:.1f} m2, absolute pixel error {mp['absolute_pixel_error']}"
    )
    dur = a.duration
    per: dict[str, list[float]] = defaultdict(list)
    for r in sorted(traffic.bytes):
        b = traffic.bytes[r]
        per["pose"].append(b[KeyKind.POSE] / dur)
        per["tile"].append(b[KeyKind.TILE] / dur)
        per["ranges"].append(b[KeyKind.RANGES] / dur)
        per["whole"].append(traffic.whole_map[r] / dur)
        per["pose_hz"].append(traffic.count[r][KeyKind.POSE] / dur)
        per["tile_hz"].append(traffic.count[r][KeyKind.TILE] / dur)
    mean = {k: statistics.fmean(v) for k, v in per.items()}
    sent = mean["pose"] + mean["tile"] + mean["ranges"]
    print(
        f"radio per robot (mean of {len(traffic.bytes)}): poses {mean['pose']:.0f} B/s "
        f"({mean['pose_hz']:.1f} msg/s), map deltas {mean['tile']:.0f} B/s "
        f"({mean['tile_hz']:.2f} tiles/s), ranges {mean['ranges']:.0f} B/s; total {sent:.0f} B/s"
    )
    print(
        f"whole map every second instead: {mean['whole']:.0f} B/s for the map "
        f"({mean['whole'] / max(mean['tile'], 1e-9):.1f}x the deltas; final map "
        f"{statistics.fmean(sum(t.values()) for t in traffic.tile_sizes.values()) / 1024:.0f}"
        f" KiB per robot)"
    )
    if prof is not None:
        prof.dump_stats(a.profile)
        st = pstats.Stats(prof)
        st.sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()
