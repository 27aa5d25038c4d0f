"""The team clock and the TDMA schedule (paper §III-B, Fig. 2, §V-A, Table III).

Two halves with different rules:

- :class:`TdmaSchedule` is pure maths over team time: who owns which window, who may drive or
  range, when a robot's next window opens, and how the rotation re-forms when the membership
  changes. No asyncio, no clock: every query takes the time ``t_s`` as an argument.
- :class:`Clock` and its implementations own "now" and every wait in teamd. :class:`TdmaTimer`
  joins the two: it sleeps on a clock until the windows of one robot.

Schedule. Members are robot ids, kept sorted. Window ``k`` is ``[t0 + k·W, t0 + (k+1)·W)`` and is
owned by ``members[k mod N]``, so robot ``i`` of ``N`` owns ``[t0 + (jN + i)W, t0 + (jN + i + 1)W)``
(paper Fig. 2). The last ``buffer_s`` of a window is a buffer: the owner stops driving but keeps
ranging and trilaterating (paper §V-A, 0.3 s). Windows never move when the membership changes;
only their owners do (see :meth:`TdmaSchedule.reform`).

Team time is seconds since a shared epoch. Every robot must agree on it to within a small
fraction of a window (NTP on the mesh is enough: the paper's worst-case radio delay is 400 ns).
"""

from __future__ import annotations

import abc
import asyncio
import heapq
import itertools
import logging
import math
import time
from collections.abc import Awaitable, Callable, Iterator, Sequence
from typing import Final, Literal, NamedTuple, TypeVar

from pydantic import BaseModel, ConfigDict, Field, model_validator

from teamd.errors import ConfigError, ScheduleError

log = logging.getLogger(__name__)

T = TypeVar("T")

Mode = Literal["tdma", "concurrent"]

DEFAULT_WINDOW_S: Final = 5.0  # paper Table III
DEFAULT_BUFFER_S: Final = 0.3  # paper §V-A
DEFAULT_GUARD_S: Final = 0.5  # re-form guard band; see TdmaSchedule.reform


# ---------------------------------------------------------------------------------------------
# Schedule maths (pure)
# ---------------------------------------------------------------------------------------------


