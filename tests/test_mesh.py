"""The Zenoh seam, over real sessions on 127.0.0.1 (no multicast, no gossip, free ports)."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from teamd.errors import ConfigError, MeshError
from teamd.grid import encode_tile
from teamd.mesh import (
    Congestion,
    Mesh,
    MeshSettings,
    Overflow,
    Presence,
    Priority,
    Query,
    Sample,
    Subscription,
    _Stream,
    build_zenoh_config,
    free_tcp_port,
    loopback_settings,
)
from teamd.wire import (
    DropCounter,
    DropReason,
    Keys,
    PoseMsg,
    TileMsg,
    TileRequest,
    decode,
    encode,
    try_decode,
)

KEYS = Keys("t1")
COV = (0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.001)
WAIT_S = 10.0  # generous: CI machines are loaded; a passing test returns long before


def pose(robot: int, seq: int) -> bytes:
    msg = PoseMsg(
        robot=robot, t=float(seq), seq=seq, x=0.1 * seq, y=0.0, theta=0.0, cov=COV,
        source="fix", n_anchors=3,
    )  # fmt: skip
    return encode(msg)


async def eventually(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    """Wait for a condition set by Zenoh threads; fails with TimeoutError, never sleeps blind."""
    async with asyncio.timeout(timeout_s):
        while not predicate():  # noqa: ASYNC110 - the state changes on Zenoh threads, no Event
            await asyncio.sleep(0.005)


async def routes_up(src: Mesh, dst: Mesh) -> None:
    """Probe until data flows from src to dst.

    Between routers, ``matching`` turns true a moment before the link-state routes are in
    place: puts made right then are lost in about 1 of 6 fresh links (measured), so tests that
    count messages wait for a probe to arrive first.
    """
    probe_key = f"probe/{dst.zid}"
    sub = dst.subscribe(probe_key, maxsize=1, overflow=Overflow.DROP_OLDEST)
    pub = src.publisher(probe_key)
    try:

        def arrived() -> bool:
            pub.put(b"probe")
            return sub.received > 0

        await eventually(arrived)
    finally:
        pub.close()
        sub.close()


async def open_all(stack: contextlib.AsyncExitStack, *settings: MeshSettings) -> list[Mesh]:
    """Open sessions concurrently (a router takes ~0.5 s to open); all closed by the stack."""
    meshes = [Mesh(s) for s in settings]
    await asyncio.gather(*(stack.enter_async_context(m) for m in meshes))
    return meshes


async def collect(sub: Subscription, n: int) -> list[Sample]:
    out: list[Sample] = []
    async with asyncio.timeout(WAIT_S):
        while len(out) < n:
            out.append(await sub.recv())
    return out


# ------------------------------------------------------------------------------ settings


def test_defaults_are_a_quiet_router() -> None:
    cfg = build_zenoh_config(MeshSettings())
    assert cfg.get_json("mode") == '"router"'
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("scouting/gossip/enabled") == "false"
    assert cfg.get_json("transport/link/tx/lease") == "3000"
    assert cfg.get_json("transport/unicast/open_timeout") == "2000"
    assert cfg.get_json("connect/endpoints") == "[]"


def test_user_file_wins_and_our_defaults_fill_the_rest(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        """{ // a user's file: JSON5 comments, unquoted keys, trailing commas
          mode: "peer",
          listen: { endpoints: ["tcp/127.0.0.1:17555"], },
          transport: { link: { tx: { lease: 5000 } } },
        }"""
    )
    settings = MeshSettings(zenoh_config_file=path, listen=("tcp/127.0.0.1:1",), lease_ms=3000)
    cfg = build_zenoh_config(settings)
    assert cfg.get_json("mode") == '"peer"'  # the file's, though it equals zenoh's own default
    assert cfg.get_json("listen/endpoints") == '["tcp/127.0.0.1:17555"]'
    assert cfg.get_json("transport/link/tx/lease") == "5000"
    assert cfg.get_json("scouting/multicast/enabled") == "false"  # ours: the file is silent
    assert cfg.get_json("transport/unicast/open_timeout") == "2000"
    overridden = {r.getMessage().split(" sets ")[1].split("=")[0] for r in caplog.records}
    assert overridden == {"listen/endpoints", "transport/link/tx/lease"}


def test_bad_user_files_name_the_file(tmp_path: Path) -> None:
    bad_json = tmp_path / "bad.json5"
    bad_json.write_text("{ mode: ")
    with pytest.raises(ConfigError, match=r"bad\.json5: not valid JSON5"):
        build_zenoh_config(MeshSettings(zenoh_config_file=bad_json))
    unknown = tmp_path / "unknown.json5"
    unknown.write_text("{ nonsense: 1 }")
    with pytest.raises(ConfigError, match=r"unknown\.json5: Zenoh rejects it.*nonsense"):
        build_zenoh_config(MeshSettings(zenoh_config_file=unknown))
    with pytest.raises(ConfigError, match="cannot read"):
        build_zenoh_config(MeshSettings(zenoh_config_file=tmp_path / "missing.json5"))
    with pytest.raises(ConfigError, match="listen"):
        build_zenoh_config(MeshSettings(listen=("nonsense",)))


def test_settings_refuse_typos() -> None:
    with pytest.raises(ValidationError, match="lease"):
        MeshSettings.model_validate({"lease": 1000})
    with pytest.raises(ValidationError, match="mode"):
        MeshSettings.model_validate({"mode": "relay"})


async def test_unreachable_router_is_a_mesh_error() -> None:
    settings = loopback_settings(None, [free_tcp_port()], mode="client")
    with pytest.raises(MeshError, match="cannot open Zenoh client session"):
        async with Mesh(settings):
            pass


# ------------------------------------------------------------------------------ the inbox


class _FakeMesh:
    """The two things a _Stream needs from a Mesh, for loop-side tests without Zenoh."""

    closed = False

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def _forget(self, entity: object) -> None:
        pass


def _stream(loop: asyncio.AbstractEventLoop, maxsize: int, overflow: Overflow) -> _Stream[Sample]:
    mesh: Any = _FakeMesh(loop)
    return _Stream(mesh, "k/**", maxsize, overflow, key_of=lambda s: s.key)


def _reference(items: list[tuple[str, int]], maxsize: int, overflow: Overflow) -> list[Any]:
    if overflow is Overflow.DROP_OLDEST:
        return items[-maxsize:]
    if overflow is Overflow.DROP_NEWEST:
        return items[:maxsize]
    latest: dict[str, tuple[str, int]] = {}
    for key, value in items:  # newest value per key, in order of first pending arrival
        if key not in latest and len(latest) >= maxsize:
            del latest[next(iter(latest))]
        latest[key] = (key, value)
    return list(latest.values())


@given(
    st.lists(st.tuples(st.sampled_from("abcdef"), st.integers(0, 99)), max_size=60),
    st.integers(1, 8),
    st.sampled_from(list(Overflow)),
)
def test_inbox_policies_match_their_definition(
    items: list[tuple[str, int]], maxsize: int, overflow: Overflow
) -> None:
    loop = asyncio.new_event_loop()
    try:
        stream = _stream(loop, maxsize, overflow)
        for key, value in items:  # as Zenoh's thread would, with the loop not draining
            stream._deliver(Sample(key, bytes([value])))
        kept = []
        while (item := stream.get_nowait()) is not None:
            kept.append((item.key, item.payload[0]))
        assert kept == _reference(items, maxsize, overflow)
        assert stream.received == len(items)
        assert stream.dropped == len(items) - len(kept)
    finally:
        loop.close()


def test_a_callback_after_the_loop_closed_is_harmless() -> None:
    loop = asyncio.new_event_loop()
    stream = _stream(loop, 4, Overflow.DROP_OLDEST)
    loop.close()
    errors: list[BaseException] = []

    def zenoh_thread() -> None:
        try:
            stream._deliver(Sample("k/a", b"late"))
        except BaseException as exc:  # pragma: no cover - the failure being tested for
            errors.append(exc)

    thread = threading.Thread(target=zenoh_thread)
    thread.start()
    thread.join(WAIT_S)
    assert errors == []
    assert stream.received == 1  # buffered, and nobody scheduled on the dead loop


# ------------------------------------------------------------------------------ pub/sub


async def test_pub_sub_between_two_routers_in_order_with_attachments() -> None:
    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        a, b = await open_all(stack, loopback_settings(pa), loopback_settings(None, [pa]))
        sub = await stack.enter_async_context(
            b.subscribe(KEYS.all_poses(), maxsize=256, overflow=Overflow.DROP_NEWEST)
        )
        pub = a.publisher(KEYS.pose(1))
        await pub.wait_matching(WAIT_S)
        await routes_up(a, b)
        for seq in range(100):
            pub.put(pose(1, seq), attachment=seq.to_bytes(2, "big"))
        got = await collect(sub, 100)
        assert [s.key for s in got] == [KEYS.pose(1)] * 100
        drops = DropCounter()
        decoded = [try_decode(s.key, s.payload, KEYS, drops) for s in got]
        assert [m.seq for m in decoded if isinstance(m, PoseMsg)] == list(range(100))
        assert [int.from_bytes(s.attachment or b"", "big") for s in got] == list(range(100))
        assert drops.total == 0
        assert pub.sent == 100
        assert sub.dropped == 0
    assert sub.closed
    with pytest.raises(MeshError, match="closed"):
        await sub.recv()


async def test_overflow_policies_with_a_stalled_consumer() -> None:
    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        a, b = await open_all(stack, loopback_settings(pa), loopback_settings(None, [pa]))
        oldest = b.subscribe("t1/q/*", maxsize=5, overflow=Overflow.DROP_OLDEST)
        newest = b.subscribe("t1/q/*", maxsize=5, overflow=Overflow.DROP_NEWEST)
        latest = b.subscribe("t1/q/*", maxsize=5, overflow=Overflow.LATEST_PER_KEY)
        pubs = [a.publisher(f"t1/q/{k}", congestion=Congestion.BLOCK) for k in "xyz"]
        for p in pubs:
            await p.wait_matching(WAIT_S)
        await routes_up(a, b)
        for i in range(60):  # nobody reads until all have arrived: a stalled consumer
            await pubs[i % 3].aput(i.to_bytes(1, "big"))
        await eventually(lambda: min(s.received for s in (oldest, newest, latest)) == 60)

        def drain(sub: Subscription) -> list[tuple[str, int]]:
            out = []
            while (s := sub.get_nowait()) is not None:
                out.append((s.key[-1], s.payload[0]))
            return out

        assert [v for _, v in drain(oldest)] == [55, 56, 57, 58, 59]
        assert [v for _, v in drain(newest)] == [0, 1, 2, 3, 4]
        assert sorted(drain(latest)) == [("x", 57), ("y", 58), ("z", 59)]
        assert (oldest.dropped, newest.dropped, latest.dropped) == (55, 55, 57)
        assert oldest.pending == newest.pending == latest.pending == 0


async def test_inbox_stays_bounded_while_the_loop_is_stalled() -> None:
    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        a, b = await open_all(stack, loopback_settings(pa), loopback_settings(None, [pa]))
        sub = b.subscribe("t1/stall", maxsize=5, overflow=Overflow.DROP_OLDEST)
        pub = a.publisher("t1/stall", congestion=Congestion.BLOCK)
        await pub.wait_matching(WAIT_S)
        await routes_up(a, b)

        def stall_the_loop() -> tuple[int, int, int]:
            # runs on the loop thread and blocks it: nothing scheduled on the loop can run
            sender = threading.Thread(target=lambda: [pub.put(bytes([i])) for i in range(100)])
            sender.start()
            deadline = time.monotonic() + WAIT_S
            while sub.received < 100 and time.monotonic() < deadline:
                time.sleep(0.005)
            sender.join(WAIT_S)
            return sub.received, sub.pending, sub.dropped

        assert stall_the_loop() == (100, 5, 95)
        assert [s.payload[0] for s in await collect(sub, 5)] == [95, 96, 97, 98, 99]


async def test_rogue_garbage_on_a_pose_key_is_counted_not_fatal() -> None:
    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        sink, rogue = await open_all(stack, loopback_settings(pa), loopback_settings(None, [pa]))
        sub = sink.subscribe(KEYS.all_poses(), maxsize=16, overflow=Overflow.DROP_NEWEST)
        pub = rogue.publisher(KEYS.pose(2))
        await pub.wait_matching(WAIT_S)
        await routes_up(rogue, sink)
        pub.put(b"\xc1\xff garbage")
        pub.put(pose(robot=7, seq=0))  # a robot id that disagrees with its key
        pub.put(b"\x93\x01\x02\x03")  # msgpack, but a list
        pub.put(pose(robot=2, seq=5))
        drops = DropCounter()
        got = [try_decode(s.key, s.payload, KEYS, drops) for s in await collect(sub, 4)]
        assert [(m.robot, m.seq) for m in got if isinstance(m, PoseMsg)] == [(2, 5)]
        assert drops.as_dict() == {"key_mismatch": 1, "msgpack": 1, "schema": 1}
        assert drops[DropReason.MSGPACK] == 1


# ------------------------------------------------------------------------------ liveliness


async def test_token_appears_and_vanishes_when_its_session_closes() -> None:
    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        (sink,) = await open_all(stack, loopback_settings(pa))
        watch = sink.watch_liveliness(KEYS.all_alive())
        async with contextlib.AsyncExitStack() as robot_stack:
            (robot,) = await open_all(robot_stack, loopback_settings(None, [pa]))
            robot.liveliness_token(KEYS.alive(4))
            async with asyncio.timeout(WAIT_S):
                assert await watch.recv() == Presence(KEYS.alive(4), alive=True)
            assert await sink.alive(KEYS.all_alive()) == [KEYS.alive(4)]
        async with asyncio.timeout(WAIT_S):
            assert await watch.recv() == Presence(KEYS.alive(4), alive=False)
        assert await sink.alive(KEYS.all_alive()) == []


async def test_history_reports_tokens_already_present_and_close_undeclares() -> None:
    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        sink, robot = await open_all(stack, loopback_settings(pa), loopback_settings(None, [pa]))
        first = sink.watch_liveliness(KEYS.all_alive())
        token = robot.liveliness_token(KEYS.alive(1))
        async with asyncio.timeout(WAIT_S):
            assert await first.recv() == Presence(KEYS.alive(1), alive=True)
        watch = sink.watch_liveliness(KEYS.all_alive())  # declared after the token arrived
        async with asyncio.timeout(WAIT_S):
            assert await watch.recv() == Presence(KEYS.alive(1), alive=True)
        token.undeclare()
        async with asyncio.timeout(WAIT_S):
            key, alive = await watch.recv()
        assert (key, alive) == (KEYS.alive(1), False)


# ------------------------------------------------------------------------------ queries


def _tile(robot: int, tx: int, ty: int, version: int) -> TileMsg:
    return TileMsg(
        robot=robot, t=0.0, tx=tx, ty=ty, version=version, resolution_m=0.05, tile_cells=16,
        data=encode_tile(np.full((16, 16), version / 16.0)),
    )  # fmt: skip


async def test_queryable_round_trip_with_several_replies_and_errors() -> None:
    tiles = {(0, 0): 3, (0, 1): 1, (-1, 0): 2}
    seen: list[Query] = []

    async def serve_map(query: Query) -> list[tuple[str, bytes]]:
        seen.append(query)
        req = TileRequest(robot=5)
        if query.payload is not None:
            decoded = decode(query.key_expr, query.payload, KEYS)
            assert isinstance(decoded, TileRequest)
            req = decoded
        await asyncio.sleep(0)  # a real handler awaits; the reply still goes out
        return [
            (KEYS.tile(5, tx, ty), encode(_tile(5, tx, ty, v)))
            for (tx, ty), v in tiles.items()
            if req.wants(tx, ty, v)
        ]

    async def broken(query: Query) -> list[tuple[str, bytes]]:
        raise RuntimeError("map not ready")

    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        robot, sink = await open_all(stack, loopback_settings(pa), loopback_settings(None, [pa]))
        queryable = await stack.enter_async_context(robot.serve(KEYS.map_query(5), serve_map))
        robot.serve(KEYS.map_query(6), broken)
        watch = sink.watch_liveliness(KEYS.all_alive())
        robot.liveliness_token(KEYS.alive(5))  # declared after the queryable: the sink's cue
        async with asyncio.timeout(WAIT_S):
            await watch.recv()

        started = time.monotonic()
        replies = await sink.get(KEYS.map_query(5), timeout_s=5.0)
        elapsed = time.monotonic() - started
        assert elapsed < 2.5  # the query was finalised at once, not left to time out
        assert sorted(r.key or "" for r in replies) == sorted(
            KEYS.tile(5, tx, ty) for tx, ty in tiles
        )
        assert all(r.ok for r in replies)

        have = TileRequest(robot=5, have={"0_0": 3, "0_1": 0})
        replies = await sink.get(KEYS.map_query(5), payload=encode(have), timeout_s=5.0)
        assert sorted(r.key or "" for r in replies) == sorted(
            [KEYS.tile(5, 0, 1), KEYS.tile(5, -1, 0)]
        )
        assert seen[-1].payload == encode(have)

        replies = await sink.get(KEYS.map_query(6), timeout_s=5.0)
        assert [(r.ok, r.payload) for r in replies] == [(False, b"RuntimeError: map not ready")]
        assert await sink.get(KEYS.map_query(9), timeout_s=5.0) == []
        assert queryable.served == 2


async def test_slow_handler_gets_an_error_reply_and_busy_queries_are_refused() -> None:
    release = asyncio.Event()

    async def slow(query: Query) -> list[tuple[str, bytes]]:
        await release.wait()
        return [(KEYS.tile(1, 0, 0), b"late")]

    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        robot, sink = await open_all(stack, loopback_settings(pa), loopback_settings(None, [pa]))
        queryable = robot.serve(KEYS.map_query(1), slow, max_in_flight=1, timeout_s=0.3)
        watch = sink.watch_liveliness(KEYS.all_alive())
        robot.liveliness_token(KEYS.alive(1))
        async with asyncio.timeout(WAIT_S):
            await watch.recv()
        first, second = await asyncio.gather(
            sink.get(KEYS.map_query(1), timeout_s=5.0), sink.get(KEYS.map_query(1), timeout_s=5.0)
        )
        payloads = sorted(r.payload for r in [*first, *second])
        assert payloads == [b"busy", b"handler timed out after 0.3 s"]
        assert queryable.rejected == 1
        assert queryable.failed == 2


async def test_closing_the_mesh_cancels_running_handlers() -> None:
    entered = asyncio.Event()

    async def forever(query: Query) -> list[tuple[str, bytes]]:
        entered.set()
        await asyncio.Event().wait()
        return []

    pa = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        (sink,) = await open_all(stack, loopback_settings(pa))
        async with contextlib.AsyncExitStack() as robot_stack:
            (robot,) = await open_all(robot_stack, loopback_settings(None, [pa]))
            robot.serve(KEYS.map_query(2), forever, timeout_s=60.0)
            watch = sink.watch_liveliness(KEYS.all_alive())
            robot.liveliness_token(KEYS.alive(2))
            async with asyncio.timeout(WAIT_S):
                await watch.recv()
            pending = asyncio.create_task(sink.get(KEYS.map_query(2), timeout_s=5.0))
            async with asyncio.timeout(WAIT_S):
                await entered.wait()
        # the robot left mid-query: the sink's get ends without replies or hangs no longer
        async with asyncio.timeout(WAIT_S):
            replies = await pending
        assert all(not r.ok for r in replies)


# ------------------------------------------------------------------------------ topologies


async def test_chain_delivers_through_a_relay() -> None:
    """A(router) - B(router) - S(router): A and S have no listener and only know B."""
    pb = free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        b, a, s = await open_all(
            stack,
            loopback_settings(pb),
            loopback_settings(None, [pb]),
            loopback_settings(None, [pb]),
        )
        await eventually(lambda: len(b.info().routers) == 2)
        assert a.info().routers == (b.zid,)  # no direct A-S link
        assert s.info().routers == (b.zid,)

        sub = s.subscribe(KEYS.all_poses(), maxsize=64, overflow=Overflow.DROP_NEWEST)
        watch = s.watch_liveliness(KEYS.all_alive())

        async def serve(query: Query) -> list[tuple[str, bytes]]:
            return [(KEYS.tile(1, 0, 0), encode(_tile(1, 0, 0, 1)))]

        a.serve(KEYS.map_query(1), serve)
        a.liveliness_token(KEYS.alive(1))
        pub = a.publisher(KEYS.pose(1), priority=Priority.INTERACTIVE_HIGH, express=True)
        await pub.wait_matching(WAIT_S)
        await routes_up(a, s)
        for seq in range(20):
            # paced like the real 10 Hz stream: an express INTERACTIVE_HIGH put has a one-batch
            # queue, so a tight burst may legitimately drop under CPU load (Congestion.DROP)
            pub.put(pose(1, seq))
            await asyncio.sleep(0.005)
        drops = DropCounter()
        got = [try_decode(x.key, x.payload, KEYS, drops) for x in await collect(sub, 20)]
        assert [m.seq for m in got if isinstance(m, PoseMsg)] == list(range(20))
        async with asyncio.timeout(WAIT_S):
            assert await watch.recv() == Presence(KEYS.alive(1), alive=True)
        replies = await s.get(KEYS.all_maps(), timeout_s=5.0)
        assert [r.key for r in replies] == [KEYS.tile(1, 0, 0)]


class PoseTally:
    """Drains a pose subscription into per-seq counts."""

    def __init__(self, sub: Subscription) -> None:
        self.sub = sub
        self.counts: Counter[int] = Counter()

    def drain(self) -> Counter[int]:
        while (s := self.sub.get_nowait()) is not None:
            msg = try_decode(s.key, s.payload, KEYS, DropCounter())
            assert isinstance(msg, PoseMsg)
            self.counts[msg.seq] += 1
        return self.counts


async def test_a_peer_on_two_linked_routers_is_delivered_at_least_once() -> None:
    """Zenoh 1.10 delivers twice here (zenoh.md §2, eclipse-zenoh/zenoh#2477); consumers must
    be idempotent. Every message arrives, each at most twice."""
    p1, p2 = free_tcp_port(), free_tcp_port()
    async with contextlib.AsyncExitStack() as stack:
        _r1, _r2, peer, sink = await open_all(
            stack,
            loopback_settings(p1),
            loopback_settings(p2, [p1]),
            loopback_settings(None, [p1, p2], mode="peer"),
            loopback_settings(None, [p2], mode="client"),
        )
        tally = PoseTally(
            sink.subscribe(KEYS.all_poses(), maxsize=512, overflow=Overflow.DROP_NEWEST)
        )
        pub = peer.publisher(KEYS.pose(3), congestion=Congestion.BLOCK)
        await pub.wait_matching(WAIT_S)
        probe = iter(range(10_000, 20_000))

        def both_routes_up() -> bool:  # a probe seen twice proves both paths carry data
            pub.put(pose(3, next(probe)))
            return any(n >= 2 for n in tally.drain().values())

        await eventually(both_routes_up)
        for seq in range(30):
            pub.put(pose(3, seq))
        await eventually(lambda: sum(n for q, n in tally.drain().items() if q < 30) >= 60)
        counts = {q: n for q, n in tally.drain().items() if q < 30}
        assert counts == dict.fromkeys(range(30), 2)
        assert tally.sub.dropped == 0
