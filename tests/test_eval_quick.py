"""The harness end to end on a small subset: results files complete and consistent."""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teamd.eval import harness
from teamd.eval.harness import EvalSettings, run, targets
from teamd.eval.slam import mrpt_missing
from teamd.sim.logs import RobotLog, SensorLog

pytestmark = pytest.mark.slow


def _settings(tmp: Path, **kw: Any) -> EvalSettings:
    # The CI subset (EvalSettings.quick_subset), shortened further for the test suite.
    return EvalSettings.quick_subset(tmp, **{"duration_s": 90.0, "map_checkpoints": 3, **kw})


@pytest.mark.timeout(300)
def test_quick_subset_writes_complete_consistent_results(tmp_path: Path) -> None:
    s = _settings(tmp_path / "eval")
    md_path = run(s)
    results = json.loads((s.out_dir / "results.json").read_text())
    md = md_path.read_text()
    rows = results["methods"]

    # Missions run at 5 Hz only, with their outputs on disk; every (estimator, rate) has
    # its TEAM row, the 0.1 Hz ones derived from the 5 Hz mission's scans.
    assert sorted(p.name for p in (s.out_dir / "runs").iterdir()) == [
        harness.run_key("corridor", est, "tdma", 5.0) for est in sorted(s.estimators)
    ]
    for est in s.estimators:
        key = harness.run_key("corridor", est, "tdma", 5.0)
        for name in ("trajectories.csv", "metrics.json", "merged.yaml", "logs/meta.json"):
            assert (s.out_dir / "runs" / key / name).is_file()
        assert (s.out_dir / "runs" / key / "seen_truth.npz").is_file()
        (top,) = [r for r in rows if (r["label"], r["lidar_hz"]) == (f"TEAM-{est}", 5.0)]
        (low,) = [r for r in rows if (r["label"], r["lidar_hz"]) == (f"TEAM-{est}", 0.1)]
        assert low["derived_from"] == key
        assert low["loc"] == top["loc"]  # the same mission's poses
        # A 0.1 Hz LiDAR over 90 s scans at 10, 20, ..., 90 s: 9 scans per robot.
        assert low["agent_counters"]["all"]["scans"] == 9 * s.robots
        assert 0 < low["agent_counters"]["all"]["scans_integrated"] <= 9 * s.robots
        # The agents' rule replayed offline rebuilds the sink's map to a few per cent.
        check = top["replay_agent_rule"]
        explored_cells = top["map_final"]["explored_area_m2"] / 0.05**2
        assert check["cells_differing_from_sink"] <= 0.1 * explored_cells
        # The seen region is part of the whole world: fewer truth cells, less error.
        mf = top["map_final"]
        assert mf["absolute_pixel_error"] < mf["world_absolute_pixel_error"]
        assert mf["coverage"] > mf["world_coverage"]
    # Dead reckoning on the reference run's logs, at both rates, with the same poses.
    odo = {r["lidar_hz"]: r for r in rows if r["label"] == "odometry"}
    assert sorted(odo) == [0.1, 5.0]
    assert odo[0.1]["loc"] == odo[5.0]["loc"]
    ref = harness.REFERENCE_ESTIMATOR
    assert odo[5.0]["derived_from"] == harness.run_key("corridor", ref, "tdma", 5.0)
    assert "| odometry |" in md
    assert "RMSE / odometry's" in md
    slam_rows = [r for r in rows if r["label"].startswith("RBPF-")]
    if mrpt_missing() is None:
        # Both particle counts at 5 Hz, the larger one also at 0.1 Hz.
        got = sorted((r["label"], r["lidar_hz"]) for r in slam_rows)
        assert got == [("RBPF-1", 5.0), ("RBPF-5", 0.1), ("RBPF-5", 5.0)]
        assert results["skipped"] == []
        # The diagnosis: MRPT's other proposals on the same logs, not matrix rows.
        diag = results["slam_diagnosis"]
        assert sorted((d["pf_algorithm"], d["matched"]) for d in diag) == sorted(
            harness.DIAGNOSIS_CONFIGS
        )
        for d in diag:
            assert (d["particles"], d["lidar_hz"]) == (5, 5.0)
            assert d["odometry_loc"]["max_m"] == pytest.approx(odo[5.0]["loc"]["max_m"])
            assert d["loc"]["n"] == odo[5.0]["loc"]["n"]  # one pose per scan, every robot
        assert "## The RBPF baseline's configuration" in md
    else:
        assert slam_rows == []
        assert "**Skipped:**" in md

    for r in rows:
        loc = r["loc"]
        assert 0 <= loc["mean_m"] <= loc["p95_m"] <= loc["max_m"]
        assert loc["rmse_m"] >= loc["mean_m"] - 1e-12  # RMS ≥ mean
        curve = r["map_curve"]
        assert [c["t_s"] for c in curve] == sorted(c["t_s"] for c in curve)
        assert len(curve) == s.map_checkpoints
        # Explored area grows as scans are added (a cell may return to log-odds 0, so allow
        # a small dip between checkpoints).
        areas = [c["explored_area_m2"] for c in curve]
        assert all(b >= 0.99 * a for a, b in itertools.pairwise(areas))
        assert 0 < r["map_final"]["normalised"] <= 1
        # The table in RESULTS.md shows exactly the number in results.json.
        assert f"| {int(r['map_final']['absolute_pixel_error'])} |" in md

    # Every figure RESULTS.md links exists, and every figure written is linked.
    linked = set(re.findall(r"\]\(figures/([^)]+\.png)\)", md))
    written = {p.name for p in (s.out_dir / "figures").glob("*.png")}
    assert linked == written
    assert {"maps_corridor_tdma.png", "loc_error_corridor_tdma.png"} <= written
    assert (s.out_dir / "figures" / "map_error_corridor_tdma.png").stat().st_size > 1000

    # Targets: one per (target, world, mode) plus the wall time, each with a verdict.
    names = {t["target"] for t in results["targets"]}
    assert any(n.startswith("max loc error") for n in names)
    assert any("CRLB (≥3 LOS anchors)" in n for n in names)
    assert any("CRLB with anchor errors" in n for n in names)
    # The targets compare teamd's best estimator (of those run, the lower RMSE).
    best = harness.best_teamd(rows, "corridor", "tdma", 5.0)
    assert all(best in n for n in names if n.startswith(("max loc", "map error TEAM")))
    rmse = {r["label"]: r["loc"]["rmse_m"] for r in rows if r["lidar_hz"] == 5.0}
    ours = [rmse[f"TEAM-{e}"] for e in harness.TEAMD_ESTIMATORS if e in s.estimators]
    assert ours
    assert rmse[best] == min(ours)
    for r in rows:
        if r["label"].startswith("TEAM-") and r["lidar_hz"] == 5.0:
            c = r["crlb"]
            assert c["bound_with_anchor_errors_rms_m"] >= c["bound_rms_m"] * (1 - 1e-9)
    for t in results["targets"]:
        assert t["met"] is None or t["met"] == (t["ratio"] <= t["limit"])
    assert results["command"] in md
    assert "throttled offline, same poses" in md
    assert results["wall_s"]["total"] < 180
    assert set(results["cpu_s"]) == set(results["wall_s"])