class ScheduleLimits(BaseModel):
    """The bounds the paper puts on the TDMA window (§V-A), derived from their causes.

    The window must exceed the time to collect ``range_samples`` ranges at ``ranging_rate_hz``
    (10 at 20 Hz = 0.5 s) and must stay below the time a robot needs to drive out of radio range
    (``comm_range_m / max_speed_mps``). The paper states only "90 s" and the 0.22 m/s top speed
    (Table II); the default range of 19.8 m is what makes those agree.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    range_samples: int = Field(default=10, ge=1)
    ranging_rate_hz: float = Field(default=20.0, gt=0.0, allow_inf_nan=False)
    comm_range_m: float = Field(default=19.8, gt=0.0, allow_inf_nan=False)
    max_speed_mps: float = Field(default=0.22, gt=0.0, allow_inf_nan=False)

    @property
    def min_window_s(self) -> float:
        """Time to collect one averaged range: the shortest useful window (exclusive)."""
        return self.range_samples / self.ranging_rate_hz

    @property
    def max_window_s(self) -> float:
        """Time to drive out of radio range at top speed: the longest safe window (exclusive)."""
        return self.comm_range_m / self.max_speed_mps


DEFAULT_LIMITS: Final = ScheduleLimits()


class Slot(NamedTuple):
    """One window of the schedule.

    ``owner`` is the robot that may drive and range, or ``None``: in concurrent mode (everyone
    may), or in the rare guard slot of a re-formed schedule (nobody may; see ``reform``).
    The owner drives in ``[start_s, buffer_start_s)`` and ranges in ``[start_s, end_s)``.
    """

    owner: int | None
    start_s: float
    end_s: float
    buffer_start_s: float
    k: int  # grid index: the window is [t0 + k·W, t0 + (k+1)·W)

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s

    def contains(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s

    def in_buffer(self, t_s: float) -> bool:
        return self.buffer_start_s <= t_s < self.end_s


def _finite(value: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ScheduleError(f"{name} must be a number of seconds, got {value!r}") from None
    if not math.isfinite(v):
        raise ScheduleError(f"{name} must be a finite number of seconds, got {value!r}")
    return v


def _check_timing(window_s: float, buffer_s: float, guard_s: float, limits: ScheduleLimits) -> None:
    """Reject a window the paper rules out (§V-A); the message names the numbers."""
    lo, hi = limits.min_window_s, limits.max_window_s
    if lo >= hi:
        raise ScheduleError(
            f"schedule limits admit no window: collecting {limits.range_samples} ranges at "
            f"{limits.ranging_rate_hz:g} Hz takes {lo:g} s, but a robot leaves radio range "
            f"({limits.comm_range_m:g} m at {limits.max_speed_mps:g} m/s) in {hi:g} s"
        )
    if window_s <= lo:
        raise ScheduleError(
            f"TDMA window {window_s:g} s is too short: it must exceed the {lo:g} s needed to "
            f"collect {limits.range_samples} ranges at {limits.ranging_rate_hz:g} Hz"
        )
    if window_s >= hi:
        raise ScheduleError(
            f"TDMA window {window_s:g} s is too long: it must stay below the {hi:g} s a robot "
            f"needs to drive out of radio range ({limits.comm_range_m:g} m at "
            f"{limits.max_speed_mps:g} m/s)"
        )
    if not 0.0 <= buffer_s < window_s:
        raise ScheduleError(
            f"TDMA buffer {buffer_s:g} s must be at least 0 and shorter than the window "
            f"{window_s:g} s"
        )
    if not 0.0 <= guard_s < window_s / 2.0:
        raise ScheduleError(
            f"re-form guard {guard_s:g} s must be at least 0 and under half the window "
            f"({window_s / 2.0:g} s)"
        )


def _normalize_members(members: Sequence[int]) -> tuple[int, ...]:
    ids: list[int] = []
    for m in members:
        if isinstance(m, bool) or not isinstance(m, int):
            raise ScheduleError(f"robot ids must be integers, got {m!r} in {list(members)!r}")
        ids.append(m)
    if not ids:
        raise ScheduleError("a TDMA schedule needs at least one member")
    out = tuple(sorted(ids))
    dups = sorted({a for a, b in itertools.pairwise(out) if a == b})
    if dups:
        raise ScheduleError(f"duplicate robot ids {dups} in members {list(members)!r}")
    return out


class TdmaSchedule:
    """Who owns which TDMA window; immutable, pure, cheap to copy.

    ``members`` are robot ids (any order; kept sorted). ``t0_s`` anchors the window grid in team
    time. ``mode="concurrent"`` is the paper's simulation setting (§IV-C: "we choose to not model
    the UWB interference constraint"): nobody owns a window, every member may range at any time,
    and every member drives except during the buffer of periodic pseudo-windows of length ``W``.
    Keeping the buffer there means robots still stop briefly to take a range from standstill,
    as in TDMA, so the two modes differ only in interference, not in how fixes are taken.

    ``guard_s`` (default ``min(0.5, W/4)``) is the notice skew :meth:`reform` tolerates.
    Robot-specific queries (``is_moving``, ``may_range``, ``next_window``) concern current
    members; a non-member never moves or ranges, and asking for its next window raises.
    """

    __slots__ = (
        "_buffer_s",
        "_guard_s",
        "_index",
        "_limits",
        "_members",
        "_mode",
        "_overrides",
        "_prev",
        "_since",
        "_t0_s",
        "_window_s",
    )

    _members: tuple[int, ...]
    _index: dict[int, int]
    _window_s: float
    _buffer_s: float
    _t0_s: float
    _mode: Mode
    _limits: ScheduleLimits
    _guard_s: float
    # A re-formed schedule: slots >= _since follow the rotation over _members; the slots in
    # _overrides (contiguous, just before _since) have fixed owners; earlier ones ask _prev.
    _since: int | None
    _overrides: tuple[tuple[int, int | None], ...]
    _prev: TdmaSchedule | None

    def __init__(
        self,
        members: Sequence[int],
        window_s: float = DEFAULT_WINDOW_S,
        buffer_s: float = DEFAULT_BUFFER_S,
        t0_s: float = 0.0,
        mode: Mode = "tdma",
        *,
        limits: ScheduleLimits = DEFAULT_LIMITS,
        guard_s: float | None = None,
    ) -> None:
        if mode not in ("tdma", "concurrent"):
            raise ScheduleError(f"TDMA mode must be 'tdma' or 'concurrent', got {mode!r}")
        w = _finite(window_s, "TDMA window")
        b = _finite(buffer_s, "TDMA buffer")
        g = min(DEFAULT_GUARD_S, w / 4.0) if guard_s is None else _finite(guard_s, "guard")
        _check_timing(w, b, g, limits)
        ids = _normalize_members(members)
        self._init(ids, w, b, _finite(t0_s, "t0"), mode, limits, g, None, (), None)

    def _init(
        self,
        members: tuple[int, ...],
        window_s: float,
        buffer_s: float,
        t0_s: float,
        mode: Mode,
        limits: ScheduleLimits,
        guard_s: float,
        since: int | None,
        overrides: tuple[tuple[int, int | None], ...],
        prev: TdmaSchedule | None,
    ) -> None:
        put = object.__setattr__
        put(self, "_members", members)
        put(self, "_index", {m: i for i, m in enumerate(members)})
        put(self, "_window_s", window_s)
        put(self, "_buffer_s", buffer_s)
        put(self, "_t0_s", t0_s)
        put(self, "_mode", mode)
        put(self, "_limits", limits)
        put(self, "_guard_s", guard_s)
        put(self, "_since", since)
        put(self, "_overrides", overrides)
        put(self, "_prev", prev)

    def _derive(
        self,
        members: tuple[int, ...],
        since: int | None,
        overrides: tuple[tuple[int, int | None], ...],
        prev: TdmaSchedule | None,
    ) -> TdmaSchedule:
        out = object.__new__(TdmaSchedule)
        out._init(
            members,
            self._window_s,
            self._buffer_s,
            self._t0_s,
            self._mode,
            self._limits,
            self._guard_s,
            since,
            overrides,
            prev,
        )
        return out

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"TdmaSchedule is immutable; cannot set {name}")

    # -- identity -----------------------------------------------------------------------------
    def _key(self) -> tuple[object, ...]:
        prev = None if self._prev is None else self._prev._key()
        return (
            self._members,
            self._window_s,
            self._buffer_s,
            self._t0_s,
            self._mode,
            self._limits,
            self._guard_s,
            self._since,
            self._overrides,
            prev,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TdmaSchedule):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        extra = "" if self._since is None else f", re-formed from slot {self._since}"
        return (
            f"TdmaSchedule(members={list(self._members)}, window_s={self._window_s:g}, "
            f"buffer_s={self._buffer_s:g}, t0_s={self._t0_s:g}, mode={self._mode!r}{extra})"
        )

    # -- parameters ---------------------------------------------------------------------------
    @property
    def members(self) -> tuple[int, ...]:
        return self._members

    @property
    def window_s(self) -> float:
        return self._window_s

    @property
    def buffer_s(self) -> float:
        return self._buffer_s

    @property
    def t0_s(self) -> float:
        return self._t0_s

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def limits(self) -> ScheduleLimits:
        return self._limits

    @property
    def guard_s(self) -> float:
        return self._guard_s

    @property
    def cycle_s(self) -> float:
        """Time for every member to have one window (one window in concurrent mode)."""
        n = 1 if self._mode == "concurrent" else len(self._members)
        return n * self._window_s

    def is_member(self, robot: int) -> bool:
        return robot in self._index

    # -- the window grid ----------------------------------------------------------------------
    def _start(self, k: int) -> float:
        return self._t0_s + k * self._window_s

    def slot_index(self, t_s: float) -> int:
        """Index ``k`` of the window containing ``t_s`` (start inclusive, end exclusive)."""
        t = _finite(t_s, "time")
        k = math.floor((t - self._t0_s) / self._window_s)
        # The division can land one ulp on the wrong side of a boundary; the grid is defined
        # by _start(), so settle against it.
        if self._start(k + 1) <= t:
            k += 1
        elif self._start(k) > t:
            k -= 1
        return k

    def slot(self, k: int) -> Slot:
        """Window ``k`` of the grid with its owner."""
        end = self._start(k + 1)
        return Slot(self._owner_of_slot(k), self._start(k), end, end - self._buffer_s, k)

    def slot_at(self, t_s: float) -> Slot:
        return self.slot(self.slot_index(t_s))

    def slots(self, t_from_s: float, t_to_s: float) -> Iterator[Slot]:
        """Every window overlapping ``[t_from_s, t_to_s)``, in order."""
        k = self.slot_index(t_from_s)
        t_to = _finite(t_to_s, "time")
        while self._start(k) < t_to:
            yield self.slot(k)
            k += 1

    # -- ownership ----------------------------------------------------------------------------
    def _rotation(self, k: int) -> int:
        return self._members[k % len(self._members)]

    def _owner_of_slot(self, k: int) -> int | None:
        if self._mode == "concurrent":
            return None
        if self._since is None or k >= self._since:
            return self._rotation(k)
        for kk, owner in self._overrides:
            if kk == k:
                return owner
        if self._prev is not None:
            return self._prev._owner_of_slot(k)
        return self._rotation(k)

    def _rotation_next(self, robot: int, k: int) -> int:
        n = len(self._members)
        return k + (self._index[robot] - k) % n

    def _next_slot_of(self, robot: int, k: int) -> int | None:
        """Smallest slot ``>= k`` owned by ``robot``, or None if it owns none."""
        if self._since is None or k >= self._since:
            return self._rotation_next(robot, k) if robot in self._index else None
        first = self._overrides[0][0] if self._overrides else self._since
        if k < first:
            kk = (
                self._prev._next_slot_of(robot, k)
                if self._prev is not None
                else (self._rotation_next(robot, k) if robot in self._index else None)
            )
            if kk is not None and kk < first:
                return kk
            k = first
        for kk, owner in self._overrides:
            if kk >= k and owner == robot:
                return kk
        return self._next_slot_of(robot, self._since)

    def owner_at(self, t_s: float) -> int | None:
        """The robot that may drive and range at ``t_s``; None in concurrent mode (everyone)."""
        return self._owner_of_slot(self.slot_index(t_s))

    def is_moving(self, robot: int, t_s: float) -> bool:
        """Whether ``robot`` may drive at ``t_s``: in its own window and not in the buffer."""
        if robot not in self._index:
            return False
        k = self.slot_index(t_s)
        if self._mode == "tdma" and self._owner_of_slot(k) != robot:
            return False
        return t_s < self._start(k + 1) - self._buffer_s

    def may_range(self, robot: int, t_s: float) -> bool:
        """Whether ``robot`` may range at ``t_s``: in its own window, buffer included."""
        if robot not in self._index:
            return False
        if self._mode == "concurrent":
            _finite(t_s, "time")
            return True
        return self.owner_at(t_s) == robot

    def next_window(self, robot: int, t_s: float) -> tuple[float, float]:
        """``(start_s, end_s)`` of the window of ``robot`` containing ``t_s``, else the next one.

        In concurrent mode, the pseudo-window containing ``t_s``.
        """
        if robot not in self._index:
            raise ScheduleError(
                f"robot {robot} is not a member of the TDMA schedule {list(self._members)}"
            )
        k = self.slot_index(t_s)
        if self._mode == "tdma":
            kk = self._next_slot_of(robot, k)
            if kk is None:  # pragma: no cover - members always own a rotation slot
                raise ScheduleError(f"robot {robot} owns no TDMA window after t={t_s:g} s")
            k = kk
        return self._start(k), self._start(k + 1)

    def time_until_window(self, robot: int, t_s: float) -> float:
        """Seconds from ``t_s`` until ``robot`` may range; 0 inside its window."""
        start, _ = self.next_window(robot, t_s)
        return max(0.0, start - t_s)

    # -- membership changes -------------------------------------------------------------------
    def _pruned(self) -> TdmaSchedule:
        if self._prev is None:
            return self
        return self._derive(self._members, self._since, self._overrides, None)

    def reform(self, members: Sequence[int], t_change_s: float) -> TdmaSchedule:
        """The schedule after the membership changes to ``members``, noticed at ``t_change_s``.

        Pass the local team time at which this robot noticed the change. The result depends
        only on (this schedule, ``members``, the zone ``t_change_s`` falls in), so robots that
        notice the same change close together agree without exchanging a message:

        1. The window grid does not move. From the slot after the change on, windows follow
           the rotation over the new members, ``members[k mod N]`` with the same grid index
           ``k``; this part depends on nothing but the membership, so every robot converges
           on it whenever it notices.
        2. The slot in progress is kept by its owner if that owner is still a member; if the
           owner left (died), the rest of its slot goes at once to the new rotation's owner of
           that slot: a dead robot's slot ends early and no slot is wasted on it.
        3. A change noticed within ``guard_s`` of a boundary is ambiguous: robots on the other
           side of it decided differently about the slot starting there. That slot goes to the
           robot that owns it under both the old and the new rotation, else (old owner alive
           and different from the new one) to nobody, so the two cannot move at once.

        Guarantee (tested): if every robot notices within ``guard_s`` of every other, no two
        robots ever believe they own the same instant, whichever side of a boundary each one
        noticed on; robots that notice in the same zone (the same slot at least ``guard_s``
        from its ends, or the same ``±guard_s`` band around one boundary) compute equal
        schedules; and no slot from the notice on is given to a non-member. Set ``guard_s``
        to the skew with which robots notice a change, each on its own clock, so clock offsets
        between robots count too (Zenoh liveliness reports a silent loss up to lease/4 apart
        on different links; a killed process within milliseconds).

        A joining robot should build ``TdmaSchedule(old_members, ...).reform(members, t)``
        rather than a fresh schedule, so it takes part in the same transition.
        """
        new_members = _normalize_members(members)
        t = _finite(t_change_s, "change time")
        if new_members == self._members:
            return self
        if self._mode == "concurrent":
            return self._derive(new_members, None, (), None)

        new_set = frozenset(new_members)
        n_new = len(new_members)

        def rotation(k: int) -> int:
            return new_members[k % n_new]

        def keep(k: int) -> int:
            old = self._owner_of_slot(k)
            return old if old is not None and old in new_set else rotation(k)

        def both(k: int) -> int | None:
            old = self._owner_of_slot(k)
            new = rotation(k)
            return new if old is None or old not in new_set or old == new else None

        k = self.slot_index(t)
        if t - self._start(k) <= self._guard_s:
            ambiguous: int | None = k
        elif self._start(k + 1) - t <= self._guard_s:
            ambiguous = k + 1
        else:
            ambiguous = None
        if ambiguous is None:
            overrides: tuple[tuple[int, int | None], ...] = ((k, keep(k)),)
            since = k + 1
        else:
            overrides = ((ambiguous - 1, keep(ambiguous - 1)), (ambiguous, both(ambiguous)))
            since = ambiguous + 1
        out = self._derive(new_members, since, overrides, self._pruned())
        log.info(
            "TDMA re-formed at t=%.3f s: members %s -> %s; slots %s; rotation from slot %d",
            t,
            list(self._members),
            list(new_members),
            list(overrides),
            since,
        )
        return out


class TdmaSettings(BaseModel):
    """TDMA settings as they appear in a config file; ``schedule(members)`` builds one."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Mode = "tdma"
    window_s: float = Field(default=DEFAULT_WINDOW_S, allow_inf_nan=False)
    buffer_s: float = Field(default=DEFAULT_BUFFER_S, allow_inf_nan=False)
    t0_s: float = Field(default=0.0, allow_inf_nan=False)
    guard_s: float | None = Field(default=None, allow_inf_nan=False)
    limits: ScheduleLimits = Field(default_factory=ScheduleLimits)

    @model_validator(mode="after")
    def _paper_bounds(self) -> TdmaSettings:
        g = min(DEFAULT_GUARD_S, self.window_s / 4.0) if self.guard_s is None else self.guard_s
        _check_timing(self.window_s, self.buffer_s, g, self.limits)
        return self

    def schedule(self, members: Sequence[int]) -> TdmaSchedule:
        return TdmaSchedule(
            members,
            self.window_s,
            self.buffer_s,
            self.t0_s,
            self.mode,
            limits=self.limits,
            guard_s=self.guard_s,
        )


