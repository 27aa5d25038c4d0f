"""Sink CPU at fleet scale: N robots x (10 Hz poses + 1 Hz changed tiles) over loopback Zenoh.

    .venv/bin/python benchmarks/bench_sink.py                      # 100 robots, 60 s measured
    .venv/bin/python benchmarks/bench_sink.py --robots 100 --duration 60 --warmup 10

Target: the sink process below 50 % of one core at 100 robots.

The publisher is a separate process (its own GIL, as robots are separate machines) with one
router session, like a robot's, connected to the sink's router. Every robot sends a PoseMsg at
10 Hz and, once a second at its own phase, the tiles its LiDAR changed: the tiles within 3.5 m
(the LDS-01 range) of where it drives, at 0.22 m/s (paper Table II), on a 10 x 10 layout 8 m
apart, so the map grows over the run as a real one does. Tile payloads are real
``teamd.grid`` tiles (a corridor scanned with the real grid), so inflating and fusing them costs
what it costs in a mission. The sink is :class:`teamd.sink.Sink` as ``teamd sink`` runs it:
status every second, outputs (YAML + PGM + PNG) every 5 s in a worker thread, persistence in
batches every 2 s. CPU is ``time.process_time()`` of the sink process over the measured
window (every thread: asyncio loop, Zenoh's threads, the writer). At the end the publisher
stops and the sink's holdings are checked against what was sent (the last version of every
tile must be held).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from teamd.config import SinkConfig
from teamd.grid import GridConfig, OccupancyGrid
from teamd.mesh import Mesh, free_tcp_port, loopback_settings
from teamd.sink import Sink
from teamd.tdma_clock import RealClock
from teamd.wire import Keys, PoseMsg, TileMsg, encode

KEYS = Keys("bench")
COV = (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-3)
SPEED_MPS = 0.22
LIDAR_RANGE_M = 3.5
SPACING_M = 8.0
TILE_M = 64 * 0.05


def tile_pool(n: int = 64) -> list[bytes]:
    """Encoded tiles of a corridor scanned with the real grid: realistic sizes and contents."""
    grid = OccupancyGrid(GridConfig())
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    pool: list[bytes] = []
    x = 0.0
    while len(pool) < n:
        # walls at y = +-1.5 m, the far end open: hits on the walls, no return along the axis
        s = np.sin(angles)
        r = np.where(np.abs(s) > 1e-3, 1.5 / np.maximum(np.abs(s), 1e-3), np.inf)
        grid.integrate_scan((x, 0.0, 0.0), np.minimum(r, 4.0), angles, 3.5, 0.12)
        x += 0.3
        for key in sorted(grid.pop_dirty()):
            pool.append(grid.encode_tile(key))
    return pool[:n]


# ----------------------------------------------------------------------------------- publisher


async def publish(port: int, robots: int, duration_s: float) -> None:
    """Child process: the fleet's traffic on an absolute 10 Hz schedule, then a summary."""
    pool = tile_pool()
    async with Mesh(loopback_settings(free_tcp_port(), [port])) as mesh:
        t0 = time.monotonic()
        versions: dict[tuple[int, int, int], int] = {}
        seq = 0
        sent_poses = sent_tiles = 0
        late = 0
        tick = 0
        while True:
            now = time.monotonic() - t0
            if now >= duration_s:
                break
            seq += 1
            for r in range(robots):
                gx, gy = (r % 10) * SPACING_M, (r // 10) * SPACING_M
                # each robot drives a square of side SPACING_M around its start
                d = (SPEED_MPS * now) % (4 * SPACING_M)
                side, along = divmod(d, SPACING_M)
                x, y = [
                    (gx + along, gy),
                    (gx + SPACING_M, gy + along),
                    (gx + SPACING_M - along, gy + SPACING_M),
                    (gx, gy + SPACING_M - along),
                ][int(side)]
                msg = PoseMsg(
                    robot=r, t=now, seq=seq, x=x, y=y, theta=0.0, cov=COV, source="fix",
                    n_anchors=3, moving=True,
                )  # fmt: skip
                mesh.put(KEYS.pose(r), encode(msg))
                sent_poses += 1
                if r % 10 != tick % 10:
                    continue
                tx0 = math.floor((x - LIDAR_RANGE_M) / TILE_M)
                tx1 = math.floor((x + LIDAR_RANGE_M) / TILE_M)
                ty0 = math.floor((y - LIDAR_RANGE_M) / TILE_M)
                ty1 = math.floor((y + LIDAR_RANGE_M) / TILE_M)
                for tx in range(tx0, tx1 + 1):
                    for ty in range(ty0, ty1 + 1):
                        v = versions.get((r, tx, ty), 0) + 1
                        versions[(r, tx, ty)] = v
                        tile = TileMsg(
                            robot=r, t=now, tx=tx, ty=ty, version=v, resolution_m=0.05,
                            tile_cells=64, data=pool[(r * 7 + tx * 3 + ty + v) % len(pool)],
                        )  # fmt: skip
                        mesh.put(KEYS.tile(r, tx, ty), encode(tile))
                        sent_tiles += 1
            tick += 1
            wait = t0 + tick * 0.1 - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            else:
                late += 1
        # let the last puts drain before the session closes
        await asyncio.sleep(1.0)
    print(
        json.dumps(
            {
                "poses": sent_poses,
                "tiles": sent_tiles,
                "distinct_tiles": len(versions),
                "late_ticks": late,
                "ticks": tick,
                "final": [[r, tx, ty, v] for (r, tx, ty), v in versions.items()],
            }
        ),
        flush=True,
    )


# ----------------------------------------------------------------------------------- the sink


async def run_sink(robots: int, duration_s: float, warmup_s: float) -> None:
    port = free_tcp_port()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = SinkConfig(
            team="bench",
            out_dir=Path(tmp) / "out",
            state_dir=Path(tmp) / "state",
            mesh=loopback_settings(port),
        )
        async with Mesh(cfg.mesh) as mesh:
            sink = Sink(cfg, mesh, RealClock())
            task = asyncio.create_task(sink.run(), name="sink")
            total_s = warmup_s + duration_s
            proc = await asyncio.create_subprocess_exec(
                sys.executable, __file__, "--publisher", str(port),
                "--robots", str(robots), "--duration", str(total_s),
                stdout=subprocess.PIPE,
            )  # fmt: skip
            await asyncio.sleep(warmup_s)
            c0, w0 = time.process_time(), time.monotonic()
            p0, t0 = sink.counters.poses, sink.counters.tiles
            samples: list[float] = []
            while time.monotonic() - w0 < duration_s:
                cs, ws = time.process_time(), time.monotonic()
                await asyncio.sleep(5.0)
                samples.append((time.process_time() - cs) / (time.monotonic() - ws))
            cpu = (time.process_time() - c0) / (time.monotonic() - w0)
            wall = time.monotonic() - w0
            rx_poses, rx_tiles = sink.counters.poses - p0, sink.counters.tiles - t0
            assert proc.stdout is not None
            out = await proc.stdout.read()
            await proc.wait()
            await asyncio.sleep(1.0)  # the last tiles in flight
            # what a status tick used to cost: fuse the whole map every second
            old = []
            for _ in range(5):
                s = time.perf_counter()
                sink.merged.merged().explored_area_m2()
                old.append(time.perf_counter() - s)
            new = []
            for _ in range(5):
                s = time.perf_counter()
                sink.status()
                new.append(time.perf_counter() - s)
            s = time.perf_counter()
            sink.write_outputs()
            write_s = time.perf_counter() - s
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
    pub = json.loads(out)
    holdings = sink.merged.holdings()
    missing = sum(
        1 for r, tx, ty, v in pub["final"] if holdings.get(str(r), {}).get((tx, ty), -1) < v
    )
    st = sink.status()
    c = sink.counters
    print(f"robots {robots}, measured {wall:.1f} s after {warmup_s:.0f} s warm-up")
    print(
        f"sink CPU: {100 * cpu:.1f} % of one core (5-s windows: median "
        f"{100 * statistics.median(samples):.1f} %, max {100 * max(samples):.1f} %); target < 50 %"
    )
    print(
        f"received: {rx_poses / wall:.0f} poses/s, {rx_tiles / wall:.0f} tiles/s "
        f"(offered {robots * 10} poses/s, {pub['tiles'] / (warmup_s + duration_s):.0f} tiles/s)"
    )
    print(
        f"map: {st['map_tiles']} fused tiles, {st['map_area_m2']:.0f} m2; "
        f"{pub['distinct_tiles']} robot tiles sent, {missing} missing their last version"
    )
    print(
        f"persisted {c.tiles_persisted} tiles in {c.persist_batches} fsynced batches; "
        f"{c.writes} map writes; drops {st['drops']}"
    )
    print(
        f"status() {1e3 * statistics.median(new):.2f} ms; a full re-fuse of this map (the old "
        f"status) {1e3 * statistics.median(old):.1f} ms; one map write {1e3 * write_s:.0f} ms"
    )
    print(
        f"publisher: {pub['late_ticks']} of {pub['ticks']} ticks late; sink max RSS "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, default=100)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--warmup", type=float, default=10.0)
    ap.add_argument("--publisher", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.publisher is not None:
        asyncio.run(publish(a.publisher, a.robots, a.duration))
    else:
        asyncio.run(run_sink(a.robots, a.duration, a.warmup))


if __name__ == "__main__":
    main()