@pytest.mark.timeout(200)
def test_slam_rows_skip_with_a_reason_when_mrpt_is_absent(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(harness, "mrpt_missing", lambda: "MRPT baseline unavailable: test")
    s = _settings(tmp_path / "eval", duration_s=30.0, estimators=("team",), lidar_rates_hz=(5.0,))
    md = run(s).read_text()
    results = json.loads((s.out_dir / "results.json").read_text())
    assert results["skipped"] == ["MRPT baseline unavailable: test"]
    assert "> **Skipped:** MRPT baseline unavailable: test" in md
    assert [r["label"] for r in results["methods"]] == ["TEAM-team", "odometry"]
    assert results["slam_diagnosis"] == []
    # Without a baseline the comparisons are open, not passed.
    loc = next(t for t in results["targets"] if t["target"].startswith("max loc error"))
    assert loc["met"] is None


def test_targets_from_hand_made_rows() -> None:
    def row(label: str, max_m: float, pixels: float, hz: float = 5.0) -> dict[str, Any]:
        return {
            "label": label,
            "world": "corridor",
            "mode": "tdma",
            "lidar_hz": hz,
            "loc": {"max_m": max_m},
            "map_final": {"absolute_pixel_error": pixels},
            "crlb": {"ratio": 1.2},
        }

    results = {
        "settings": {
            "lidar_rates_hz": [5.0, 0.1],
            "slam_particles": [50, 1],
            "worlds": ["corridor"],
            "modes": ["tdma"],
            "quick": False,
        },
        "methods": [
            row("TEAM-ekf", 3.0, 700.0),
            row("RBPF-50", 6.0, 1000.0),
            row("TEAM-ekf", 9.0, 1400.0, hz=0.1),
        ],
        "cpu": {
            "corridor-tdma-TEAM-ekf": {"process_scan_ms_mean": 0.5},
            "corridor-tdma-RBPF-50": {"process_scan_ms_mean": 100.0},
        },
        "wall_s": {"total": 900.0},
    }
    got = {t["target"]: (t["ratio"], t["met"]) for t in targets(results)}
    assert got["max loc error TEAM-ekf / RBPF-50"] == (pytest.approx(0.5), True)
    assert got["map error TEAM-ekf / RBPF-50"] == (pytest.approx(0.7), True)
    assert got["process-scan CPU TEAM-ekf / RBPF-50"] == (pytest.approx(0.005), True)
    assert got["map error TEAM-ekf 0.1 Hz / 5 Hz"] == (pytest.approx(2.0), False)
    assert got["loc RMSE TEAM-ekf / CRLB (≥3 LOS anchors)"] == (pytest.approx(1.2), True)
    assert got["wall time / limit"] == (pytest.approx(0.5), True)


def test_targets_take_teamds_best_estimator_per_world_and_mode() -> None:
    def row(label: str, rmse: float, max_m: float) -> dict[str, Any]:
        return {
            "label": label,
            "world": "corridor",
            "mode": "tdma",
            "lidar_hz": 5.0,
            "loc": {"max_m": max_m, "rmse_m": rmse},
            "map_final": {"absolute_pixel_error": 100.0},
            "crlb": {"ratio": 2.0, "ratio_with_anchor_errors": 0.8},
        }

    rows = [row("TEAM-ekf", 1.0, 2.0), row("TEAM-team", 0.2, 3.0), row("RBPF-50", 0.5, 4.0)]
    assert harness.best_teamd(rows, "corridor", "tdma", 5.0) == "TEAM-team"  # by RMSE
    assert harness.best_teamd(rows[:1], "corridor", "tdma", 5.0) == "TEAM-ekf"
    assert harness.best_teamd([], "corridor", "tdma", 5.0) == "TEAM-team"  # nothing ran
    results = {
        "settings": {
            "lidar_rates_hz": [5.0],
            "slam_particles": [50],
            "worlds": ["corridor"],
            "modes": ["tdma"],
            "quick": False,
        },
        "methods": rows,
        "cpu": {},
        "wall_s": {"total": 100.0},
    }
    got = {t["target"]: (t["ratio"], t["met"]) for t in targets(results)}
    assert got["max loc error TEAM-team / RBPF-50"] == (pytest.approx(0.75), False)
    assert got["loc RMSE TEAM-team / CRLB (≥3 LOS anchors)"] == (pytest.approx(2.0), False)
    assert got["loc RMSE TEAM-team / CRLB with anchor errors"] == (pytest.approx(0.8), True)


def _synthetic_log(n_scans: int, rate_hz: float) -> SensorLog:
    beams = np.arange(8) * (2 * np.pi / 8)
    robots = {}
    for rid in (0, 1):
        t = np.arange(1, n_scans + 1) / rate_hz
        poses = np.c_[0.01 * t, np.full_like(t, float(rid)), np.zeros_like(t)]
        robots[rid] = RobotLog(
            robot_id=rid,
            start_pose=np.array([0.0, float(rid), 0.0]),
            n_beams=8,
            odom_t_s=t,
            odom_pose=poses,
            odom_twist=np.tile([0.01, 0.0], (n_scans, 1)),
            true_pose=poses,
            scan_t_s=t,
            scan_ranges_m=np.full((n_scans, 8), 1.0 + rid, dtype=np.float32),
            scan_odom_pose=poses,
            scan_true_pose=poses,
        )
    meta = {"world": "synthetic", "params": {"lidar_rate_hz": rate_hz}, "lidar_max_m": 3.5}
    return SensorLog(meta, beams, robots)


def test_throttled_log_keeps_every_period_s_scans_and_all_odometry() -> None:
    slog = _synthetic_log(n_scans=5 * 95, rate_hz=5.0)  # 95 s at 5 Hz
    lo = harness._throttled(slog, 0.1)
    assert lo.meta["params"]["lidar_rate_hz"] == 0.1
    assert slog.meta["params"]["lidar_rate_hz"] == 5.0  # the original is untouched
    for rid in (0, 1):
        r, full = lo.robots[rid], slog.robots[rid]
        np.testing.assert_allclose(r.scan_t_s, np.arange(1, 10) * 10.0)
        assert r.scan_ranges_m.shape == (9, 8)
        np.testing.assert_allclose(r.scan_true_pose[:, 0], 0.01 * r.scan_t_s)
        assert r.scan_ranges_m[0, 0] == pytest.approx(1.0 + rid)
        assert r.odom_t_s.shape == full.odom_t_s.shape  # odometry kept for rbpf-slam


def test_slam_rows_cover_every_count_at_5_hz_and_the_largest_below() -> None:
    s = EvalSettings(slam_particles=(50, 1), lidar_rates_hz=(5.0, 0.1))
    assert harness._slam_configs(s) == [(50, 5.0), (1, 5.0), (50, 0.1)]
    assert harness._slam_configs(s.model_copy(update={"slam_particles": ()})) == []