# ---------------------------------------------------------------------------------------------
# Clocks
# ---------------------------------------------------------------------------------------------


def _wait_target(t_s: float) -> float:
    t = float(t_s)
    if math.isnan(t) or t == -math.inf:
        raise ValueError(f"cannot wait until t={t_s!r}: need a finite time or +inf")
    return t


async def _forever() -> None:
    await asyncio.get_running_loop().create_future()


class Clock(abc.ABC):
    """Team time and every wait in teamd.

    ``now()`` is seconds since the team epoch. ``speedup`` is team seconds per real second;
    ``real_s`` converts a team-time duration into real seconds for ``asyncio.timeout``. Prefer
    :meth:`wait_for`, which measures the deadline on this clock.
    """

    speedup: float = 1.0

    @abc.abstractmethod
    def now(self) -> float:
        """Team time in seconds."""

    @abc.abstractmethod
    async def sleep_until(self, t_s: float) -> None:
        """Return once ``now() >= t_s`` (``+inf``: never). Always yields to the loop once."""

    async def sleep(self, dt_s: float) -> None:
        dt = float(dt_s)
        if math.isnan(dt):
            raise ValueError("cannot sleep for NaN seconds")
        await self.sleep_until(self.now() + max(dt, 0.0))

    def real_s(self, dt_s: float) -> float:
        return dt_s / self.speedup

    async def wait_for(self, aw: Awaitable[T], timeout_s: float) -> T:
        """Await ``aw`` for at most ``timeout_s`` team seconds; TimeoutError after that."""
        work: asyncio.Future[T] = asyncio.ensure_future(aw)
        timer = asyncio.ensure_future(self.sleep(timeout_s))
        try:
            await asyncio.wait((work, timer), return_when=asyncio.FIRST_COMPLETED)
        finally:
            for fut in (work, timer):
                fut.cancel()
            await asyncio.wait((work, timer))
        if work.done() and not work.cancelled():
            return work.result()
        if timer.done() and not timer.cancelled():
            timer.result()  # a bad timeout raises here
        raise TimeoutError(f"no result within {timeout_s:g} s of team time")


