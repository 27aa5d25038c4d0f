"""The Zenoh mesh: one session per daemon, and the one seam between Zenoh's threads and asyncio.

This is the only module that imports :mod:`zenoh`. Everything it hands to the rest of teamd is a
plain value (``bytes``, ``str``) delivered on the event loop.

Threads. Zenoh runs every callback on a thread of its own (one Python thread per declared
entity, ``/work/shared/specs/zenoh.md`` §3). Those callbacks here only copy the payload to
``bytes``, put it in a bounded inbox (under a lock, overflow policy applied there) and wake the
loop with ``loop.call_soon_threadsafe``; they tolerate a closed loop, because Zenoh keeps
running queued callbacks after ``undeclare()`` and ``close()`` return. Nothing else touches
asyncio off the loop (the python-can notifier pattern).

Topology. In zenoh 1.10 peers never relay for other peers and only routers route across hops
(§2), so a TEAM daemon's session is a *router* by default: a robot with no direct link to the
sink still delivers through its neighbours, as OLSR did on the paper's testbed. A peer (or a
router) linked to two routers that are themselves linked can receive a message twice, so
delivery is **at-least-once**; the consumers are idempotent (poses carry ``seq``, tiles a
``version``, and merging a tile twice is a no-op).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import json
import logging
import socket
import threading
from collections import OrderedDict, deque
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Generic, Literal, NamedTuple, Self, TypeVar

import json5
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from teamd.errors import ConfigError, MeshError

log = logging.getLogger(__name__)

T = TypeVar("T")


# --------------------------------------------------------------------------------------------
# settings


class MeshSettings(BaseModel):
    """How a daemon joins the mesh.

    Safe defaults: a router (the only mode that relays, §2) listening on port 7447, no
    multicast scouting and no gossip (the topology is what ``connect`` says; a team never
    discovers a stranger's session), a 3 s link lease (traffic through a frozen or out-of-range
    relay fails over after 2.5 s instead of 8 s, benchmarks/bench_mesh_failover.py) and a 2 s
    open timeout (a frozen neighbour whose kernel still accepts TCP costs 2 s, not 10 s).

    ``zenoh_config_file`` is a Zenoh JSON5 file (endpoints, TLS, access control, anything Zenoh
    knows). Merge rule, key by key: a key the file sets is taken from the file; every key of the
    table in :data:`SETTING_KEYS` that the file does not set is filled from these settings. A
    setting given explicitly here that the file overrides with another value is logged as a
    warning. Zenoh validates the file itself: an unknown key is a :class:`ConfigError`.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["router", "peer", "client"] = "router"
    listen: tuple[str, ...] = ("tcp/[::]:7447",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False
    lease_ms: int = Field(default=3000, ge=200, le=600_000)
    open_timeout_ms: int = Field(default=2000, ge=100, le=600_000)
    zenoh_config_file: Path | None = None


SETTING_KEYS: dict[str, str] = {
    "mode": "mode",
    "listen": "listen/endpoints",
    "connect": "connect/endpoints",
    "multicast_scouting": "scouting/multicast/enabled",
    "gossip": "scouting/gossip/enabled",
    "lease_ms": "transport/link/tx/lease",
    "open_timeout_ms": "transport/unicast/open_timeout",
}
"""MeshSettings field -> the Zenoh config path it fills."""


def _lookup(tree: object, path: str) -> tuple[bool, object]:
    node = tree
    for part in path.split("/"):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _as_json(value: object) -> object:
    return list(value) if isinstance(value, tuple) else value


def build_zenoh_config(settings: MeshSettings) -> zenoh.Config:
    """The :class:`zenoh.Config` for ``settings``, merged with the user's file (MeshSettings)."""
    user_tree: object = {}
    path = settings.zenoh_config_file
    if path is not None:
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read Zenoh config: {exc}") from exc
        try:
            user_tree = json5.loads(text)
        except ValueError as exc:
            raise ConfigError(f"{path}: not valid JSON5: {exc}") from exc
        if not isinstance(user_tree, dict):
            raise ConfigError(f"{path}: a Zenoh config is a JSON5 object")
        try:
            config = zenoh.Config.from_json5(text)
        except zenoh.ZError as exc:
            raise ConfigError(f"{path}: Zenoh rejects it: {exc}") from exc
    else:
        config = zenoh.Config()
    for field, zpath in SETTING_KEYS.items():
        ours = _as_json(getattr(settings, field))
        present, theirs = _lookup(user_tree, zpath)
        if present:
            if field in settings.model_fields_set and theirs != ours:
                log.warning(
                    "%s sets %s=%r; it overrides mesh setting %s=%r",
                    path,
                    zpath,
                    theirs,
                    field,
                    ours,
                )
            continue
        try:
            config.insert_json5(zpath, json.dumps(ours))
        except zenoh.ZError as exc:
            raise ConfigError(f"mesh setting {field}={ours!r}: Zenoh rejects it: {exc}") from exc
    return config


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for tests and benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def loopback_settings(
    listen_port: int | None,
    connect_ports: Sequence[int] = (),
    *,
    mode: Literal["router", "peer", "client"] = "router",
    lease_ms: int = 3000,
    open_timeout_ms: int = 2000,
) -> MeshSettings:
    """Settings for a session on 127.0.0.1 only; ``listen_port=None`` means no listener."""
    return MeshSettings(
        mode=mode,
        listen=() if listen_port is None else (f"tcp/127.0.0.1:{listen_port}",),
        connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect_ports),
        multicast_scouting=False,
        gossip=False,
        lease_ms=lease_ms,
        open_timeout_ms=open_timeout_ms,
    )


