"""The data sink daemon: subscribes to every robot's poses and tiles, validates, merges, persists.

- Every message is decoded by ``teamd.wire`` and dropped (and counted by reason) when invalid.
- Tiles go into a :class:`teamd.grid.MergedGrid`, which is idempotent per (robot, tile, version),
  so at-least-once delivery over the mesh (duplicates, reordering) is harmless.
- What it holds is persisted atomically per (robot, tile) in ``state_dir``; a restart resumes
  from there. On start, and whenever a robot (re)appears, the sink asks that robot's queryable
  for the tiles newer than it holds.
- It writes the merged map (ROS map_server YAML + PGM, and a PNG with each robot's trajectory)
  every ``write_period_s``, and a status (robots alive, last pose and source, map area, rates,
  drops) every ``status_period_s``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from teamd.config import SinkConfig
from teamd.errors import WireError
from teamd.grid import GridConfig, MergedGrid, OccupancyGrid
from teamd.mesh import Mesh, Overflow
from teamd.tdma_clock import Clock
from teamd.wire import DropCounter, DropReason, Keys, PoseMsg, TileMsg, TileRequest, decode, encode

log = logging.getLogger(__name__)

__all__ = ["RobotView", "Sink", "TileStore"]


@dataclass
class RobotView:
    robot_id: int
    alive: bool = False
    last_pose: PoseMsg | None = None
    poses: int = 0
    tiles: int = 0
    trajectory: deque[tuple[float, float, float]] = field(
        default_factory=lambda: deque(maxlen=20000)
    )


class TileStore:
    """Per-(robot, tile) files written atomically (temp file, fsync, rename).

    Layout: ``<state_dir>/robot_<id>/<tx>_<ty>.tile``, each a msgpack map
    ``{"version": int, "data": bytes}``. A torn write leaves the old file in place.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def save(self, robot: int, tkey: tuple[int, int], version: int, data: bytes) -> None:
        d = self.root / f"robot_{robot}"
        d.mkdir(exist_ok=True)
        final = d / f"{tkey[0]}_{tkey[1]}.tile"
        tmp = final.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            f.write(msgpack.packb({"version": version, "data": data}))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)

    def load(self) -> list[tuple[int, tuple[int, int], int, bytes]]:
        out = []
        for d in sorted(self.root.glob("robot_*")):
            try:
                robot = int(d.name.removeprefix("robot_"))
            except ValueError:
                continue
            for f in sorted(d.glob("*.tile")):
                try:
                    tx, ty = (int(v) for v in f.stem.split("_"))
                    rec = msgpack.unpackb(f.read_bytes())
                    out.append((robot, (tx, ty), int(rec["version"]), bytes(rec["data"])))
                except (ValueError, KeyError, TypeError, msgpack.UnpackException) as exc:
                    log.warning("sink state: skipping unreadable %s: %s", f, exc)
        return out


