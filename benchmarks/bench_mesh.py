"""Mesh benchmarks: pose latency agent -> sink on loopback, and radio traffic per robot.

    .venv/bin/python benchmarks/bench_mesh.py            # both
    .venv/bin/python benchmarks/bench_mesh.py latency    # target p99 <= 5 ms
    .venv/bin/python benchmarks/bench_mesh.py traffic

Latency: the agent is a separate process (its own GIL, as deployed) publishing PoseMsg with the
recommended QoS (Congestion.DROP, INTERACTIVE_HIGH, express) and the send time in ``t``; the
sink process takes ``time.monotonic()`` (one clock for all processes on a host) when the decoded
message reaches its event loop. Direct = agent router -> sink router; relay = agent -> relay
router -> sink, the multi-hop path. All sessions are routers, as in deployment.

Traffic: a robot drives a corridor with the real ``teamd.grid`` at the paper's rates (LiDAR 5 Hz,
0.22 m/s, poses 10 Hz, changed tiles 1 Hz; Table II). Payload bytes come from ``teamd.wire``;
bytes on the TCP link (Zenoh framing, keep-alives) are measured through a counting proxy while
the same stream is replayed in real time. Compared with sending the whole map every second.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from teamd.grid import GridConfig, OccupancyGrid
from teamd.mesh import (
    Congestion,
    Mesh,
    Overflow,
    Priority,
    free_tcp_port,
    loopback_settings,
)
from teamd.wire import Keys, PoseMsg, RangeObs, RangesMsg, TileMsg, decode, encode

KEYS = Keys("bench")
COV = (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-3)
WARMUP_S = 1.0


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(q / 100 * len(ordered)) - 1)]


# ------------------------------------------------------------------------------------- latency


async def agent(connect_port: int, rate_hz: float, duration_s: float) -> None:
    """Child process: publish poses at ``rate_hz`` on an absolute schedule."""
    async with Mesh(loopback_settings(None, [connect_port])) as mesh:
        pub = mesh.publisher(
            KEYS.pose(1),
            congestion=Congestion.DROP,
            priority=Priority.INTERACTIVE_HIGH,
            express=True,
        )
        await pub.wait_matching(10.0)
        period = 1.0 / rate_hz
        start = time.monotonic()
        n_total = int((WARMUP_S + duration_s) * rate_hz)
        for seq in range(n_total):
            await asyncio.sleep(max(0.0, start + seq * period - time.monotonic()))
            msg = PoseMsg(
                robot=1, t=time.monotonic(), seq=seq, x=0.1, y=0.2, theta=0.3, cov=COV,
                source="fix", n_anchors=3,
            )  # fmt: skip
            pub.put(encode(msg))


async def relay(listen_port: int, connect_port: int) -> None:
    """Child process: a router between agent and sink, until stdin closes."""
    async with Mesh(loopback_settings(listen_port, [connect_port])):
        await asyncio.to_thread(sys.stdin.read)


async def latency_run(rate_hz: float, duration_s: float, via_relay: bool) -> dict[str, float]:
    sink_port = free_tcp_port()
    exe = [sys.executable, __file__]
    async with Mesh(loopback_settings(sink_port)) as sink:
        sub = sink.subscribe(KEYS.all_poses(), maxsize=100_000, overflow=Overflow.DROP_NEWEST)
        procs: list[asyncio.subprocess.Process] = []
        connect = sink_port
        try:
            if via_relay:
                relay_port = free_tcp_port()
                procs.append(
                    await asyncio.create_subprocess_exec(
                        *exe, "_relay", str(relay_port), str(sink_port), stdin=subprocess.PIPE
                    )
                )
                connect = relay_port
            procs.append(
                await asyncio.create_subprocess_exec(
                    *exe, "_agent", str(connect), str(rate_hz), str(duration_s)
                )
            )
            n_total = int((WARMUP_S + duration_s) * rate_hz)
            n_warm = int(WARMUP_S * rate_hz)
            lat_ms: list[float] = []
            seen: set[int] = set()
            deadline = time.monotonic() + WARMUP_S + duration_s + 20.0
            while time.monotonic() < deadline:
                try:
                    async with asyncio.timeout(max(0.1, deadline - time.monotonic())):
                        sample = await sub.recv()
                except TimeoutError:
                    break
                msg = decode(sample.key, sample.payload, KEYS)
                now = time.monotonic()
                assert isinstance(msg, PoseMsg)
                seen.add(msg.seq)
                if msg.seq >= n_warm:
                    lat_ms.append((now - msg.t) * 1e3)
                if msg.seq == n_total - 1:
                    break
        finally:
            for proc in procs:
                if proc.stdin is not None:
                    proc.stdin.close()
                try:
                    async with asyncio.timeout(10.0):
                        await proc.wait()
                except TimeoutError:
                    proc.kill()
                    await proc.wait()
    expected = n_total - n_warm
    return {
        "n": len(lat_ms),
        "lost": expected - len([s for s in seen if s >= n_warm]),
        "median": statistics.median(lat_ms),
        "p90": percentile(lat_ms, 90),
        "p99": percentile(lat_ms, 99),
        "max": max(lat_ms),
    }


async def latency() -> None:
    print("pose latency agent -> sink, loopback, separate processes (ms)")
    print(f"{'path':<28}{'n':>6}{'lost':>6}{'median':>9}{'p90':>8}{'p99':>8}{'max':>8}")
    for via_relay in (False, True):
        for rate_hz, duration_s in ((10.0, 30.0), (100.0, 15.0)):
            r = await latency_run(rate_hz, duration_s, via_relay)
            name = f"{'via relay (2 hops)' if via_relay else 'direct (1 hop)'} @ {rate_hz:g} Hz"
            print(
                f"{name:<28}{r['n']:>6.0f}{r['lost']:>6.0f}{r['median']:>9.3f}"
                f"{r['p90']:>8.3f}{r['p99']:>8.3f}{r['max']:>8.3f}"
            )


# ------------------------------------------------------------------------------------- traffic

CORRIDOR_HALF_WIDTH_M = 1.0
SPEED_MPS = 0.22  # paper Table II: max drive speed
LIDAR_HZ = 5.0
POSE_HZ = 10.0
MAP_HZ = 1.0
MAX_RANGE_M = 3.5  # LDS-01


def corridor_scan(x_m: float, y_m: float, theta_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Ranges (360,) to the walls y = ±w of a straight corridor; NaN beyond max range."""
    angles = np.deg2rad(np.arange(360.0))
    s = np.sin(theta_rad + angles)
    with np.errstate(divide="ignore"):
        r = np.where(
            s > 0,
            (CORRIDOR_HALF_WIDTH_M - y_m) / s,
            np.where(s < 0, (-CORRIDOR_HALF_WIDTH_M - y_m) / s, np.inf),
        )
    r = np.where(r <= MAX_RANGE_M, r, np.nan)
    return r, angles