# --------------------------------------------------------------------------------------------
# values handed to the loop


class Sample(NamedTuple):
    key: str
    payload: bytes
    attachment: bytes | None = None


class Presence(NamedTuple):
    """A liveliness token appeared (``alive``) or went away: ``async for key, alive in ...``."""

    key: str
    alive: bool


@dataclass(frozen=True, slots=True)
class Query:
    key_expr: str
    parameters: str
    payload: bytes | None
    attachment: bytes | None


class Reply(NamedTuple):
    """A reply to :meth:`Mesh.get`: a sample (``ok``), or an error such as ``b"Timeout"``
    (``ok`` False; ``key`` is then the selector that was queried)."""

    key: str
    payload: bytes
    ok: bool


@dataclass(frozen=True, slots=True)
class MeshInfo:
    zid: str
    routers: tuple[str, ...]
    peers: tuple[str, ...]


def _zbytes(value: zenoh.ZBytes | None) -> bytes | None:
    return None if value is None else value.to_bytes()


# --------------------------------------------------------------------------------------------
# bounded inbox on the loop


class Overflow(enum.StrEnum):
    """What a full inbox does with one more item (always counted in ``dropped``)."""

    DROP_OLDEST = "drop_oldest"  # keep the newest maxsize items
    DROP_NEWEST = "drop_newest"  # keep the oldest maxsize items, refuse the new one
    LATEST_PER_KEY = "latest_per_key"  # coalesce: one pending item per key, the newest wins


