"""Serial driver figures: parser throughput, pty round trips, UWBRange timing, heartbeat gaps.

Run: ``.venv/bin/python benchmarks/bench_serial.py``. Everything runs against the pty emulators
in one process (driver and emulator share the event loop), so the round-trip figures include
both sides' Python overhead and are an upper bound on the driver's own cost.
"""

from __future__ import annotations

import asyncio
import statistics
import time

from teamd.io.opencr import DxlParser, OpenCR, OpenCRSettings, crc16, encode_status
from teamd.io.pozyx import Pozyx, PozyxReplyParser
from teamd.sim.emu_opencr import OpenCREmulator
from teamd.sim.emu_pozyx import PozyxEmulator


def _median_rate(fn: object, n_items: int, repeats: int = 7) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append(time.perf_counter() - t0)
    return n_items / statistics.median(times)


def bench_parsers() -> None:
    block = bytes(range(172))  # no FF FF FD: the common case
    packet = encode_status(200, 0, block)
    stream = packet * 2000
    rate = _median_rate(lambda: DxlParser().feed(stream), 2000)
    print(
        f"DxlParser: {rate:,.0f} status packets/s of {len(packet)} bytes "
        f"({rate * len(packet) / 1e6:.2f} MB/s)"
    )
    chunks = [stream[i : i + 64] for i in range(0, len(stream), 64)]

    def chunked() -> None:
        p = DxlParser()
        for c in chunks:
            p.feed(c)

    rate = _median_rate(chunked, 2000)
    print(f"DxlParser, 64-byte chunks: {rate:,.0f} packets/s")
    rate = _median_rate(lambda: [crc16(block) for _ in range(2000)], 2000)
    print(f"crc16 over 172 bytes: {1e6 / rate:.1f} us")
    lines = (b"D,01" + bytes(10).hex().encode() + b"\r\n") * 5000
    rate = _median_rate(lambda: PozyxReplyParser().feed(lines), 5000)
    print(f"PozyxReplyParser: {rate:,.0f} reply lines/s")


def _pct(xs: list[float], q: float) -> float:
    return sorted(xs)[min(len(xs) - 1, int(q * len(xs)))]


async def bench_opencr() -> None:
    async with OpenCREmulator() as emu, OpenCR(emu.port, OpenCRSettings()) as base:
        lat = []
        for _ in range(300):
            t0 = time.perf_counter()
            await base.read_register(10, 172)
            lat.append(time.perf_counter() - t0)
        print(
            f"OpenCR READ 172 B round trip over pty: median {1e3 * statistics.median(lat):.2f} ms, "
            f"p95 {1e3 * _pct(lat, 0.95):.2f} ms (n=300)"
        )
        t0 = time.perf_counter()
        n = 0
        while time.perf_counter() - t0 < 3.0:
            jobs = [base.read_register(10, 172) for _ in range(300)]
            jobs += [base.set_velocity(0.05, 0.0) for _ in range(100)]
            await asyncio.gather(*jobs)
            n += len(jobs)
        print(
            f"OpenCR flood: {n / (time.perf_counter() - t0):,.0f} transactions/s for 3 s; "
            f"max heartbeat gap {1e3 * emu.max_heartbeat_gap_s:.0f} ms (watchdog 500 ms), "
            f"watchdog trips {emu.watchdog_trips}"
        )


async def bench_pozyx() -> None:
    async with (
        PozyxEmulator(range_to=lambda _p: 2.5, ranging_hz=1e6, airtime_s=0.0) as fast,
        Pozyx(fast.port) as radio,
    ):
        lat = []
        for _ in range(200):
            t0 = time.perf_counter()
            await radio.range_once(0x6002)
            lat.append(time.perf_counter() - t0)
        print(
            "Pozyx one range sample, protocol overhead only: "
            f"median {1e3 * statistics.median(lat):.2f} ms, "
            f"p95 {1e3 * _pct(lat, 0.95):.2f} ms (n=200)"
        )
    async with (
        PozyxEmulator(range_to=lambda p: 2.5 if p != 0x6009 else None) as emu,
        Pozyx(emu.port) as radio,
    ):
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            await radio.range(0x6002, samples=10)
            times.append(time.perf_counter() - t0)
        print(
            f"UWBRange, 10 samples at a 20 Hz radio: median {statistics.median(times):.3f} s "
            f"(paper: 0.5 s)"
        )
        t0 = time.perf_counter()
        await radio.range_many([0x6002, 0x6003, 0x6009], samples=10)
        print(
            f"UWBRange to 3 neighbours, one out of reach: {time.perf_counter() - t0:.3f} s "
            f"(the missing one gives up after 3 failures)"
        )


def main() -> None:
    bench_parsers()
    asyncio.run(bench_opencr())
    asyncio.run(bench_pozyx())


if __name__ == "__main__":
    main()