Batch = list[tuple[str, bytes]]


def simulate(drive_s: float) -> tuple[list[Batch], OccupancyGrid]:
    """Drive ``drive_s`` seconds; returns the (key, TileMsg payload) batch of each map publish."""
    grid = OccupancyGrid(GridConfig())
    batches: list[Batch] = []
    rng = np.random.default_rng(7)
    t = 0.0
    step = 1.0 / LIDAR_HZ
    for k in range(int(drive_s * LIDAR_HZ)):
        t = k * step
        pose = (SPEED_MPS * t, 0.05 * math.sin(0.3 * t), 0.02 * math.sin(0.5 * t))
        ranges, angles = corridor_scan(*pose)
        ranges = ranges + rng.normal(0.0, 0.01, ranges.shape)  # Table II LiDAR sigma 0.01
        grid.integrate_scan(pose, ranges, angles, MAX_RANGE_M, 0.12)
        if (k + 1) % int(LIDAR_HZ / MAP_HZ) == 0:
            batch = []
            for tkey in sorted(grid.pop_dirty()):
                msg = TileMsg(
                    robot=1, t=t, tx=tkey[0], ty=tkey[1], version=grid.version(tkey),
                    resolution_m=0.05, tile_cells=64, data=grid.encode_tile(tkey),
                )  # fmt: skip
                batch.append((KEYS.tile(1, *tkey), encode(msg)))
            batches.append(batch)
    return batches, grid


def whole_map_bytes(grid: OccupancyGrid) -> int:
    total = 0
    for tkey in grid.tiles:
        msg = TileMsg(
            robot=1, t=0.0, tx=tkey[0], ty=tkey[1], version=grid.version(tkey),
            resolution_m=0.05, tile_cells=64, data=grid.encode_tile(tkey),
        )  # fmt: skip
        total += len(encode(msg)) + len(KEYS.tile(1, *tkey))
    return total