class _Stream(Generic[T]):
    """A bounded inbox filled on Zenoh threads, read on the loop as an async iterator.

    The overflow policy is applied where items arrive, under a lock, so the inbox is bounded
    even while the loop is busy; the loop is woken once per burst (the python-can notifier
    pattern), not once per sample. For LATEST_PER_KEY an item replaces the pending item of its
    key in place (it keeps its turn); a new key in a full inbox evicts the oldest pending key.
    """

    def __init__(
        self,
        mesh: Mesh,
        key_expr: str,
        maxsize: int,
        overflow: Overflow,
        key_of: Callable[[T], str],
    ) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.key_expr = key_expr
        self.maxsize = maxsize
        self.overflow = overflow
        self.received = 0
        self.dropped = 0
        self._mesh = mesh
        self._loop = mesh.loop
        self._key_of = key_of
        self._lock = threading.Lock()
        self._fifo: deque[T] = deque()
        self._by_key: OrderedDict[str, T] = OrderedDict()
        self._wake_scheduled = False
        self._ready = asyncio.Event()
        self._closed = False
        self._entity: Any = None  # the zenoh subscriber, set by the Mesh after declaring

    # -- zenoh thread side
    def _deliver(self, item: T) -> None:
        if self._closed:
            return
        with self._lock:
            self._insert(item)
            if self._wake_scheduled:
                return
            self._wake_scheduled = True
        # the loop may be closed already: callbacks outlive close() (zenoh.md §3)
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._wake)

    def _insert(self, item: T) -> None:
        self.received += 1
        if self.overflow is Overflow.LATEST_PER_KEY:
            key = self._key_of(item)
            if key in self._by_key:
                self.dropped += 1
            elif len(self._by_key) >= self.maxsize:
                self._by_key.popitem(last=False)
                self.dropped += 1
            self._by_key[key] = item
        elif len(self._fifo) < self.maxsize:
            self._fifo.append(item)
        else:
            self.dropped += 1
            if self.overflow is Overflow.DROP_OLDEST:
                self._fifo.popleft()
                self._fifo.append(item)

    # -- loop side
    def _wake(self) -> None:
        with self._lock:
            self._wake_scheduled = False
        self._ready.set()

    @property
    def pending(self) -> int:
        return len(self._fifo) + len(self._by_key)

    @property
    def closed(self) -> bool:
        return self._closed

    def get_nowait(self) -> T | None:
        with self._lock:
            if self._by_key:
                return self._by_key.popitem(last=False)[1]
            if self._fifo:
                return self._fifo.popleft()
        return None

    async def recv(self) -> T:
        """The next item; raises MeshError once closed and drained."""
        while True:
            item = self.get_nowait()
            if item is not None:
                return item
            if self._closed:
                raise MeshError(f"subscription to {self.key_expr!r} is closed")
            # no await between the empty check and clear(): a later _deliver schedules _wake
            self._ready.clear()
            await self._ready.wait()

    def __aiter__(self) -> Self:
        return self

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()

    async def __anext__(self) -> T:
        try:
            return await self.recv()
        except MeshError:
            raise StopAsyncIteration from None

    def _close_local(self) -> None:
        self._closed = True
        self._ready.set()

    def close(self) -> None:
        """Undeclare; pending items can still be read, then iteration ends."""
        if self._closed:
            return
        self._close_local()
        self._mesh._forget(self)
        entity, self._entity = self._entity, None
        if entity is not None and not self._mesh.closed:
            _undeclare(entity)


class Subscription(_Stream[Sample]):
    """Samples on a key expression, from :meth:`Mesh.subscribe`."""

    def _on_sample(self, zs: zenoh.Sample) -> None:
        if self._closed:
            return
        self._deliver(Sample(str(zs.key_expr), zs.payload.to_bytes(), _zbytes(zs.attachment)))


class LivelinessWatch(_Stream[Presence]):
    """Tokens appearing and disappearing, from :meth:`Mesh.watch_liveliness`."""

    def _on_sample(self, zs: zenoh.Sample) -> None:
        if self._closed:
            return
        self._deliver(Presence(str(zs.key_expr), zs.kind == zenoh.SampleKind.PUT))


# --------------------------------------------------------------------------------------------
# publishing


class Congestion(enum.Enum):
    """What ``put`` does when the link's transmit queue is full."""

    DROP = "drop"  # drop the message; put never blocks (poses: a newer one follows in 100 ms)
    BLOCK = "block"  # wait for the queue; use ``aput`` so the wait happens off the loop


class Priority(enum.Enum):
    REAL_TIME = "real_time"
    INTERACTIVE_HIGH = "interactive_high"
    INTERACTIVE_LOW = "interactive_low"
    DATA_HIGH = "data_high"
    DATA = "data"
    DATA_LOW = "data_low"
    BACKGROUND = "background"


