"""Replay one robot's concurrent-mode replica offline: try a change of the joint filter's
model on exactly the inputs a mission gave it, in seconds instead of a mission's minutes.

Record (a concurrent mission through ``teamd.mission.mission``, robot 0's replica calls kept):

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/replica_replay.py record rec.pkl \
        [--world corridor] [--duration 600] [--speedup 40] [--seed 0]

Replay (a fresh :class:`teamd.replica.TeamReplica` fed the recorded ``add_robot``,
``add_odometry``, ``add_round`` and ``advance`` calls in order; every fused round's state is
scored against the recorded truth):

    .venv/bin/python benchmarks/replica_replay.py replay rec.pkl [--sigma-factor 1] \
        [--scale-sigma S] [--gyro-bias-sigma B] [--bias-walk W] [--every 100]

Printed: the four robots' position errors every ``--every`` simulated seconds, and the RMSE
and max over all fused rounds. Without options the replay reproduces the mission's replica
(same model, same inputs), which the first line of the output checks against the mission.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import dataclasses
import math
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import teamd.agent as agent_mod
from teamd.localize import OdomNoise
from teamd.mission import MissionSettings, mission
from teamd.replica import ReplicaRound, TeamReplica

_CALLS = ("add_robot", "add_odometry", "add_round", "advance")


def record(out: Path, world: str, duration_s: float, speedup: float, seed: int) -> None:
    calls: list[tuple[str, tuple[Any, ...]]] = []
    noise: list[OdomNoise] = []
    init = agent_mod.Agent.__init__
    originals = {name: getattr(TeamReplica, name) for name in _CALLS}

    def tagged_init(self: agent_mod.Agent, *a: Any, **k: Any) -> None:
        init(self, *a, **k)
        if self.replica is not None and self.id == 0:
            self.replica.__dict__["_recorded"] = True
            noise.append(self.replica.noise)

    def wrap(name: str) -> Callable[..., Any]:
        f = originals[name]

        def g(self: TeamReplica, *a: Any) -> Any:
            if self.__dict__.get("_recorded"):
                calls.append((name, a))
            return f(self, *a)

        return g

    agent_mod.Agent.__init__ = tagged_init  # type: ignore[method-assign]
    for name in _CALLS:
        setattr(TeamReplica, name, wrap(name))
    try:
        with tempfile.TemporaryDirectory() as tmp:
            s = MissionSettings(
                world=world,
                duration_s=duration_s,
                speedup=speedup,
                seed=seed,
                mode="concurrent",
                out_dir=Path(tmp),
                progress=False,
                write_logs=False,
                sample_hz=20.0,
            )
            result = asyncio.run(mission(s))
            with open(Path(tmp) / "trajectories.csv", newline="") as fh:
                rows = list(csv.DictReader(fh))
    finally:
        agent_mod.Agent.__init__ = init  # type: ignore[method-assign]
        for name, f in originals.items():
            setattr(TeamReplica, name, f)
    truth: dict[int, list[tuple[float, float, float]]] = {}
    for r in rows:
        truth.setdefault(int(r["robot"]), []).append(
            (float(r["t"]), float(r["true_x"]), float(r["true_y"]))
        )
    loc = result.metrics["localization"]
    assert isinstance(loc, dict)
    blob = {
        "calls": calls,
        "noise": noise[0],
        "truth": {k: np.array(v) for k, v in truth.items()},
        "mission": {"world": world, "duration_s": duration_s, "seed": seed, **loc["overall"]},
    }
    out.write_bytes(pickle.dumps(blob))
    print(f"recorded {len(calls)} calls to {out}; mission: {blob['mission']}")


def replay(
    path: Path,
    sigma_factor: float,
    noise_kw: dict[str, float],
    every_s: float,
) -> None:
    # the file is one this script wrote: pickle is fine for a local diagnostic
    blob = pickle.loads(path.read_bytes())
    noise = dataclasses.replace(blob["noise"], **noise_kw)
    truth: dict[int, np.ndarray] = blob["truth"]
    rep = TeamReplica(noise)
    errors: list[tuple[float, dict[int, float]]] = []
    fuse = TeamReplica._fuse

    def scored(self: TeamReplica, rnd: ReplicaRound) -> None:
        fuse(self, rnd)
        e = {}
        for rid in self._members:
            p = self.pose(rid)
            a = truth[rid]
            x, y = np.interp(self.t_s, a[:, 0], a[:, 1]), np.interp(self.t_s, a[:, 0], a[:, 2])
            e[rid] = math.hypot(p.x_m - x, p.y_m - y)
        errors.append((self.t_s, e))

    TeamReplica._fuse = scored  # type: ignore[method-assign]
    try:
        for name, args in blob["calls"]:
            if name == "add_round" and sigma_factor != 1.0:
                rnd = args[0]
                sig = tuple(x * sigma_factor for x in rnd.sigmas_m)
                args = (dataclasses.replace(rnd, sigmas_m=sig),)
            getattr(rep, name)(*args)
    finally:
        TeamReplica._fuse = fuse  # type: ignore[method-assign]
    print(f"mission (all robots' own estimates): {blob['mission']}")
    last = -math.inf
    for t, e in errors:
        if t - last >= every_s:
            last = t
            print(f"{t:8.1f} s  " + "  ".join(f"r{r} {v:.3f}" for r, v in sorted(e.items())))
    flat = np.array([v for _, e in errors for v in e.values()])
    print(
        f"replay: {len(errors)} rounds fused, RMSE {math.sqrt(float(np.mean(flat**2))):.3f} m, "
        f"max {float(flat.max()):.3f} m; model {noise}, sigma factor {sigma_factor:g}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--world", default="corridor")
    r.add_argument("--duration", type=float, default=600.0)
    r.add_argument("--speedup", type=float, default=40.0)
    r.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("replay")
    p.add_argument("path", type=Path)
    p.add_argument("--sigma-factor", type=float, default=1.0)
    p.add_argument("--scale-sigma", type=float)
    p.add_argument("--gyro-bias-sigma", type=float)
    p.add_argument("--bias-walk", type=float)
    p.add_argument("--every", type=float, default=100.0)
    a = ap.parse_args()
    if a.cmd == "record":
        record(a.out, a.world, a.duration, a.speedup, a.seed)
    else:
        kw = {
            k: v
            for k, v in (
                ("scale_sigma", a.scale_sigma),
                ("gyro_bias_sigma_radps", a.gyro_bias_sigma),
                ("bias_walk_radps", a.bias_walk),
            )
            if v is not None
        }
        replay(a.path, a.sigma_factor, kw, a.every)


if __name__ == "__main__":
    main()
