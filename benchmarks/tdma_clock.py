"""Figures for teamd.tdma_clock: query cost, re-form cost, and wake-up lateness of the clocks.

Run: .venv/bin/python benchmarks/tdma_clock.py
"""

from __future__ import annotations

import asyncio
import random
import statistics
import timeit
from collections.abc import Callable

from teamd.tdma_clock import ManualClock, RealClock, ScaledClock, TdmaSchedule, TdmaTimer


def per_call_ns(fn: Callable[[], object], number: int = 20_000, repeat: int = 7) -> float:
    """Median over ``repeat`` runs of the time per call, in ns."""
    runs = timeit.repeat(fn, number=number, repeat=repeat)
    return statistics.median(runs) / number * 1e9


def bench_queries() -> None:
    fresh = TdmaSchedule(list(range(8)))
    reformed = fresh.reform([0, 1, 2, 4, 5, 6, 7], 12.3).reform([0, 1, 4, 5, 6, 7], 29.8)
    t = 1_700_000_123.456  # Unix-time magnitudes: team time with the default epoch
    print("schedule queries (median ns per call, 7 x 20000 calls)")
    for name, s in (("fresh, 8 robots", fresh), ("re-formed twice", reformed)):
        print(f"  {name}:")
        print(f"    owner_at        {per_call_ns(lambda s=s: s.owner_at(t)):8.0f}")
        print(f"    slot_at         {per_call_ns(lambda s=s: s.slot_at(t)):8.0f}")
        print(f"    is_moving       {per_call_ns(lambda s=s: s.is_moving(5, t)):8.0f}")
        print(f"    next_window     {per_call_ns(lambda s=s: s.next_window(5, t)):8.0f}")
        tc = 20.0  # inside the transition, where the history is consulted
        print(f"    next_window@tr  {per_call_ns(lambda s=s, tc=tc: s.next_window(5, tc)):8.0f}")
    ns = per_call_ns(lambda: fresh.reform([0, 1, 2, 3, 5, 6, 7], 1234.5), number=5_000)
    print(f"  reform (8 -> 7 robots): {ns / 1000:.1f} us")


async def lateness(clock: RealClock | ScaledClock, n: int, lo_s: float, hi_s: float) -> list[float]:
    rng = random.Random(1)
    late: list[float] = []
    for _ in range(n):
        target = clock.now() + rng.uniform(lo_s, hi_s)
        await clock.sleep_until(target)
        late.append(clock.now() - target)
    return late


def summary(values: list[float], scale: float, unit: str) -> str:
    v = sorted(x * scale for x in values)
    p99 = v[min(len(v) - 1, int(0.99 * len(v)))]
    return f"median {statistics.median(v):.3f} {unit}, p99 {p99:.3f} {unit}, max {v[-1]:.3f} {unit}"


async def bench_clocks() -> None:
    print("wake-up lateness (sleep_until, random targets; never early by construction)")
    late = await lateness(RealClock(), 200, 0.001, 0.020)
    print(f"  RealClock, 200 waits of 1-20 ms:            {summary(late, 1e3, 'ms')}")
    for k in (10.0, 100.0):
        clock = ScaledClock(k)
        late = await lateness(clock, 200, 0.001 * k, 0.020 * k)  # 1-20 ms real
        print(
            f"  ScaledClock x{k:<4g} 200 waits (team s):      "
            f"{summary(late, 1.0, 's')} of team time"
        )


async def bench_manual() -> None:
    clock = ManualClock()
    n = 2000

    async def sleeper(i: int) -> None:
        await clock.sleep(1.0 + (i % 100) * 0.01)

    loop = asyncio.get_running_loop()
    async with asyncio.TaskGroup() as tg:
        for i in range(n):
            tg.create_task(sleeper(i))
        await clock.wait_sleepers(n)
        t0 = loop.time()
        await clock.advance(10.0)
        dt = loop.time() - t0
    print(f"ManualClock: advance waking {n} sleepers at 100 distinct times: {dt * 1e3:.1f} ms")

    timer = TdmaTimer(TdmaSchedule([1, 2, 3, 4]), clock, 3)
    t0 = loop.time()
    windows = 0
    while windows < 200:
        task = asyncio.create_task(timer.wait_window_end())
        await clock.wait_sleepers(1)
        await clock.advance(20.0)
        await task
        windows += 1
    dt = loop.time() - t0
    print(f"TdmaTimer on ManualClock: {dt / windows * 1e6:.0f} us of real time per window wait")


def main() -> None:
    bench_queries()
    asyncio.run(bench_clocks())
    asyncio.run(bench_manual())


if __name__ == "__main__":
    main()