_ZCONGESTION = {
    Congestion.DROP: zenoh.CongestionControl.DROP,
    Congestion.BLOCK: zenoh.CongestionControl.BLOCK,
}
_ZPRIORITY = {p: getattr(zenoh.Priority, p.name) for p in Priority}


class Publisher:
    """A declared publisher on one key; see :meth:`Mesh.publisher`."""

    def __init__(self, mesh: Mesh, key: str, zpub: zenoh.Publisher, congestion: Congestion) -> None:
        self.key = key
        self.congestion = congestion
        self.sent = 0
        self._mesh = mesh
        self._zpub: zenoh.Publisher | None = zpub

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        """Send; never blocks with Congestion.DROP (a message with no subscriber goes nowhere)."""
        zpub = self._zpub
        if zpub is None:
            raise MeshError(f"publisher on {self.key!r} is closed")
        try:
            zpub.put(payload, attachment=attachment)
        except zenoh.ZError as exc:
            raise MeshError(f"put on {self.key!r} failed: {exc}") from exc
        self.sent += 1

    async def aput(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        """Send from the loop; a BLOCK publisher waits for its queue in a worker thread."""
        if self.congestion is Congestion.BLOCK:
            await asyncio.to_thread(self.put, payload, attachment=attachment)
        else:
            self.put(payload, attachment=attachment)

    @property
    def matching(self) -> bool:
        """Whether any subscriber for this key is known (through any number of routers)."""
        return self._zpub is not None and self._zpub.matching_status

    async def wait_matching(self, timeout_s: float) -> None:
        """Wait until a subscriber is known; TimeoutError after ``timeout_s``."""
        zpub = self._zpub
        if zpub is None:
            raise MeshError(f"publisher on {self.key!r} is closed")
        loop = self._mesh.loop
        matched = asyncio.Event()

        def on_status(status: zenoh.MatchingStatus) -> None:
            if status.matching:
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(matched.set)

        listener = zpub.declare_matching_listener(on_status)
        try:
            if zpub.matching_status:
                return
            async with asyncio.timeout(timeout_s):
                await matched.wait()
        finally:
            _undeclare(listener)

    def close(self) -> None:
        zpub, self._zpub = self._zpub, None
        self._mesh._forget(self)
        if zpub is not None and not self._mesh.closed:
            _undeclare(zpub)


class LivelinessToken:
    """A declared liveliness token; gone when closed, when the mesh closes or the process dies."""

    def __init__(self, mesh: Mesh, key: str, ztoken: zenoh.LivelinessToken) -> None:
        self.key = key
        self._mesh = mesh
        self._ztoken: zenoh.LivelinessToken | None = ztoken

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()

    def undeclare(self) -> None:
        """Zenoh's spelling of :meth:`close`."""
        self.close()

    def close(self) -> None:
        ztoken, self._ztoken = self._ztoken, None
        self._mesh._forget(self)
        if ztoken is not None and not self._mesh.closed:
            _undeclare(ztoken)


# --------------------------------------------------------------------------------------------
# queryables

QueryHandler = Callable[[Query], Awaitable[list[tuple[str, bytes]]]]
"""Runs on the loop; returns (reply key, payload) pairs. Reply keys must lie inside the query's."""


class Queryable:
    """Serves queries on the loop; see :meth:`Mesh.serve`.

    Each query is handled in its own task (at most ``max_in_flight`` at once; more get an error
    reply "busy"). Replies are sent and the query finalised in a worker thread, because a query
    kept alive holds the querier until its timeout (zenoh.md §3) and a reply may block on a full
    link. A handler that raises or overruns ``timeout_s`` gets an error reply, never a crash.
    """

    def __init__(
        self,
        mesh: Mesh,
        key_expr: str,
        handler: QueryHandler,
        *,
        max_in_flight: int,
        timeout_s: float,
    ) -> None:
        self.key_expr = key_expr
        self.max_in_flight = max_in_flight
        self.timeout_s = timeout_s
        self.served = 0
        self.failed = 0
        self.rejected = 0
        self._mesh = mesh
        self._loop = mesh.loop
        self._handler = handler
        self._tasks: set[asyncio.Task[None]] = set()
        self._closed = False
        self._entity: Any = None

    # -- zenoh thread side
    def _on_query(self, zq: zenoh.Query) -> None:
        if not self._closed:
            query = Query(
                str(zq.key_expr), str(zq.parameters), _zbytes(zq.payload), _zbytes(zq.attachment)
            )
            try:
                self._loop.call_soon_threadsafe(self._start, zq, query)
                return
            except RuntimeError:  # loop closed
                pass
        _drop(zq)

    # -- loop side
    def _start(self, zq: zenoh.Query, query: Query) -> None:
        if self._closed:  # no new task once closing: finalise at once
            self.rejected += 1
            _drop(zq)
            return
        if len(self._tasks) >= self.max_in_flight:
            self.rejected += 1
            coro = self._finish(zq, [], "busy")
        else:
            coro = self._serve(zq, query)
        task = self._loop.create_task(coro, name=f"query {self.key_expr}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, zq: zenoh.Query, query: Query) -> None:
        error: str | None = None
        replies: list[tuple[str, bytes]] = []
        try:
            async with asyncio.timeout(self.timeout_s):
                replies = await self._handler(query)
        except TimeoutError:
            error = f"handler timed out after {self.timeout_s} s"
        except asyncio.CancelledError:
            _drop(zq)
            raise
        except Exception as exc:  # a handler bug becomes an error reply, not a dead queryable
            log.exception("query handler for %s failed", self.key_expr)
            error = f"{type(exc).__name__}: {exc}"
        await self._finish(zq, replies, error)

    async def _finish(
        self, zq: zenoh.Query, replies: list[tuple[str, bytes]], error: str | None
    ) -> None:
        ok = await asyncio.to_thread(_reply_and_drop, zq, replies, error)
        if ok and error is None:
            self.served += 1
        else:
            self.failed += 1

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()
        await self._cancel_tasks()

    def close(self) -> None:
        """Stop taking queries; handlers already running finish (``async with`` cancels them)."""
        if self._closed:
            return
        self._closed = True
        self._mesh._forget(self)
        entity, self._entity = self._entity, None
        if entity is not None and not self._mesh.closed:
            _undeclare(entity)

    async def _cancel_tasks(self) -> None:
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def _reply_and_drop(zq: zenoh.Query, replies: list[tuple[str, bytes]], error: str | None) -> bool:
    """Worker thread: send the replies, then finalise the query whatever happened."""
    try:
        if error is not None:
            zq.reply_err(error.encode())
        else:
            for key, payload in replies:
                zq.reply(key, payload)
    except zenoh.ZError as exc:
        log.warning("reply to %s failed: %s", zq.key_expr, exc)
        return False
    finally:
        _drop(zq)
    return True


# --------------------------------------------------------------------------------------------
# the session


class Mesh:
    """One Zenoh session as an async context manager.

    >>> async with Mesh(settings) as mesh:
    ...     pub = mesh.publisher(keys.pose(3))
    ...     async for sample in mesh.subscribe(keys.all_poses(), maxsize=64,
    ...                                        overflow=Overflow.LATEST_PER_KEY): ...

    Opening a router takes ~0.5 s (zenoh.md §1) and happens in a worker thread, as does closing.
    Leaving the context undeclares everything, ends every iterator, cancels running query
    handlers and closes the session.
    """

    def __init__(self, settings: MeshSettings | None = None) -> None:
        self.settings = settings if settings is not None else MeshSettings()
        self._session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._entities: set[_Stream[Any] | Publisher | LivelinessToken | Queryable] = set()
        self._gets: set[asyncio.Future[None]] = set()

    # -- lifetime
    async def __aenter__(self) -> Self:
        if self._session is not None or self._closed:
            raise MeshError("a Mesh is entered once")
        self._loop = asyncio.get_running_loop()
        config = build_zenoh_config(self.settings)
        s = self.settings
        try:
            self._session = await asyncio.to_thread(zenoh.open, config)
        except zenoh.ZError as exc:
            raise MeshError(
                f"cannot open Zenoh {s.mode} session (listen={list(s.listen)},"
                f" connect={list(s.connect)}): {exc}"
            ) from exc
        log.info("mesh open: %s %s listen=%s connect=%s", s.mode, self.zid, s.listen, s.connect)
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._closed:
            return
        self._closed = True
        entities, self._entities = list(self._entities), set()
        for entity in entities:
            if isinstance(entity, _Stream):
                entity._close_local()
            elif isinstance(entity, Queryable):
                entity._closed = True
        for fut in self._gets:
            if not fut.done():
                fut.set_exception(MeshError("mesh closed during get"))
        await asyncio.gather(*(e._cancel_tasks() for e in entities if isinstance(e, Queryable)))
        session, self._session = self._session, None
        if session is not None:
            # close() undeclares every entity; it takes a few ms, so keep it off the loop
            await asyncio.to_thread(session.close)
            log.info("mesh closed")

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            raise MeshError("the mesh is not open")
        return self._loop

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise MeshError("the mesh is not open" if not self._closed else "the mesh is closed")
        return self._session

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    def info(self) -> MeshInfo:
        info = self.session.info
        return MeshInfo(
            str(info.zid()),
            tuple(str(z) for z in info.routers_zid()),
            tuple(str(z) for z in info.peers_zid()),
        )

    def _forget(self, entity: _Stream[Any] | Publisher | LivelinessToken | Queryable) -> None:
        self._entities.discard(entity)

    # -- pub/sub
    def publisher(
        self,
        key: str,
        *,
        congestion: Congestion = Congestion.DROP,
        priority: Priority = Priority.DATA,
        express: bool = False,
    ) -> Publisher:
        """Declare a publisher.

        Recommended: poses ``DROP``, ``INTERACTIVE_HIGH``, ``express=True`` (latest wins, no
        batching delay, never stuck behind a tile batch); tiles and ranges ``BLOCK`` with
        ``aput`` and ``DATA`` (each one counts, and the wait for a congested link happens in a
        worker thread, not on the loop); status ``DROP`` and ``DATA_LOW``.
        """
        try:
            zpub = self.session.declare_publisher(
                key,
                congestion_control=_ZCONGESTION[congestion],
                priority=_ZPRIORITY[priority],
                express=express,
            )
        except zenoh.ZError as exc:
            raise MeshError(f"cannot declare publisher on {key!r}: {exc}") from exc
        pub = Publisher(self, key, zpub, congestion)
        self._entities.add(pub)
        return pub

    def put(self, key: str, payload: bytes, *, attachment: bytes | None = None) -> None:
        """One-off put (Congestion.DROP); prefer a declared publisher for repeated keys."""
        try:
            self.session.put(key, payload, attachment=attachment)
        except zenoh.ZError as exc:
            raise MeshError(f"put on {key!r} failed: {exc}") from exc

    def subscribe(self, key_expr: str, *, maxsize: int, overflow: Overflow) -> Subscription:
        """Samples matching ``key_expr`` as an async iterator with a bounded inbox."""
        sub = Subscription(self, key_expr, maxsize, overflow, key_of=_sample_key)
        try:
            sub._entity = self.session.declare_subscriber(key_expr, sub._on_sample)
        except zenoh.ZError as exc:
            raise MeshError(f"cannot subscribe to {key_expr!r}: {exc}") from exc
        self._entities.add(sub)
        return sub

    # -- liveliness
    def liveliness_token(self, key: str) -> LivelinessToken:
        try:
            ztoken = self.session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise MeshError(f"cannot declare liveliness token {key!r}: {exc}") from exc
        token = LivelinessToken(self, key, ztoken)
        self._entities.add(token)
        return token

    def watch_liveliness(self, key_expr: str, *, maxsize: int = 1024) -> LivelinessWatch:
        """Presence changes for ``key_expr``, starting with the tokens present now.

        Coalesced per key (LATEST_PER_KEY): a reader that falls behind sees each key's latest
        state, so a quick vanish-and-return may read as one "alive".
        """
        watch = LivelinessWatch(
            self, key_expr, maxsize, Overflow.LATEST_PER_KEY, key_of=_presence_key
        )
        try:
            watch._entity = self.session.liveliness().declare_subscriber(
                key_expr, watch._on_sample, history=True
            )
        except zenoh.ZError as exc:
            raise MeshError(f"cannot watch liveliness of {key_expr!r}: {exc}") from exc
        self._entities.add(watch)
        return watch

    async def alive(self, key_expr: str, *, timeout_s: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens present now."""
        keys: list[str] = []

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                keys.append(str(reply.ok.key_expr))

        await self._await_replies(
            lambda handler: self.session.liveliness().get(key_expr, handler, timeout=timeout_s),
            on_reply,
            timeout_s,
        )
        return sorted(set(keys))

    # -- queries
    def serve(
        self,
        key_expr: str,
        handler: QueryHandler,
        *,
        max_in_flight: int = 8,
        timeout_s: float = 10.0,
    ) -> Queryable:
        """Answer queries on ``key_expr`` with ``handler`` (run on the loop)."""
        queryable = Queryable(
            self, key_expr, handler, max_in_flight=max_in_flight, timeout_s=timeout_s
        )
        try:
            queryable._entity = self.session.declare_queryable(key_expr, queryable._on_query)
        except zenoh.ZError as exc:
            raise MeshError(f"cannot declare queryable {key_expr!r}: {exc}") from exc
        self._entities.add(queryable)
        return queryable

    async def get(
        self,
        selector: str,
        *,
        payload: bytes | None = None,
        attachment: bytes | None = None,
        timeout_s: float = 5.0,
        max_replies: int = 65536,
    ) -> list[Reply]:
        """Query every matching queryable; all replies, unconsolidated, in arrival order.

        Returns when every queryable has finished or ``timeout_s`` passed (then Zenoh adds an
        error reply "Timeout" for those that did not finish). Replies beyond ``max_replies``
        are counted in the log and discarded.
        """
        replies: list[Reply] = []
        overflow = 0

        def on_reply(reply: zenoh.Reply) -> None:
            nonlocal overflow
            if len(replies) >= max_replies:
                overflow += 1
            elif reply.ok is not None:
                replies.append(Reply(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), True))
            elif reply.err is not None:
                replies.append(Reply(selector, reply.err.payload.to_bytes(), False))

        await self._await_replies(
            lambda handler: self.session.get(
                selector,
                handler,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout_s,
                payload=payload,
                attachment=attachment,
            ),
            on_reply,
            timeout_s,
        )
        if overflow:
            log.warning("get %s: %d replies beyond %d discarded", selector, overflow, max_replies)
        return replies

    async def _await_replies(
        self,
        start: Callable[[zenoh.handlers.Callback[zenoh.Reply]], None],
        on_reply: Callable[[zenoh.Reply], None],
        timeout_s: float,
    ) -> None:
        # replies arrive on a Zenoh thread; the drop callback fires after the last one
        loop = self.loop
        done: asyncio.Future[None] = loop.create_future()

        def resolve() -> None:
            if not done.done():
                done.set_result(None)

        def on_drop() -> None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(resolve)

        self._gets.add(done)
        try:
            try:
                start(zenoh.handlers.Callback(on_reply, on_drop))
            except zenoh.ZError as exc:
                raise MeshError(f"query failed: {exc}") from exc
            # Zenoh enforces timeout_s itself; the margin only guards against a lost drop
            async with asyncio.timeout(timeout_s + 2.0):
                await done
        finally:
            self._gets.discard(done)


def _undeclare(entity: Any) -> None:
    # the stubs leave undeclare/drop unannotated; both are idempotent and raise only ZError
    with contextlib.suppress(zenoh.ZError):
        entity.undeclare()


def _drop(zq: Any) -> None:
    with contextlib.suppress(zenoh.ZError):
        zq.drop()


def _sample_key(sample: Sample) -> str:
    return sample.key


def _presence_key(presence: Presence) -> str:
    return presence.key
