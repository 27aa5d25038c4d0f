"""Failover of the router mesh when a relay dies (SIGKILL) or freezes (SIGSTOP).

    .venv/bin/python benchmarks/bench_mesh_failover.py

Diamond on loopback, every node a router in its own process except the sink::

    A (publisher, no listener) --- R1 --- S (sink, no listener)
                               \\-- R2 --/

A publishes 100 poses/s (Congestion.DROP, the pose QoS). Link-state weights in A's and S's Zenoh
config (``routing.router.linkstate.transport_weights``, passed through
``MeshSettings.zenoh_config_file``) put the path on R1, so the relay that fails is the one in
use. SIGKILL closes R1's sockets at once; SIGSTOP freezes it with its sockets open (the closest
loopback stand-in for a robot driving out of radio range), so only the link lease detects it.
Printed: the outage (longest gap between arrivals at S around the event), messages lost, and
duplicates.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from teamd.mesh import Congestion, Mesh, MeshSettings, Overflow, free_tcp_port
from teamd.wire import Keys, PoseMsg, decode, encode

KEYS = Keys("failover")
COV = (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-3)
RATE_HZ = 100.0
R1_ZID, R2_ZID = "a1a1a1a1", "b2b2b2b2"


def settings(
    listen: int | None, connect: list[int], lease_ms: int, config: Path | None
) -> MeshSettings:
    return MeshSettings(
        mode="router",
        listen=() if listen is None else (f"tcp/127.0.0.1:{listen}",),
        connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect),
        lease_ms=lease_ms,
        zenoh_config_file=config,
    )


def write_config(directory: Path, name: str, body: str) -> Path:
    path = directory / f"{name}.json5"
    path.write_text(body)
    return path


PREFER_R1 = f"""{{ // route A <-> S through R1: R2 is the expensive way round
  routing: {{ router: {{ linkstate: {{ transport_weights: [
    {{ dst_zid: "{R1_ZID}", weight: 1 }},
    {{ dst_zid: "{R2_ZID}", weight: 1000 }},
  ] }} }} }},
}}"""


async def router_main(listen: int, lease_ms: int, zid: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = write_config(Path(tmp), "r", f'{{ id: "{zid}" }}')
        async with Mesh(settings(listen, [], lease_ms, cfg)):
            await asyncio.to_thread(sys.stdin.read)


async def publisher_main(r1: int, r2: int, lease_ms: int, config: str) -> None:
    async with Mesh(settings(None, [r1, r2], lease_ms, Path(config))) as mesh:
        pub = mesh.publisher(KEYS.pose(1), congestion=Congestion.DROP, express=True)
        await pub.wait_matching(10.0)
        start = time.monotonic()
        seq = 0
        while True:
            await asyncio.sleep(max(0.0, start + seq / RATE_HZ - time.monotonic()))
            msg = PoseMsg(
                robot=1, t=time.monotonic(), seq=seq, x=0.0, y=0.0, theta=0.0, cov=COV,
                source="fix", n_anchors=3,
            )  # fmt: skip
            pub.put(encode(msg))
            seq += 1


async def scenario(sig: signal.Signals, lease_ms: int, victim: str) -> dict[str, float]:
    r1, r2 = free_tcp_port(), free_tcp_port()
    exe = [sys.executable, __file__]
    with tempfile.TemporaryDirectory() as tmp:
        prefer = write_config(Path(tmp), "prefer", PREFER_R1)
        procs = {
            "R1": await asyncio.create_subprocess_exec(
                *exe, "_router", str(r1), str(lease_ms), R1_ZID, stdin=subprocess.PIPE
            ),
            "R2": await asyncio.create_subprocess_exec(
                *exe, "_router", str(r2), str(lease_ms), R2_ZID, stdin=subprocess.PIPE
            ),
        }
        try:
            async with Mesh(settings(None, [r1, r2], lease_ms, prefer)) as sink:
                sub = sink.subscribe(
                    KEYS.all_poses(), maxsize=100_000, overflow=Overflow.DROP_NEWEST
                )
                procs["A"] = await asyncio.create_subprocess_exec(
                    *exe, "_pub", str(r1), str(r2), str(lease_ms), str(prefer)
                )
                arrivals: list[tuple[float, int]] = []

                async def receive_until(t_end: float) -> None:
                    while (left := t_end - time.monotonic()) > 0:
                        try:
                            async with asyncio.timeout(left):
                                sample = await sub.recv()
                        except TimeoutError:
                            return
                        msg = decode(sample.key, sample.payload, KEYS)
                        assert isinstance(msg, PoseMsg)
                        arrivals.append((time.monotonic(), msg.seq))

                async with asyncio.timeout(20.0):
                    await sub.recv()  # the path is up
                await receive_until(time.monotonic() + 2.0)
                proc = procs[victim]
                t_event = time.monotonic()
                os.kill(proc.pid, sig)
                await receive_until(t_event + max(6.0, 3.0 * lease_ms / 1000.0))
        finally:
            for proc in procs.values():
                if proc.returncode is None:
                    os.kill(proc.pid, signal.SIGCONT)
                    proc.kill()
                await proc.wait()
    before = [s for t, s in arrivals if t < t_event]
    after = [(t, s) for t, s in arrivals if t >= t_event]
    times = [t_event] + [t for t, _ in after]
    gap = max(b - a for a, b in itertools.pairwise(times)) if after else float("inf")
    seqs = [s for _, s in arrivals]
    first, last = min(seqs), max(seqs)
    return {
        "outage_s": gap,
        "lost": (last - first + 1) - len(set(seqs)),
        "dups": len(seqs) - len(set(seqs)),
        "before": len(before),
        "after": len(after),
    }


async def main() -> None:
    print(f"diamond A-{{R1,R2}}-S, path via R1, {RATE_HZ:g} poses/s, Congestion.DROP")
    print(f"{'event':<34}{'outage s':>10}{'lost':>7}{'dups':>7}")
    cases = [
        (signal.SIGKILL, 3000, "R1", "SIGKILL R1 (on path), lease 3 s"),
        (signal.SIGSTOP, 3000, "R1", "SIGSTOP R1 (on path), lease 3 s"),
        (signal.SIGSTOP, 1000, "R1", "SIGSTOP R1 (on path), lease 1 s"),
        (signal.SIGSTOP, 10000, "R1", "SIGSTOP R1 (on path), lease 10 s"),
        (signal.SIGSTOP, 3000, "R2", "SIGSTOP R2 (off path), lease 3 s"),
    ]
    for sig, lease_ms, victim, name in cases:
        r = await scenario(sig, lease_ms, victim)
        print(f"{name:<34}{r['outage_s']:>10.3f}{r['lost']:>7.0f}{r['dups']:>7.0f}")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "_router":
        asyncio.run(router_main(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]))
    elif len(sys.argv) > 1 and sys.argv[1] == "_pub":
        asyncio.run(
            publisher_main(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5])
        )
    else:
        asyncio.run(main())
