"""The sink: validation and drop counting, deterministic merge, persistence, re-query, outputs.

Unit tests call :meth:`Sink.handle` directly (the mesh is never entered there); the restart and
re-query tests run a sink and a fake robot over real Zenoh routers on 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teamd.config import SinkConfig
from teamd.grid import GridConfig, MergedGrid, OccupancyGrid, encode_tile
from teamd.mapio import read_map_server
from teamd.mesh import Mesh, Overflow, Query, free_tcp_port, loopback_settings
from teamd.png import read_png
from teamd.sink import Sink, TileStore
from teamd.tdma_clock import RealClock
from teamd.wire import (
    MAX_PAYLOAD,
    MAX_TILE_BYTES,
    DropReason,
    Keys,
    PoseMsg,
    RangeObs,
    RangesMsg,
    TileMsg,
    TileRequest,
    decode,
    encode,
)

TEAM = "sinkt"
KEYS = Keys(TEAM)
COV = (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-3)
CFG = GridConfig()
T = CFG.tile_cells
WAIT_S = 15.0  # generous for a loaded CI machine; a passing wait returns long before


def make_sink(tmp: Path | None = None, **kw: float) -> Sink:
    cfg = SinkConfig(
        team=TEAM,
        out_dir=(tmp or Path("/nonexistent")) / "out",
        state_dir=None if tmp is None else tmp / "state",
        mesh=loopback_settings(None),
    )
    return Sink(cfg, Mesh(cfg.mesh), RealClock(), **kw)


def tile_units(robot: int, key: tuple[int, int], version: int) -> np.ndarray:
    """A deterministic tile per (robot, key, version): one content per triple, as robots send."""
    rng = np.random.default_rng([robot, key[0] + 1000, key[1] + 1000, version])
    units = rng.integers(-64, 65, size=(T, T)).astype(np.float32)
    units[rng.random((T, T)) < 0.6] = 0.0
    return units * np.float32(CFG.log_odds_step)


def tile_payload(robot: int, key: tuple[int, int], version: int, **over: object) -> bytes:
    fields: dict[str, object] = {
        "robot": robot, "t": 1.0, "tx": key[0], "ty": key[1], "version": version,
        "resolution_m": CFG.resolution_m, "tile_cells": T,
        "data": encode_tile(tile_units(robot, key, version), CFG.step_exponent),
    }  # fmt: skip
    fields.update(over)
    return encode(TileMsg.model_validate(fields))


def pose_fields(robot: int, seq: int = 1, **over: object) -> dict[str, object]:
    d: dict[str, object] = {
        "v": 1, "robot": robot, "t": float(seq), "seq": seq, "x": 0.5 * seq, "y": 1.0,
        "theta": 0.1, "cov": list(COV), "source": "fix", "n_anchors": 3, "moving": False,
    }  # fmt: skip
    d.update(over)
    return d


def raw(d: dict[str, object]) -> bytes:
    out: bytes = msgpack.packb(d, use_bin_type=True)
    return out


def tile_fields(robot: int, key: tuple[int, int], version: int) -> dict[str, object]:
    return msgpack.unpackb(tile_payload(robot, key, version), raw=False)  # type: ignore[no-any-return]


def reference_map(tiles: list[tuple[int, tuple[int, int], int]]) -> OccupancyGrid:
    """The map from only the newest version of each (robot, tile), fused by MergedGrid."""
    newest: dict[tuple[int, tuple[int, int]], int] = {}
    for r, k, v in tiles:
        newest[(r, k)] = max(v, newest.get((r, k), 0))
    ref = MergedGrid(CFG)
    for (r, k), v in sorted(newest.items()):
        ref.apply(str(r), k, v, tile_units(r, k, v))
    return ref.merged()


# ------------------------------------------------------------------------------ validation

BAD_MESSAGES: list[tuple[str, str, bytes, DropReason]] = [
    ("malformed msgpack", KEYS.pose(1), b"\xc1\xff\x00", DropReason.MSGPACK),
    ("truncated msgpack", KEYS.pose(1), raw(pose_fields(1))[:-3], DropReason.MSGPACK),
    ("not a map", KEYS.pose(1), raw([1, 2, 3]), DropReason.SCHEMA),  # type: ignore[arg-type]
    ("schema version 2", KEYS.pose(1), raw(pose_fields(1, v=2)), DropReason.VERSION),
    ("no schema version", KEYS.pose(1), raw({**pose_fields(1), "v": None}), DropReason.VERSION),
    ("NaN x", KEYS.pose(1), raw(pose_fields(1, x=math.nan)), DropReason.NAN),
    ("inf in cov", KEYS.pose(1), raw(pose_fields(1, cov=[math.inf, *COV[1:]])), DropReason.NAN),
    ("robot 2 on robot 1's key", KEYS.pose(1), raw(pose_fields(2)), DropReason.KEY_MISMATCH),
    ("extra field", KEYS.pose(1), raw(pose_fields(1, evil=1)), DropReason.SCHEMA),
    ("payload too big", KEYS.pose(1), b"\x00" * (MAX_PAYLOAD + 1), DropReason.OVERSIZE),
    (
        "oversized tile",
        KEYS.tile(1, 0, 0),
        raw({**tile_fields(1, (0, 0), 1), "data": b"\x00" * (MAX_TILE_BYTES + 1)}),
        DropReason.OVERSIZE,
    ),
    (
        "tile of robot 3 on robot 1's key",
        KEYS.tile(1, 0, 0),
        tile_payload(3, (0, 0), 1),
        DropReason.KEY_MISMATCH,
    ),
    (
        "tile index off its key",
        KEYS.tile(1, 5, 0),
        tile_payload(1, (0, 0), 1),
        DropReason.KEY_MISMATCH,
    ),
    (
        "tile of another size",
        KEYS.tile(1, 0, 0),
        raw({**tile_fields(1, (0, 0), 1), "tile_cells": 32}),
        DropReason.SCHEMA,
    ),
    (
        "tile of another resolution",
        KEYS.tile(1, 0, 0),
        raw({**tile_fields(1, (0, 0), 1), "resolution_m": 0.1}),
        DropReason.SCHEMA,
    ),
    (
        "tile bytes that do not inflate",
        KEYS.tile(1, 0, 0),
        raw({**tile_fields(1, (0, 0), 1), "data": b"TG\x01\x04\x00\x40" + b"junk" * 10}),
        DropReason.TILE_DATA,
    ),
    ("not one of our keys", "team/other/robot/1/pose", raw(pose_fields(1)), DropReason.UNKNOWN_KEY),
    (
        "ranges (not for the sink)",
        KEYS.ranges(1),
        encode(
            RangesMsg(
                robot=1,
                t=1.0,
                window=1,
                anchors=(RangeObs(peer=2, mean_m=1.0, spread_m=0.0, n=1),),
                x=0.0,
                y=0.0,
                theta=0.0,
            )
        ),
        DropReason.UNKNOWN_KEY,
    ),
]


@pytest.mark.parametrize(
    ("key", "payload", "reason"),
    [pytest.param(k, p, r, id=name) for name, k, p, r in BAD_MESSAGES],
)
def test_a_bad_message_is_dropped_and_counted_by_reason(
    key: str, payload: bytes, reason: DropReason
) -> None:
    sink = make_sink()
    sink.handle(key, payload)
    assert sink.drops.as_dict() == {reason.value: 1}
    assert sink.counters.tiles_applied == 0
    assert all(v.last_pose is None for v in sink.robots.values())
    assert sink.explored_area_m2() == 0.0
    # and a good message after it is taken as usual
    sink.handle(KEYS.pose(1), encode(PoseMsg.model_validate(pose_fields(1))))
    assert sink.robots[1].last_pose is not None


@settings(max_examples=300)
@given(
    payloads=st.lists(
        st.one_of(
            st.binary(max_size=300),
            st.sampled_from([p for _, _, p, _ in BAD_MESSAGES]).map(
                lambda p: p[: len(p) // 2] + b"\x00" + p[len(p) // 2 + 1 :]
            ),
        ),
        min_size=1,
        max_size=8,
    ),
    tile=st.booleans(),
)
def test_garbage_never_raises_and_every_message_is_accounted(
    payloads: list[bytes], tile: bool
) -> None:
    sink = make_sink()
    key = KEYS.tile(1, 0, 0) if tile else KEYS.pose(1)
    for p in payloads:
        sink.handle(key, p)
    c = sink.counters
    # each message either decoded (and was then applied, a duplicate, or dropped) or dropped
    assert sink.drops.total + c.poses + c.tiles >= len(payloads)
    assert sink.drops.total + c.poses + c.tiles_applied + c.tiles_duplicate == len(payloads)


def test_stale_pose_does_not_replace_newer_and_trajectory_is_thinned() -> None:
    sink = make_sink()
    for seq in (1, 2, 3):
        sink.handle(KEYS.pose(4), encode(PoseMsg.model_validate(pose_fields(4, seq))))
    sink.handle(KEYS.pose(4), encode(PoseMsg.model_validate(pose_fields(4, 2))))  # reordered
    v = sink.robots[4]
    assert v.poses == 4
    assert v.last_pose is not None
    assert v.last_pose.seq == 3
    # a standing robot at 10 Hz adds a point every 5 s, not 10 a second
    for k in range(100):
        msg = pose_fields(4, 10 + k, t=10.0 + 0.1 * k, x=5.0, y=5.0)
        sink.handle(KEYS.pose(4), encode(PoseMsg.model_validate(msg)))
    standing = [p for p in v.trajectory if p[1] == 5.0]
    assert len(standing) == 2  # t = 10.0 and t = 15.0


# ---------------------------------------------------------------------------- determinism

TILE_TRIPLES = st.tuples(
    st.integers(0, 2),
    st.tuples(st.integers(-1, 1), st.integers(-1, 0)),
    st.integers(1, 4),
)


@settings(max_examples=60)
@given(tiles=st.lists(TILE_TRIPLES, min_size=1, max_size=14), data=st.data())
def test_same_tiles_in_any_order_with_duplicates_give_the_identical_map(
    tiles: list[tuple[int, tuple[int, int], int]], data: st.DataObject
) -> None:
    replayed = data.draw(st.permutations(tiles + data.draw(st.lists(st.sampled_from(tiles)))))
    a, b = make_sink(), make_sink()
    for r, k, v in sorted(tiles):
        a.handle(KEYS.tile(r, *k), tile_payload(r, k, v))
    for i, (r, k, v) in enumerate(replayed):
        b.handle(KEYS.tile(r, *k), tile_payload(r, k, v))
        if i % 3 == 0:  # interleave reads: the incremental state must not depend on them
            b.status()
    ref = reference_map(tiles)
    ga, gb = a.merged_grid(), b.merged_grid()
    assert ga.same_cells(gb)
    assert gb.same_cells(ref)
    assert a.merged.holdings() == b.merged.holdings()
    assert a.explored_area_m2() == b.explored_area_m2() == pytest.approx(ref.explored_area_m2())
    assert a.status()["map_tiles"] == b.status()["map_tiles"]
    oa, ob = ga.occupancy_dense(crop=True), gb.occupancy_dense(crop=True)
    assert np.array_equal(oa[0], ob[0])
    assert oa[1] == ob[1]


@settings(max_examples=40)
@given(tiles=st.lists(TILE_TRIPLES, min_size=1, max_size=20))
def test_incremental_explored_area_equals_a_full_refuse_after_every_tile(
    tiles: list[tuple[int, tuple[int, int], int]],
) -> None:
    sink = make_sink()
    for r, k, v in tiles:
        sink.handle(KEYS.tile(r, *k), tile_payload(r, k, v))
        full = sink.merged.merged().explored_area_m2()
        assert sink.explored_area_m2() == pytest.approx(full, abs=1e-9)


def test_a_tile_that_cancels_out_leaves_the_map() -> None:
    """Robot 1's evidence exactly opposite robot 0's: the fused tile is empty and not counted."""
    sink = make_sink()
    units = tile_units(0, (0, 0), 1)
    for robot, tile in ((0, units), (1, -units)):
        msg = TileMsg(
            robot=robot, t=1.0, tx=0, ty=0, version=1, resolution_m=CFG.resolution_m,
            tile_cells=T, data=encode_tile(tile, CFG.step_exponent),
        )  # fmt: skip
        sink.handle(KEYS.tile(robot, 0, 0), encode(msg))
    assert sink.counters.tiles_applied == 2
    assert sink.explored_area_m2() == 0.0
    assert sink.status()["map_tiles"] == 0
    assert not sink.merged_grid().tiles


# ---------------------------------------------------------------------------- persistence


def test_store_keeps_the_newest_version_across_batches_and_compaction(tmp_path: Path) -> None:
    store = TileStore(tmp_path)
    store.append([(1, (0, 0), 1, b"a1"), (1, (0, 1), 1, b"b1")])
    store.append([(1, (0, 0), 3, b"a3"), (2, (0, 0), 1, b"c1")])
    store.append([(1, (0, 0), 2, b"a2")])  # older than held: ignored on load
    expect = [(1, (0, 0), 3, b"a3"), (1, (0, 1), 1, b"b1"), (2, (0, 0), 1, b"c1")]
    assert store.load() == expect
    assert store.segment_count == 3
    assert store.compact() == 3
    assert store.segment_count == 0
    assert TileStore(tmp_path).load() == expect
    # numbering continues after a reopen, so a new batch never overwrites an old one
    again = TileStore(tmp_path)
    seg = again.append([(3, (9, 9), 1, b"d1")])
    assert seg is not None
    assert seg.name == "seg-000000000004.tiles"
    assert again.load() == [*expect, (3, (9, 9), 1, b"d1")]


def test_torn_and_corrupt_state_files_are_skipped(tmp_path: Path) -> None:
    store = TileStore(tmp_path)
    store.append([(1, (0, 0), 1, b"ok")])
    (tmp_path / ".seg-000000000002.tiles.999.tmp").write_bytes(b"half a fi")  # crash mid-write
    (tmp_path / "seg-000000000003.tiles").write_bytes(b"\x93\x01")  # corrupt
    bad = {"format": "teamd-sink-state", "v": 1, "tiles": [[1, 0, "x", 1, b"z"]]}
    (tmp_path / "seg-000000000004.tiles").write_bytes(msgpack.packb(bad))
    fresh = TileStore(tmp_path)
    assert fresh.load() == [(1, (0, 0), 1, b"ok")]
    assert fresh.unreadable == 2
    fresh.compact()
    assert not list(tmp_path.glob("*.tmp"))
    assert not list(tmp_path.glob(".*.tmp"))


def test_restart_resumes_from_the_state_dir_with_nothing_lost(tmp_path: Path) -> None:
    tiles = [
        (r, (tx, ty), v) for r in range(3) for tx in range(-1, 2) for ty in (0, 1) for v in (1, 2)
    ]
    first = make_sink(tmp_path)
    for i, (r, k, v) in enumerate(tiles):
        first.handle(KEYS.tile(r, *k), tile_payload(r, k, v))
        if i % 7 == 6:
            first.flush()  # several batches
    first.flush()
    assert first.counters.persist_batches >= 3
    assert first.store is not None
    first.store.compact()
    first.handle(KEYS.tile(0, 5, 5), tile_payload(0, (5, 5), 1))
    first.flush()  # a segment on top of the snapshot

    second = make_sink(tmp_path)
    assert second.merged.holdings() == first.merged.holdings()
    assert second.merged_grid().same_cells(first.merged_grid())
    assert second.explored_area_m2() == first.explored_area_m2() > 0
    assert sorted(second.robots) == [0, 1, 2]
    # what it resumed is not persisted again
    assert second.flush() == 0


def test_persistence_failure_keeps_the_tiles_for_the_next_batch(tmp_path: Path) -> None:
    sink = make_sink(tmp_path)
    sink.handle(KEYS.tile(1, 0, 0), tile_payload(1, (0, 0), 1))
    state = tmp_path / "state"
    state.rename(tmp_path / "away")
    state.write_bytes(b"")  # a file where the directory was: every write fails, even as root
    assert sink.flush() == 0
    assert sink.counters.persist_errors == 1
    assert sink.status()["unsaved_tiles"] == 1
    state.unlink()
    (tmp_path / "away").rename(state)
    assert sink.flush() == 1
    assert make_sink(tmp_path).merged.holdings() == {"1": {(0, 0): 1}}


# -------------------------------------------------------------------------------- outputs


def test_outputs_are_map_server_yaml_pgm_and_a_png_with_trajectories(tmp_path: Path) -> None:
    sink = make_sink(tmp_path)
    sink.write_outputs()
    assert not (tmp_path / "out" / "merged.yaml").exists()  # nothing to show yet
    for r, k in ((0, (0, 0)), (1, (1, 0)), (1, (0, 0))):
        sink.handle(KEYS.tile(r, *k), tile_payload(r, k, 1))
    for seq in range(1, 40):
        sink.handle(KEYS.pose(0), encode(PoseMsg.model_validate(pose_fields(0, seq, x=0.1 * seq))))
    sink.write_outputs()
    out = tmp_path / "out"
    image = read_map_server(out / "merged.yaml")
    occupancy, origin = sink.merged_grid().occupancy_dense(crop=True)
    assert np.array_equal(image.occupancy, occupancy)
    assert image.origin[:2] == pytest.approx(origin)
    assert image.resolution_m == CFG.resolution_m
    rgb = read_png(out / "merged.png")
    assert rgb.ndim == 3
    assert rgb.shape[2] == 3
    # robot 0's trajectory is drawn in the first palette colour
    assert np.any(np.all(rgb == (31, 119, 180), axis=2))
    assert sink.counters.writes == 1


def test_status_reports_robots_area_rates_and_drops() -> None:
    sink = make_sink()
    sink.handle(KEYS.pose(2), encode(PoseMsg.model_validate(pose_fields(2, 3, source="odometry"))))
    sink.handle(KEYS.tile(2, 0, 0), tile_payload(2, (0, 0), 1))
    sink.handle(KEYS.tile(2, 0, 0), tile_payload(2, (0, 0), 1))
    sink.handle(KEYS.pose(2), b"\xc1")
    st_ = json.loads(json.dumps(sink.status()))  # JSON-able as published
    r2 = st_["robots"]["2"]
    assert r2["pose"] == [1.5, 1.0, 0.1]
    assert r2["source"] == "odometry"
    assert r2["tiles"] == 1
    assert r2["pose_bytes"] > 0
    assert r2["tile_bytes"] > 0
    assert st_["alive"] == []  # poses alone do not make a robot alive: its token does
    assert st_["map_area_m2"] == pytest.approx(sink.merged.merged().explored_area_m2())
    assert st_["tiles_applied"] == 1
    assert st_["tiles_duplicate"] == 1
    assert st_["drops"] == {"msgpack": 1}
    assert set(st_["rates"]) == {"poses_per_s", "tiles_per_s"}


# ------------------------------------------------------------------- over Zenoh: re-query


class FakeRobot:
    """A robot's liveliness token and map queryable, serving its grid as the agent does."""

    def __init__(self, mesh: Mesh, robot: int) -> None:
        self.mesh, self.robot = mesh, robot
        self.grid = OccupancyGrid(CFG)
        self.requests: list[dict[str, int]] = []
        self.token = mesh.liveliness_token(KEYS.alive(robot))
        self.queryable = mesh.serve(KEYS.map_query(robot), self._serve)

    def paint(self, key: tuple[int, int], version: int) -> None:
        self.grid.set_tile(key, tile_units(self.robot, key, version))

    def tile_payload(self, key: tuple[int, int]) -> bytes:
        return encode(
            TileMsg(
                robot=self.robot,
                t=1.0,
                tx=key[0],
                ty=key[1],
                version=self.grid.version(key),
                resolution_m=CFG.resolution_m,
                tile_cells=T,
                data=self.grid.encode_tile(key),
            )
        )

    async def _serve(self, query: Query) -> list[tuple[str, bytes]]:
        req = decode(KEYS.map_query(self.robot), query.payload or b"", KEYS)
        assert isinstance(req, TileRequest)
        self.requests.append(dict(req.have))
        return [
            (KEYS.tile(self.robot, *k), self.tile_payload(k))
            for k in sorted(self.grid.tiles)
            if req.wants(k[0], k[1], self.grid.version(k))
        ]