class _RealTimeClock(Clock):
    """A clock driven by real time: waits are asyncio sleeps, re-checked against ``now()``."""

    async def sleep_until(self, t_s: float) -> None:
        t = _wait_target(t_s)
        if t == math.inf:
            await _forever()
        await asyncio.sleep(0)
        # now() may run slightly slower than the loop's clock (slewing), so a wake-up can come
        # a hair early: go back to sleep for the rest.
        while True:
            remaining = t - self.now()
            if remaining <= 0.0:
                return
            await asyncio.sleep(self.real_s(remaining))


class RealClock(_RealTimeClock):
    """Team time for robots: wall-clock time minus the team epoch, measured by monotonic.

    At construction the clock reads ``wall()`` once; after that, team time advances with
    ``mono()``, so a wall-clock step (NTP catching up, an operator setting the date) does not
    move it. ``epoch_unix_s`` is the team's shared epoch (None: 0, team time is Unix time).

    :meth:`resync` re-reads the wall clock and slews team time toward it at no more than
    ``max_slew`` seconds per second (500 ppm, the rate ntpd slews at), so team time stays
    continuous and increasing and waits stay valid; :meth:`step_to_wall` jumps at once (use it
    only before the mission, e.g. after the first NTP sync on a Pi without a real-time clock).
    """

    def __init__(
        self,
        epoch_unix_s: float | None = None,
        *,
        wall: Callable[[], float] = time.time,
        mono: Callable[[], float] = time.monotonic,
        max_slew: float = 500e-6,
        warn_error_s: float = 1.0,
    ) -> None:
        epoch = 0.0 if epoch_unix_s is None else float(epoch_unix_s)
        if not math.isfinite(epoch):
            raise ConfigError(f"team epoch must be a finite Unix time, got {epoch_unix_s!r}")
        if not 0.0 <= max_slew < 1.0:
            raise ConfigError(f"max_slew must be in [0, 1) seconds per second, got {max_slew!r}")
        self.speedup = 1.0
        self.epoch_unix_s = epoch
        self.max_slew = float(max_slew)
        self.warn_error_s = float(warn_error_s)
        self.resyncs = 0
        self._wall = wall
        self._mono = mono
        self._m_ref = mono()
        self._t_ref = wall() - epoch
        self._pending_s = 0.0  # correction measured at _m_ref, applied gradually

    def _applied(self, dm: float) -> float:
        step = min(abs(self._pending_s), self.max_slew * dm)
        return math.copysign(step, self._pending_s)

    def _team_at(self, m: float) -> float:
        dm = max(0.0, m - self._m_ref)
        return self._t_ref + dm + self._applied(dm)

    def now(self) -> float:
        return self._team_at(self._mono())

    @property
    def slew_remaining_s(self) -> float:
        """The part of the last measured wall-clock error not yet slewed away."""
        dm = max(0.0, self._mono() - self._m_ref)
        return self._pending_s - self._applied(dm)

    def resync(self) -> float:
        """Measure ``wall - epoch - now()`` and start slewing it away; returns that error."""
        m = self._mono()
        t = self._team_at(m)
        err = (self._wall() - self.epoch_unix_s) - t
        self._m_ref, self._t_ref, self._pending_s = m, t, err
        self.resyncs += 1
        if abs(err) > self.warn_error_s:
            eta = abs(err) / self.max_slew if self.max_slew > 0 else math.inf
            log.warning(
                "wall clock is %+.3f s from team time; slewing at %g s/s (%.0f s to converge)",
                err,
                self.max_slew,
                eta,
            )
        return err

    def step_to_wall(self) -> float:
        """Jump team time to ``wall - epoch`` at once; returns the step. Not during a mission."""
        m = self._mono()
        t = self._team_at(m)
        target = self._wall() - self.epoch_unix_s
        self._m_ref, self._t_ref, self._pending_s = m, target, 0.0
        log.warning("team time stepped by %+.3f s to the wall clock", target - t)
        return target - t