class CountingProxy:
    """TCP forwarder between two Zenoh sessions that counts the bytes in each direction."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.up = 0  # towards the target (the sink)
        self.down = 0
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._on_client, "127.0.0.1", 0)
        port: int = self._server.sockets[0].getsockname()[1]
        return port

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)

        async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter, up: bool) -> None:
            with contextlib.suppress(ConnectionError):
                while data := await src.read(65536):
                    if up:
                        self.up += len(data)
                    else:
                        self.down += len(data)
                    dst.write(data)
                    await dst.drain()
            dst.close()

        for coro in (pump(reader, up_writer, True), pump(up_reader, writer, False)):
            task = asyncio.create_task(coro)
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


async def measure_on_wire(batches: list[Batch], seconds: int) -> tuple[float, float, int]:
    """Replay poses + tile batches in real time through the proxy; (B/s up, B/s down, payload)."""
    sink_port = free_tcp_port()
    async with Mesh(loopback_settings(sink_port)) as sink:
        proxy = CountingProxy(sink_port)
        proxy_port = await proxy.start()
        try:
            async with Mesh(loopback_settings(None, [proxy_port])) as robot:
                poses = sink.subscribe(
                    KEYS.all_poses(), maxsize=4096, overflow=Overflow.DROP_NEWEST
                )
                tiles = sink.subscribe(
                    KEYS.all_tiles(), maxsize=65536, overflow=Overflow.DROP_NEWEST
                )
                pose_pub = robot.publisher(
                    KEYS.pose(1), priority=Priority.INTERACTIVE_HIGH, express=True
                )
                await pose_pub.wait_matching(10.0)
                await asyncio.sleep(1.0)  # let the link settle before counting
                up0, down0 = proxy.up, proxy.down
                payload = 0
                start = time.monotonic()
                n_pose = int(seconds * POSE_HZ)
                for i in range(n_pose):
                    await asyncio.sleep(max(0.0, start + i / POSE_HZ - time.monotonic()))
                    msg = PoseMsg(
                        robot=1, t=time.monotonic(), seq=i, x=1.0, y=0.1, theta=0.01, cov=COV,
                        source="fix", n_anchors=3,
                    )  # fmt: skip
                    data = encode(msg)
                    pose_pub.put(data)
                    payload += len(data)
                    if i % int(POSE_HZ / MAP_HZ) == 0:
                        for key, tile in batches[(i // int(POSE_HZ)) % len(batches)]:
                            robot.put(key, tile)
                            payload += len(tile)
                await asyncio.sleep(max(0.0, start + seconds - time.monotonic()))
                elapsed = time.monotonic() - start
                up, down = proxy.up - up0, proxy.down - down0
                print(f"  received at sink: {poses.received} poses, {tiles.received} tiles")
        finally:
            await proxy.close()
    return up / elapsed, down / elapsed, payload


async def traffic() -> None:
    pose_b = len(encode(PoseMsg(
        robot=1, t=1234.5, seq=123456, x=12.3, y=-4.5, theta=0.7, cov=COV,
        source="fix", n_anchors=3,
    )))  # fmt: skip
    ranges_b = len(encode(RangesMsg(
        robot=1, t=1234.5, window=42,
        anchors=[RangeObs(peer=p, mean_m=2.0, spread_m=0.05, n=10) for p in (0, 2, 3)],
        x=12.3, y=-4.5, theta=0.7, cov=COV, odom_increment=(1.1, 0.0, 0.01), odom_cov=COV,
        odom_from_window=38,
    )))  # fmt: skip
    print(f"payload sizes (msgpack): PoseMsg {pose_b} B, RangesMsg (3 anchors) {ranges_b} B")

    drive_s = 600.0
    t0 = time.monotonic()
    batches, grid = simulate(drive_s)
    sim_s = time.monotonic() - t0
    sizes = [sum(len(p) for _, p in batch) for batch in batches]
    counts = [len(batch) for batch in batches]
    print(
        f"corridor drive {drive_s:.0f} s at {SPEED_MPS} m/s ({SPEED_MPS * drive_s:.0f} m),"
        f" simulated in {sim_s:.1f} s: {len(grid.tiles)} tiles in the map"
    )
    print(
        f"changed tiles per 1 s publish: median {statistics.median(counts):.0f},"
        f" max {max(counts)}; bytes per publish: median {statistics.median(sizes):.0f},"
        f" max {max(sizes)}"
    )
    delta_bps = pose_b * POSE_HZ + statistics.mean(sizes) * MAP_HZ
    print(
        f"payload while driving: poses {pose_b * POSE_HZ:.0f} B/s + map deltas"
        f" {statistics.mean(sizes) * MAP_HZ:.0f} B/s = {delta_bps:.0f} B/s"
    )
    print("whole map every second instead of deltas (payload + key), as the map grows:")
    for minutes in (1, 5, 10):
        _, g = simulate(minutes * 60.0) if minutes < 10 else (None, grid)
        whole = whole_map_bytes(g)
        print(
            f"  after {minutes:>2} min driving: {len(g.tiles):>4} tiles, whole map {whole:>7} B/s"
            f" vs deltas {statistics.mean(sizes):.0f} B/s -> {whole / statistics.mean(sizes):.1f}x"
        )
    print("4-robot TDMA (one moves at a time; standing robots skip redundant scans):")
    print(
        f"  mean per robot {pose_b * POSE_HZ + statistics.mean(sizes) * MAP_HZ / 4:.0f} B/s payload"
    )

    seconds = 20
    up, down, payload = await measure_on_wire(batches, seconds)
    print(
        f"on the TCP link robot -> sink over {seconds} s (poses + replayed tile batches):"
        f" {up:.0f} B/s up, {down:.0f} B/s down; payload {payload / seconds:.0f} B/s,"
        f" framing overhead {(up - payload / seconds) / (payload / seconds) * 100:.1f}%"
    )


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_agent":
        asyncio.run(agent(int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "_relay":
        asyncio.run(relay(int(sys.argv[2]), int(sys.argv[3])))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", nargs="?", choices=["latency", "traffic", "all"], default="all")
    args = parser.parse_args()
    if args.what in ("latency", "all"):
        asyncio.run(latency())
    if args.what in ("traffic", "all"):
        asyncio.run(traffic())


if __name__ == "__main__":
    main()
