"""The data sink daemon: subscribes to every robot's poses and tiles, validates, merges, persists.

- Every message is decoded by :mod:`teamd.wire` and dropped (counted by reason) when invalid:
  malformed msgpack, another schema version, NaN or inf, an oversized tile, a robot id or tile
  index that disagrees with the key, a tile of another grid (cells or resolution), tile bytes
  that do not inflate. Nothing a peer sends can raise out of :meth:`Sink.handle`.
- Tiles go into a :class:`teamd.grid.MergedGrid`: per (robot, tile) the highest version wins,
  so the map is the same whatever the order of arrival and however many duplicates (the mesh
  delivers at least once).
- The fused map is kept incrementally: only tiles whose fused value changed are re-fused,
  clamped and counted, so the status (explored area) costs nothing per tick and the outputs
  are built from the fused tiles without re-fusing the map. Outputs are rendered in a worker
  thread from a snapshot taken on the loop.
- Received tiles are persisted in batches by :class:`TileStore` (see there for the format);
  a restart resumes from ``state_dir``. On start, and whenever a robot (re)appears, the sink
  queries that robot's map queryable for the tiles newer than it holds.

Durability, precisely: a tile the sink applied is on disk (fsynced) at most
``persist_period_s`` (real time) later, and at once on a clean exit. A crash can lose the
tiles of that last interval *from disk*; they are not lost to the map, because on restart the
liveliness watch reports every robot present and the sink asks each for every tile newer
than the versions it reloaded, and a robot that is away is asked again when it reappears. A
tile is lost only if the sink crashes and the robot that made it never comes back.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from teamd import png
from teamd.config import SinkConfig
from teamd.errors import MeshError, WireError
from teamd.grid import GridConfig, MergedGrid, OccupancyGrid, TileKey
from teamd.mesh import Mesh, Overflow
from teamd.tdma_clock import Clock
from teamd.tilestore import TileRecord, TileStore, atomic_write
from teamd.wire import (
    MAX_HAVE_ENTRIES,
    DropCounter,
    DropReason,
    InvalidMessage,
    Keys,
    PoseMsg,
    TileMsg,
    TileRequest,
    decode,
    encode,
    tile_id,
)

log = logging.getLogger(__name__)

__all__ = ["RobotView", "Sink", "SinkCounters", "TileRecord", "TileStore"]

# A standing robot publishes the same pose at 10 Hz; the trajectory keeps a point when the
# robot moved this far or this long passed, so a 25-minute mission stays a few thousand points.
_TRAJ_STEP_M: Final = 0.02
_TRAJ_STEP_S: Final = 5.0
_FETCH_TIMEOUT_S: Final = 10.0


@dataclass
class RobotView:
    """What the sink knows of one robot."""

    robot_id: int
    alive: bool = False
    last_pose: PoseMsg | None = None
    poses: int = 0
    tiles: int = 0
    pose_bytes: int = 0
    tile_bytes: int = 0
    appearances: int = 0
    tile_keys: set[TileKey] = field(default_factory=set)  # the tiles held of this robot
    trajectory: deque[tuple[float, float, float]] = field(
        default_factory=lambda: deque(maxlen=20000)
    )  # (t_s, x_m, y_m), thinned to _TRAJ_STEP_M / _TRAJ_STEP_S


@dataclass
class SinkCounters:
    poses: int = 0
    tiles: int = 0
    tiles_applied: int = 0
    tiles_duplicate: int = 0
    fetches: int = 0
    fetch_failures: int = 0
    tiles_fetched: int = 0
    persist_batches: int = 0
    tiles_persisted: int = 0
    persist_errors: int = 0
    writes: int = 0
    write_errors: int = 0


@dataclass(frozen=True)
class _Snapshot:
    """What the output writer needs, taken on the loop so the worker thread shares nothing."""

    tiles: dict[TileKey, npt.NDArray[np.float32]]
    trajectories: dict[str, npt.NDArray[np.float64]]


class Sink:
    """The data sink: ``async with Mesh(cfg.mesh) as mesh: await Sink(cfg, mesh, clock).run()``.

    ``persist_period_s`` (real seconds) bounds how long an applied tile waits for the disk.
    Map outputs are written every ``config.write_period_s`` real seconds when anything changed
    (a human watches them; at a simulation speed-up they would otherwise be rewritten many
    times a second); the status is published every ``config.status_period_s`` of team time.
    """

    def __init__(
        self,
        config: SinkConfig,
        mesh: Mesh,
        clock: Clock,
        *,
        persist_period_s: float = 2.0,
    ) -> None:
        if not (math.isfinite(persist_period_s) and persist_period_s > 0):
            raise ValueError(f"persist_period_s must be > 0, got {persist_period_s}")
        self.config = config
        self.mesh = mesh
        self.clock = clock
        self.persist_period_s = persist_period_s
        self.keys = Keys(config.team)
        self.merged = MergedGrid(GridConfig(resolution_m=config.grid_resolution_m))
        self.robots: dict[int, RobotView] = {}
        self.drops = DropCounter()
        self.counters = SinkCounters()
        self.store = TileStore(config.state_dir) if config.state_dir else None
        # Fused tiles with any evidence and their count of non-zero cells, kept up to date
        # from the merge's dirty set (explored area without re-fusing the map).
        self._fused: dict[TileKey, npt.NDArray[np.float32]] = {}
        self._fused_cells: dict[TileKey, int] = {}
        self._explored_cells = 0
        self._unsaved: dict[tuple[int, TileKey], tuple[int, bytes]] = {}
        self._generation = 0  # bumps on anything the outputs show
        self._written_generation = -1
        self._fetching: set[int] = set()
        self._refetch: set[int] = set()
        self._rates: dict[str, float] = {"poses_per_s": 0.0, "tiles_per_s": 0.0}
        if self.store is not None:
            records = self.store.load()
            for robot, tkey, version, data in records:
                try:
                    self.merged.apply(str(robot), tkey, version, data)
                except WireError as exc:
                    self.drops.count(exc, DropReason.TILE_DATA)
                    continue
                self._view(robot).tile_keys.add(tkey)
            self._refresh()
            log.info("sink: resumed %d tiles from %s", len(records), config.state_dir)

    @property
    def tiles_applied(self) -> int:
        return self.counters.tiles_applied

    @property
    def tiles_duplicate(self) -> int:
        return self.counters.tiles_duplicate

    def _view(self, robot: int) -> RobotView:
        v = self.robots.get(robot)
        if v is None:
            v = self.robots[robot] = RobotView(robot)
        return v

    # -- handling (pure of I/O; tests call it directly) -----------------------------------------
    def handle(self, key: str, payload: bytes) -> None:
        """Take one message from the mesh: apply it, or drop and count it. Never raises."""
        try:
            msg = decode(key, payload, self.keys)
        except WireError as exc:
            self.drops.count(exc)
            return
        if isinstance(msg, PoseMsg):
            self._on_pose(msg, len(payload))
        elif isinstance(msg, TileMsg):
            self._on_tile(key, msg, len(payload))
        else:
            self.drops.count(
                InvalidMessage(DropReason.UNKNOWN_KEY, "the sink takes poses and tiles", key=key)
            )

    def _on_pose(self, msg: PoseMsg, size: int) -> None:
        self.counters.poses += 1
        v = self._view(msg.robot)
        v.poses += 1
        v.pose_bytes += size
        last = v.last_pose
        if last is not None and msg.t < last.t:
            return  # at-least-once delivery may reorder: keep the newest
        v.last_pose = msg
        traj = v.trajectory
        if traj:
            t0, x0, y0 = traj[-1]
            if math.hypot(msg.x - x0, msg.y - y0) < _TRAJ_STEP_M and msg.t - t0 < _TRAJ_STEP_S:
                return
        traj.append((msg.t, msg.x, msg.y))
        self._generation += 1

    def _on_tile(self, key: str, msg: TileMsg, size: int) -> None:
        self.counters.tiles += 1
        cfg = self.merged.config
        if msg.tile_cells != cfg.tile_cells or not math.isclose(
            msg.resolution_m, cfg.resolution_m, rel_tol=1e-9
        ):
            self.drops.count(
                InvalidMessage(
                    DropReason.SCHEMA,
                    f"tile of {msg.tile_cells} cells at {msg.resolution_m} m; the sink's grid is"
                    f" {cfg.tile_cells} cells at {cfg.resolution_m} m",
                    key=key,
                )
            )
            return
        tkey = (msg.tx, msg.ty)
        try:
            changed = self.merged.apply(str(msg.robot), tkey, msg.version, msg.data)
        except ValueError as exc:  # WireError, or GeometryError from the grid
            self.drops.count(
                InvalidMessage(DropReason.TILE_DATA, f"undecodable tile: {exc}", key=key)
            )
            return
        v = self._view(msg.robot)
        v.tile_bytes += size
        if not changed:
            self.counters.tiles_duplicate += 1
            return
        v.tiles += 1
        v.tile_keys.add(tkey)
        self.counters.tiles_applied += 1
        self._generation += 1
        if self.store is not None:
            self._unsaved[(msg.robot, tkey)] = (msg.version, msg.data)

    # -- the fused map, incrementally --------------------------------------------------------------
    def _refresh(self) -> None:
        for tkey in self.merged.pop_dirty():
            tile = self.merged.fused_tile(tkey)
            n = int(np.count_nonzero(tile))
            self._explored_cells += n - self._fused_cells.get(tkey, 0)
            if n:
                self._fused[tkey] = tile  # a new array each time: snapshots stay valid
                self._fused_cells[tkey] = n
            else:
                self._fused.pop(tkey, None)
                self._fused_cells.pop(tkey, None)

    def explored_area_m2(self) -> float:
        """Area of merged cells with any net evidence (as OccupancyGrid.explored_area_m2)."""
        self._refresh()
        return self._explored_cells * self.merged.config.resolution_m**2

    def merged_grid(self) -> OccupancyGrid:
        """The fused map as a new OccupancyGrid (the same cells as ``MergedGrid.merged()``)."""
        self._refresh()
        return self._grid_of(dict(self._fused))

    def _grid_of(self, tiles: dict[TileKey, npt.NDArray[np.float32]]) -> OccupancyGrid:
        grid = OccupancyGrid(self.merged.config)
        for tkey in sorted(tiles):
            grid.set_tile(tkey, tiles[tkey])
        return grid

    # -- status -----------------------------------------------------------------------------------
    def status(self) -> dict[str, object]:
        """Robots (alive, last pose and source), map area, rates, drops, counters: JSON-able."""
        robots = {}
        for rid, v in sorted(self.robots.items()):
            p = v.last_pose
            robots[str(rid)] = {
                "alive": v.alive,
                "pose": None if p is None else [p.x, p.y, p.theta],
                "source": None if p is None else p.source,
                "t": None if p is None else p.t,
                "moving": None if p is None else p.moving,
                "poses": v.poses,
                "tiles": v.tiles,
                "tiles_held": len(v.tile_keys),
                "pose_bytes": v.pose_bytes,
                "tile_bytes": v.tile_bytes,
            }
        return {
            "t": self.clock.now(),
            "robots": robots,
            "alive": sorted(r for r, v in self.robots.items() if v.alive),
            "map_area_m2": self.explored_area_m2(),
            "map_tiles": len(self._fused),
            "tiles_applied": self.counters.tiles_applied,
            "tiles_duplicate": self.counters.tiles_duplicate,
            "unsaved_tiles": len(self._unsaved),
            "rates": dict(self._rates),
            "drops": self.drops.as_dict(),
            "counters": asdict(self.counters),
        }

    # -- outputs ----------------------------------------------------------------------------------
    def _snapshot(self) -> _Snapshot:
        self._refresh()
        trajectories = {
            f"robot {rid}": np.array([(x, y) for _, x, y in v.trajectory], dtype=np.float64)
            for rid, v in sorted(self.robots.items())
            if v.trajectory
        }
        return _Snapshot(dict(self._fused), trajectories)

    def _write_snapshot(self, snap: _Snapshot, out: Path) -> bool:
        """Worker-thread side: ``merged.yaml`` + ``merged.pgm`` and ``merged.png``."""
        if not snap.tiles:
            return False
        out.mkdir(parents=True, exist_ok=True)
        grid = self._grid_of(snap.tiles)
        grid.save_map_server(out / "merged.yaml")
        image = grid.render(trajectories=snap.trajectories)
        atomic_write(out / "merged.png", png.encode_png(image), durable=False)
        return True

    def write_outputs(self, out_dir: Path | None = None) -> None:
        """Write the merged map now (blocking); empty until a tile arrived."""
        generation = self._generation
        if self._write_snapshot(self._snapshot(), out_dir or self.config.out_dir):
            self.counters.writes += 1
            self._written_generation = generation

    # -- persistence ------------------------------------------------------------------------------
    def _take_unsaved(self) -> list[TileRecord]:
        batch, self._unsaved = self._unsaved, {}
        return [(r, k, v, d) for (r, k), (v, d) in batch.items()]

    def _restore_unsaved(self, batch: list[TileRecord]) -> None:
        # put back what failed unless a newer version arrived meanwhile
        for robot, tkey, version, data in batch:
            held = self._unsaved.get((robot, tkey))
            if held is None or held[0] < version:
                self._unsaved[(robot, tkey)] = (version, data)

    def flush(self) -> int:
        """Persist every unsaved tile now (blocking); returns how many were written."""
        if self.store is None:
            return 0
        batch = self._take_unsaved()
        try:
            self.store.append(batch)
        except OSError as exc:
            self._restore_unsaved(batch)
            self.counters.persist_errors += 1
            log.warning("sink: cannot persist %d tiles: %s", len(batch), exc)
            return 0
        if batch:
            self.counters.persist_batches += 1
            self.counters.tiles_persisted += len(batch)
        return len(batch)

    async def _persister(self) -> None:
        store = self.store
        assert store is not None
        while True:
            await asyncio.sleep(self.persist_period_s)
            batch = self._take_unsaved()
            if not batch:
                continue
            try:
                await asyncio.to_thread(store.append, batch)
            except OSError as exc:
                self._restore_unsaved(batch)
                self.counters.persist_errors += 1
                log.warning("sink: cannot persist %d tiles (will retry): %s", len(batch), exc)
                continue
            self.counters.persist_batches += 1
            self.counters.tiles_persisted += len(batch)

    # -- the daemon -------------------------------------------------------------------------------
    async def run(self) -> None:
        """Run until cancelled; on the way out, persist what is unsaved."""
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._receive(self.keys.all_poses(), 4096), name="sink-poses")
                tg.create_task(self._receive(self.keys.all_tiles(), 65536), name="sink-tiles")
                tg.create_task(self._membership(tg), name="sink-membership")
                tg.create_task(self._writer(), name="sink-writer")
                tg.create_task(self._status(), name="sink-status")
                if self.store is not None:
                    tg.create_task(self._persister(), name="sink-persister")
        finally:
            self.flush()

    async def _receive(self, key_expr: str, maxsize: int) -> None:
        # Poses coalesce to the newest per robot; tiles to the newest per tile key, which is
        # exactly what the version-idempotent merge wants.
        sub = self.mesh.subscribe(key_expr, maxsize=maxsize, overflow=Overflow.LATEST_PER_KEY)
        async with sub:
            async for sample in sub:
                self.handle(sample.key, sample.payload)

    async def _membership(self, tg: asyncio.TaskGroup) -> None:
        async with self.mesh.watch_liveliness(self.keys.all_alive()) as watch:
            async for key, alive in watch:
                try:
                    rid = self.keys.robot_of(key)
                except WireError as exc:
                    self.drops.count(exc)
                    continue
                v = self._view(rid)
                was, v.alive = v.alive, alive
                if alive and not was:
                    v.appearances += 1
                    if rid in self._fetching:
                        self._refetch.add(rid)  # reappeared mid-query: ask again after it
                    else:
                        self._fetching.add(rid)
                        tg.create_task(self._fetch_loop(rid), name=f"sink-fetch-{rid}")

    async def _fetch_loop(self, robot: int) -> None:
        try:
            while True:
                self._refetch.discard(robot)
                try:
                    await self.fetch_missing(robot)
                except (MeshError, TimeoutError) as exc:
                    self.counters.fetch_failures += 1
                    log.warning("sink: map query to robot %d failed: %s", robot, exc)
                if robot not in self._refetch:
                    return
        finally:
            self._fetching.discard(robot)

    async def fetch_missing(self, robot: int) -> int:
        """Ask ``robot`` for every tile newer than the sink holds; returns the tiles applied."""
        held = self.merged.holdings().get(str(robot), {})
        have = {tile_id(*k): ver for k, ver in held.items()}
        if len(have) > MAX_HAVE_ENTRIES:
            # Leaving some out only makes the robot resend tiles we hold: duplicates, harmless.
            have = dict(sorted(have.items(), key=lambda kv: -kv[1])[:MAX_HAVE_ENTRIES])
        try:
            payload = encode(TileRequest(robot=robot, have=have))
        except WireError:
            payload = encode(TileRequest(robot=robot))  # too big to ask selectively: ask all
        self.counters.fetches += 1
        before = self.counters.tiles_applied
        replies = await self.mesh.get(
            self.keys.map_query(robot), payload=payload, timeout_s=_FETCH_TIMEOUT_S
        )
        errors = 0
        for rep in replies:
            if rep.ok:
                self.handle(rep.key, rep.payload)
            else:
                errors += 1
                log.debug("sink: robot %d map query: %r", robot, rep.payload[:200])
        got = self.counters.tiles_applied - before
        self.counters.tiles_fetched += got
        log.info(
            "sink: robot %d sent %d tiles, %d newer than held (%d errors)",
            robot,
            len(replies) - errors,
            got,
            errors,
        )
        return got

    async def _writer(self) -> None:
        out = self.config.out_dir
        while True:
            await asyncio.sleep(self.config.write_period_s)
            generation = self._generation
            if generation == self._written_generation:
                continue
            snap = self._snapshot()
            try:
                wrote = await asyncio.to_thread(self._write_snapshot, snap, out)
            except (OSError, ValueError) as exc:  # disk full, read-only, a degenerate map
                self.counters.write_errors += 1
                log.warning("sink: cannot write the merged map to %s: %s", out, exc)
                continue
            if wrote:
                self.counters.writes += 1
                self._written_generation = generation

    async def _status(self) -> None:
        t_last = self.clock.now()
        p0, n0 = self.counters.poses, self.counters.tiles
        pub = self.mesh.publisher(self.keys.sink_status())
        try:
            while True:
                await self.clock.sleep(self.config.status_period_s)
                now = self.clock.now()
                dt = max(now - t_last, 1e-9)
                c = self.counters
                self._rates = {
                    "poses_per_s": (c.poses - p0) / dt,
                    "tiles_per_s": (c.tiles - n0) / dt,
                }
                t_last, p0, n0 = now, c.poses, c.tiles
                with contextlib.suppress(MeshError):
                    pub.put(json.dumps(self.status()).encode())
        finally:
            pub.close()