class ScaledClock(_RealTimeClock):
    """Simulated team time running ``speedup`` times faster than real time.

    The same agent code runs unchanged; waits shrink by ``speedup``. Asyncio timers have
    about 1 ms of granularity, so at ``speedup`` k a wait may end up to about k ms of team
    time late (never early).
    """

    def __init__(
        self,
        speedup: float,
        start_s: float = 0.0,
        *,
        mono: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(speedup) and speedup > 0.0):
            raise ConfigError(f"clock speedup must be a positive finite number, got {speedup!r}")
        if not math.isfinite(start_s):
            raise ConfigError(f"clock start must be finite, got {start_s!r}")
        self.speedup = float(speedup)
        self._start_s = float(start_s)
        self._mono = mono
        self._m0 = mono()

    def now(self) -> float:
        return self._start_s + (self._mono() - self._m0) * self.speedup


class ManualClock(Clock):
    """Team time that moves only when told: for tests and stepped simulation.

    ``await advance(dt_s)`` / ``await set(t_s)`` walk through the due wake-ups in time order
    (ties in the order the sleeps began): at each, ``now()`` reads the wake-up time, the
    sleepers are woken, and the loop runs until each of them has resumed, plus
    ``settle_rounds`` more loop passes so that work they hand to other tasks happens before
    time moves on. A sleeper that sleeps again within the step is woken within the same call.
    One task should drive the clock. ``speedup`` is nominal (for ``real_s``, so that
    ``asyncio.timeout`` guards keep a real-time meaning).
    """

    def __init__(self, start_s: float = 0.0, *, speedup: float = 1.0, settle_rounds: int = 10):
        if not math.isfinite(start_s):
            raise ConfigError(f"clock start must be finite, got {start_s!r}")
        if not (math.isfinite(speedup) and speedup > 0.0):
            raise ConfigError(f"clock speedup must be a positive finite number, got {speedup!r}")
        self.speedup = float(speedup)
        self._t = float(start_s)
        self._settle_rounds = max(0, int(settle_rounds))
        self._heap: list[tuple[float, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()
        self._live = 0
        self._unresumed: dict[int, None] = {}
        self._sleepers_changed: asyncio.Event | None = None

    def now(self) -> float:
        return self._t

    @property
    def sleepers(self) -> int:
        """How many tasks are waiting on this clock now."""
        return self._live

    @property
    def next_wakeup_s(self) -> float | None:
        """The earliest pending wake-up time, if any."""
        live = [t for t, _, fut in self._heap if not fut.done()]
        return min(live) if live else None

    def _announce(self) -> None:
        ev = self._sleepers_changed
        if ev is not None:
            self._sleepers_changed = None
            ev.set()

    async def wait_sleepers(self, n: int) -> None:
        """Return once at least ``n`` tasks sleep on this clock (wrap in a timeout)."""
        while self._live < n:
            if self._sleepers_changed is None:
                self._sleepers_changed = asyncio.Event()
            await self._sleepers_changed.wait()

    async def sleep_until(self, t_s: float) -> None:
        t = _wait_target(t_s)
        if t <= self._t:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        seq = next(self._seq)
        heapq.heappush(self._heap, (t, seq, fut))
        self._live += 1
        self._announce()
        try:
            await fut
        finally:
            self._live -= 1
            self._unresumed.pop(seq, None)
            fut.cancel()  # no-op once woken; marks an abandoned heap entry
            self._announce()

    async def _settle(self) -> None:
        # Bounded: a woken task that never resumes (cancelled meanwhile) must not hang us.
        for _ in range(10_000):
            if not self._unresumed:
                break
            await asyncio.sleep(0)
        for _ in range(self._settle_rounds):
            await asyncio.sleep(0)

    async def _run_to(self, target_s: float) -> None:
        while self._heap and self._heap[0][0] <= target_s:
            t_wake = self._heap[0][0]
            self._t = max(self._t, t_wake)
            while self._heap and self._heap[0][0] <= t_wake:
                _, seq, fut = heapq.heappop(self._heap)
                if not fut.done():
                    fut.set_result(None)
                    self._unresumed[seq] = None
            await self._settle()
        self._t = max(self._t, target_s)
        await asyncio.sleep(0)

    async def advance(self, dt_s: float) -> None:
        """Move team time forward by ``dt_s >= 0``, waking sleepers in order."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"can only advance by a finite dt >= 0, got {dt_s!r}")
        await self._run_to(self._t + dt_s)

    async def set(self, t_s: float) -> None:
        """Move team time forward to ``t_s`` (not backward), waking sleepers in order."""
        if not (math.isfinite(t_s) and t_s >= self._t):
            raise ValueError(f"can only set the time forward (now {self._t:g}), got {t_s!r}")
        await self._run_to(t_s)


# ---------------------------------------------------------------------------------------------
# Waits on a schedule
# ---------------------------------------------------------------------------------------------

_Target = Literal["start", "buffer", "end"]


class TdmaTimer:
    """Async waits on the windows of one robot, measured on a :class:`Clock`.

    ``schedule_provider`` is a schedule, or a callable returning the current one (the agent's
    attribute after ``reform``). Every wait concerns the robot's window that contains the
    time of the call, or else its next window, under the latest schedule: a wait re-reads
    the provider at every slot boundary and at once after :meth:`notify_schedule_changed`.
    """

    def __init__(
        self,
        schedule_provider: Callable[[], TdmaSchedule] | TdmaSchedule,
        clock: Clock,
        robot_id: int,
    ) -> None:
        if isinstance(schedule_provider, TdmaSchedule):
            fixed = schedule_provider
            self._provider: Callable[[], TdmaSchedule] = lambda: fixed
        else:
            self._provider = schedule_provider
        self.clock = clock
        self.robot_id = robot_id
        self._changed: asyncio.Future[None] | None = None

    @property
    def schedule(self) -> TdmaSchedule:
        return self._provider()

    def slot(self) -> Slot:
        return self.schedule.slot_at(self.clock.now())

    def is_moving(self) -> bool:
        return self.schedule.is_moving(self.robot_id, self.clock.now())

    def may_range(self) -> bool:
        return self.schedule.may_range(self.robot_id, self.clock.now())

    def time_until_window(self) -> float:
        return self.schedule.time_until_window(self.robot_id, self.clock.now())

    def notify_schedule_changed(self) -> None:
        """Wake the waits so they re-read the provider (call after a reform)."""
        changed, self._changed = self._changed, None
        if changed is not None and not changed.done():
            changed.set_result(None)

    async def wait_window(self) -> Slot:
        """Until the robot's window opens (at once if inside it, buffer included)."""
        return await self._wait("start")

    async def wait_buffer(self) -> Slot:
        """Until the buffer of the robot's current or next window begins: stop driving."""
        return await self._wait("buffer")

    async def wait_window_end(self) -> Slot:
        """Until the robot's current or next window ends: stop ranging."""
        return await self._wait("end")

    async def _wait(self, which: _Target) -> Slot:
        t_call = self.clock.now()
        while True:
            sched = self._provider()
            if self._changed is None:
                self._changed = asyncio.get_running_loop().create_future()
            changed = self._changed
            start, _ = sched.next_window(self.robot_id, t_call)
            slot = sched.slot_at(start)
            target = {"start": slot.start_s, "buffer": slot.buffer_start_s, "end": slot.end_s}
            now = self.clock.now()
            if now >= target[which]:
                return slot
            # Owners change only at slot boundaries (or on notify): re-read the schedule there.
            wake = min(target[which], sched.slot_at(now).end_s)
            await self._sleep_or_changed(wake, changed)

    async def _sleep_or_changed(self, t_s: float, changed: asyncio.Future[None]) -> None:
        if changed.done():
            return
        sleeper = asyncio.ensure_future(self.clock.sleep_until(t_s))
        try:
            await asyncio.wait((sleeper, changed), return_when=asyncio.FIRST_COMPLETED)
        finally:
            if not sleeper.done():
                sleeper.cancel()
                await asyncio.wait((sleeper,))
        if not sleeper.cancelled():
            sleeper.result()