class Sink:
    """The data sink: ``async with Mesh(...) as mesh: await Sink(cfg, mesh, clock).run()``."""

    def __init__(self, config: SinkConfig, mesh: Mesh, clock: Clock) -> None:
        self.config = config
        self.mesh = mesh
        self.clock = clock
        self.keys = Keys(config.team)
        self.merged = MergedGrid(GridConfig(resolution_m=config.grid_resolution_m))
        self.robots: dict[int, RobotView] = {}
        self.drops = DropCounter()
        self.store = TileStore(config.state_dir) if config.state_dir else None
        self._rx_poses = 0
        self._rx_tiles = 0
        self._rates: dict[str, float] = {"poses_per_s": 0.0, "tiles_per_s": 0.0}
        self._queries: set[asyncio.Task[int]] = set()
        self.tiles_applied = 0
        self.tiles_duplicate = 0
        if self.store is not None:
            for robot, tkey, version, data in self.store.load():
                self.merged.apply(str(robot), tkey, version, data)
                self._view(robot)
            log.info("sink: resumed %d tiles from %s", len(self.store.load()), config.state_dir)

    def _view(self, robot: int) -> RobotView:
        v = self.robots.get(robot)
        if v is None:
            v = self.robots[robot] = RobotView(robot)
        return v

    # -- handling (pure of I/O apart from the store; tests call these directly too) ----------
    def handle(self, key: str, payload: bytes) -> None:
        try:
            msg = decode(key, payload, self.keys)
        except WireError as exc:
            self.drops.count(exc)
            return
        if isinstance(msg, PoseMsg):
            self._on_pose(msg)
        elif isinstance(msg, TileMsg):
            self._on_tile(msg)

    def _on_pose(self, msg: PoseMsg) -> None:
        self._rx_poses += 1
        v = self._view(msg.robot)
        v.poses += 1
        if v.last_pose is None or msg.t >= v.last_pose.t:
            v.last_pose = msg
            v.trajectory.append((msg.t, msg.x, msg.y))

    def _on_tile(self, msg: TileMsg) -> None:
        self._rx_tiles += 1
        if msg.tile_cells != self.merged.config.tile_cells:
            self.drops.count(WireError(f"tile_cells {msg.tile_cells} differs from the sink's"))
            return
        try:
            changed = self.merged.apply(str(msg.robot), (msg.tx, msg.ty), msg.version, msg.data)
        except (ValueError, WireError) as exc:
            self.drops.count(WireError(f"undecodable tile: {exc}"), DropReason.TILE_DATA)
            return
        v = self._view(msg.robot)
        if changed:
            v.tiles += 1
            self.tiles_applied += 1
            if self.store is not None:
                self.store.save(msg.robot, (msg.tx, msg.ty), msg.version, msg.data)
        else:
            self.tiles_duplicate += 1

    def merged_grid(self) -> OccupancyGrid:
        return self.merged.merged()

    def status(self) -> dict[str, object]:
        grid = self.merged_grid()
        robots = {}
        for rid, v in sorted(self.robots.items()):
            p = v.last_pose
            robots[str(rid)] = {
                "alive": v.alive,
                "pose": None if p is None else [p.x, p.y, p.theta],
                "source": None if p is None else p.source,
                "t": None if p is None else p.t,
                "poses": v.poses,
                "tiles": v.tiles,
            }
        return {
            "t": self.clock.now(),
            "robots": robots,
            "alive": sorted(r for r, v in self.robots.items() if v.alive),
            "map_area_m2": grid.explored_area_m2(),
            "tiles_applied": self.tiles_applied,
            "tiles_duplicate": self.tiles_duplicate,
            "rates": dict(self._rates),
            "drops": self.drops.as_dict(),
        }

    def write_outputs(self, out_dir: Path | None = None) -> None:
        out = out_dir or self.config.out_dir
        out.mkdir(parents=True, exist_ok=True)
        grid = self.merged_grid()
        if not grid.tiles:
            return
        grid.save_map_server(out / "merged.yaml")
        trajs = {
            f"robot {rid}": np.array([(x, y) for _, x, y in v.trajectory], dtype=np.float64)
            for rid, v in sorted(self.robots.items())
            if v.trajectory
        }
        grid.render_png(out / "merged.png", trajectories=trajs)

    # -- the daemon ---------------------------------------------------------------------------
    async def run(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._receive(self.keys.all_poses(), 4096), name="sink-poses")
            tg.create_task(self._receive(self.keys.all_tiles(), 65536), name="sink-tiles")
            tg.create_task(self._membership(), name="sink-membership")
            tg.create_task(self._writer(), name="sink-writer")
            tg.create_task(self._status(), name="sink-status")

    async def _receive(self, key_expr: str, maxsize: int) -> None:
        # Poses coalesce to the newest per robot; tiles coalesce to the newest per tile key,
        # which is exactly what the version-idempotent merge wants.
        sub = self.mesh.subscribe(key_expr, maxsize=maxsize, overflow=Overflow.LATEST_PER_KEY)
        async with sub:
            async for sample in sub:
                self.handle(sample.key, sample.payload)

    async def _membership(self) -> None:
        async for key, alive in self.mesh.watch_liveliness(self.keys.all_alive()):
            try:
                rid = self.keys.robot_of(key)
            except WireError as exc:
                self.drops.count(exc)
                continue
            v = self._view(rid)
            was = v.alive
            v.alive = alive
            if alive and not was:
                task = asyncio.create_task(self.fetch_missing(rid), name=f"sink-fetch-{rid}")
                self._queries.add(task)
                task.add_done_callback(self._queries.discard)

    async def fetch_missing(self, robot: int) -> int:
        """Ask ``robot`` for every tile newer than the sink holds; returns tiles applied."""
        have = {
            f"{k[0]}_{k[1]}": ver for k, ver in self.merged.holdings().get(str(robot), {}).items()
        }
        req = TileRequest(robot=robot, have=have)
        before = self.tiles_applied
        replies = await self.mesh.get(
            self.keys.map_query(robot), payload=encode(req), timeout_s=10.0
        )
        for rep in replies:
            if rep.ok:
                self.handle(rep.key, rep.payload)
        got = self.tiles_applied - before
        log.info("sink: fetched %d tiles from robot %d", got, robot)
        return got

    async def _writer(self) -> None:
        while True:
            await self.clock.sleep(self.config.write_period_s)
            await asyncio.to_thread(self.write_outputs)

    async def _status(self) -> None:
        last = time.monotonic()
        p0, t0 = self._rx_poses, self._rx_tiles
        while True:
            await self.clock.sleep(self.config.status_period_s)
            now = time.monotonic()
            dt = max(now - last, 1e-9) * self.clock.speedup
            self._rates = {
                "poses_per_s": (self._rx_poses - p0) / dt,
                "tiles_per_s": (self._rx_tiles - t0) / dt,
            }
            last, p0, t0 = now, self._rx_poses, self._rx_tiles
            self.mesh.put(self.keys.sink_status(), json.dumps(self.status()).encode())
