"""LDS-01 / LDS-02 parser and assembler cost: is a Raspberry Pi's core safe at sensor rate?

Run: .venv/bin/python benchmarks/bench_lds.py [--revs N] [--repeat R]

Prints, per model, the median over R runs of: parser throughput (MB/s and packets/s), the
cost of parsing + assembling one revolution, and the share of one core that costs at the
sensor's real rate (LDS-01 300 rpm: 12.6 kB/s; LDS-02 2300 samples/s: 9.0 kB/s).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from teamd.io.lds import Lds01Assembler, Lds01Parser, Lds02Assembler, Lds02Parser
from teamd.sim.emu_lds import Lds01Emulator, Lds02Emulator


def scene(angles_rad: np.ndarray) -> np.ndarray:  # type: ignore[type-arg]
    return 1.0 + 0.5 * np.sin(3.0 * angles_rad)


def timed(fn: Callable[[], int], repeat: int) -> tuple[float, int]:
    runs = []
    count = 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        count = fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), count


def bench(
    name: str,
    stream: bytes,
    make: Callable[[], tuple],
    revs: int,
    repeat: int,
    rate_bps: float,
    chunk: int,
) -> None:  # type: ignore[type-arg]
    def parse_only() -> int:
        parser, _ = make()
        n = 0
        for i in range(0, len(stream), chunk):
            n += len(parser.feed(stream[i : i + chunk]))
        return n

    def parse_and_assemble() -> int:
        parser, assembler = make()
        scans = 0
        t = 0.0
        for i in range(0, len(stream), chunk):
            for p in parser.feed(stream[i : i + chunk]):
                t += 0.001
                scans += assembler.add(p, t) is not None
        return scans

    t_parse, packets = timed(parse_only, repeat)
    t_all, scans = timed(parse_and_assemble, repeat)
    mb_s = len(stream) / t_parse / 1e6
    per_rev_ms = t_all / max(scans, 1) * 1e3
    core_share = rate_bps * (t_all / len(stream)) * 100
    print(
        f"{name}: {len(stream)} B, {packets} packets, {scans} scans in {chunk}-byte reads\n"
        f"  parse only:        {t_parse * 1e3:8.2f} ms  = {mb_s:6.2f} MB/s, "
        f"{packets / t_parse:9.0f} packets/s\n"
        f"  parse + assemble:  {t_all * 1e3:8.2f} ms  = {per_rev_ms:6.3f} ms per revolution\n"
        f"  at sensor rate ({rate_bps / 1000:.1f} kB/s): {core_share:5.2f} % of one core"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--revs", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--chunk", type=int, default=4096, help="bytes per read")
    args = ap.parse_args()

    emu1 = Lds01Emulator(scene)
    s1 = b"".join(emu1._packet(i) for i in range(60 * args.revs + 1))
    bench(
        "LDS-01",
        s1,
        lambda: (Lds01Parser(), Lds01Assembler()),
        args.revs,
        args.repeat,
        300 / 60 * 60 * 42,
        args.chunk,
    )
    emu2 = Lds02Emulator(scene)
    n2 = round(args.revs * 2300 * 360 / 2152 / 12)
    s2 = b"".join(emu2._packet(i) for i in range(n2))
    for bins in (360, None):
        bench(
            f"LDS-02 (bins={bins})",
            s2,
            lambda bins=bins: (Lds02Parser(), Lds02Assembler(bins=bins)),
            args.revs,
            args.repeat,
            2300 / 12 * 47,
            args.chunk,
        )


if __name__ == "__main__":
    main()