async def eventually(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    """Wait for state that Zenoh threads change; fails with TimeoutError, never sleeps blind."""
    async with asyncio.timeout(timeout_s):
        while not predicate():  # noqa: ASYNC110 - set from Zenoh threads and the sink's tasks
            await asyncio.sleep(0.01)


@contextlib.asynccontextmanager
async def running(sink: Sink) -> AsyncIterator[Sink]:
    task = asyncio.create_task(sink.run(), name="sink")
    try:
        yield sink
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_restart_queries_present_robots_for_what_the_crash_lost(tmp_path: Path) -> None:
    port = free_tcp_port()
    cfg = SinkConfig(
        team=TEAM, out_dir=tmp_path / "out", state_dir=tmp_path / "state",
        write_period_s=3600.0, mesh=loopback_settings(port),
    )  # fmt: skip
    async with contextlib.AsyncExitStack() as stack:
        robot_mesh, sink_mesh = await asyncio.gather(
            stack.enter_async_context(Mesh(loopback_settings(None, [port]))),
            stack.enter_async_context(Mesh(cfg.mesh)),
        )
        robot = FakeRobot(robot_mesh, 7)
        for k in ((0, 0), (1, 0), (0, 1)):
            robot.paint(k, 1)

        # the first sink life: gets version 1 of everything, persists it
        first = Sink(cfg, sink_mesh, RealClock())
        for k in sorted(robot.grid.tiles):
            first.handle(KEYS.tile(7, *k), robot.tile_payload(k))
        assert first.flush() == 3
        # then more arrives and is applied, but the sink crashes before the next batch
        robot.paint((0, 0), 2)
        robot.paint((2, 2), 1)
        for k in ((0, 0), (2, 2)):
            first.handle(KEYS.tile(7, *k), robot.tile_payload(k))
        assert first.status()["unsaved_tiles"] == 2
        del first  # no flush: a crash

        second = Sink(cfg, sink_mesh, RealClock())
        assert second.merged.holdings() == {"7": {(0, 0): 1, (1, 0): 1, (0, 1): 1}}
        async with running(second):
            await eventually(lambda: second.counters.fetches >= 1 and not second._fetching)
            # it asked for exactly what it did not hold, and got it
            assert robot.requests[0] == {"0_0": 1, "1_0": 1, "0_1": 1}
            assert second.counters.tiles_fetched == 2
            assert second.merged.holdings()["7"] == robot.grid.versions()
            assert second.merged_grid().same_cells(robot.grid)


async def test_a_reappearing_robot_is_queried_for_newer_tiles(tmp_path: Path) -> None:
    port = free_tcp_port()
    cfg = SinkConfig(
        team=TEAM, out_dir=tmp_path / "out", state_dir=None, write_period_s=3600.0,
        status_period_s=0.2, mesh=loopback_settings(port),
    )  # fmt: skip
    async with contextlib.AsyncExitStack() as stack:
        robot_mesh, sink_mesh, watcher = await asyncio.gather(
            stack.enter_async_context(Mesh(loopback_settings(None, [port]))),
            stack.enter_async_context(Mesh(cfg.mesh)),
            stack.enter_async_context(Mesh(loopback_settings(None, [port], mode="client"))),
        )
        status_sub = watcher.subscribe(
            KEYS.sink_status(), maxsize=1, overflow=Overflow.LATEST_PER_KEY
        )
        robot = FakeRobot(robot_mesh, 3)
        robot.paint((0, 0), 1)
        sink = Sink(cfg, sink_mesh, RealClock())
        async with running(sink), status_sub:
            await eventually(lambda: sink.counters.tiles_fetched == 1 and not sink._fetching)
            view = sink.robots[3]
            assert view.alive
            assert view.appearances == 1

            robot.token.close()  # out of range
            await eventually(lambda: not view.alive)
            robot.paint((0, 0), 2)  # it keeps mapping while away; nothing reaches the sink
            robot.paint((1, 1), 1)
            robot.token = robot_mesh.liveliness_token(KEYS.alive(3))  # back in range
            await eventually(lambda: sink.counters.tiles_fetched == 3 and not sink._fetching)
            assert view.appearances == 2
            assert robot.requests == [{}, {"0_0": 1}]
            assert sink.merged_grid().same_cells(robot.grid)

            # the status on the mesh says who is alive and what the sink holds
            async def alive_status() -> dict[str, object]:
                while True:
                    s = json.loads((await status_sub.recv()).payload)
                    if s["alive"] == [3] and s["tiles_applied"] == 3:
                        return s  # type: ignore[no-any-return]

            published = await asyncio.wait_for(alive_status(), WAIT_S)
            assert published["map_area_m2"] == pytest.approx(sink.explored_area_m2())


async def test_a_robot_that_does_not_answer_costs_a_counted_failure_not_a_crash(
    tmp_path: Path,
) -> None:
    port = free_tcp_port()
    cfg = SinkConfig(team=TEAM, out_dir=tmp_path, mesh=loopback_settings(port))
    async with contextlib.AsyncExitStack() as stack:
        robot_mesh, sink_mesh = await asyncio.gather(
            stack.enter_async_context(Mesh(loopback_settings(None, [port]))),
            stack.enter_async_context(Mesh(cfg.mesh)),
        )

        async def garbage(query: Query) -> list[tuple[str, bytes]]:
            return [(KEYS.tile(5, 0, 0), b"\xc1 not msgpack"), (KEYS.tile(5, 1, 0), raw({"v": 9}))]

        async with robot_mesh.serve(KEYS.map_query(5), garbage):
            sink = Sink(cfg, sink_mesh, RealClock())
            async with asyncio.timeout(WAIT_S):
                while not sink.drops.total:  # until the queryable's route reaches the sink
                    assert await sink.fetch_missing(5) == 0
            assert sink.drops.as_dict() == {"msgpack": 1, "version": 1}
        assert await sink.fetch_missing(6) == 0  # nobody serves robot 6: no replies at all
