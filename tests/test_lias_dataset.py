"""Real UWB data: trilaterate the LIAS-CUHKSZ planar dataset's tags against motion capture.

Dataset: ../shared/data/uwb/lias_planar_mid (dynamic "mid" run, 8 fixed anchors, 3 tags on a
trolley, ~100 Hz ranges, ~120 Hz mocap; MIT licence; see its README.md). Mocap is interpolated
to each UWB timestamp; the tags are placed from the mocap position and yaw only (the body frame
is flipped about a horizontal axis, so roll/pitch are meaningless). The anchors sit at z ≈ 1.04 m
and the tags at z ≈ 0.96 m: the 2-D problem uses the horizontal range √(r² − Δz²) with the tag's
known antenna height.

The RMSE bounds below were measured on this file (see docs/pending/localize.md) with about
15 % margin; they fail if a change makes real-data accuracy worse.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from teamd.localize import RangeBias, trilaterate, trilaterate_batch

DATA = Path(__file__).resolve().parents[2] / "shared/data/uwb/lias_planar_mid"

# upstream README_upstream_Dynamic.md tables
ANCHORS_XYZ = np.array(
    [
        [-3.4203, 3.0053, 1.0442],
        [0.0016, 3.0110, 1.0446],
        [3.6056, 2.9795, 1.0463],
        [3.6011, -0.0008, 1.0422],
        [3.5674, -3.0087, 1.0443],
        [-0.0072, -2.9652, 1.0444],
        [-3.4673, -2.9587, 1.0445],
        [-3.4858, -0.0098, 1.0457],
    ]
)
TAGS_LOCAL = np.array(
    [[-0.0689, -0.1423, 0.0011], [-0.0750, 0.1402, 0.0016], [0.2034, 0.1451, -0.0008]]
)
CALIBRATION_FRACTION = 0.3
N_ANCHORS, N_TAGS = 8, 3


def _stamp(text: str) -> float:
    return dt.datetime.strptime(text, "%Y-%m-%d %H:%M:%S.%f").timestamp()


@dataclass(frozen=True)
class Lias:
    t_s: np.ndarray  # (n,) UWB row times inside the mocap span
    ranges_m: np.ndarray  # (n, 8, 3) raw ranges, NaN where missing
    tags_xyz: np.ndarray  # (n, 3, 3) true tag positions


def load_lias() -> Lias:
    uwb = [line.split(",") for line in (DATA / "UWB_dynamic_exp_mid.csv").read_text().splitlines()]
    uwb = [row for row in uwb if len(row) == 25]
    t_u = np.array([_stamp(row[0]) for row in uwb])
    raw = np.array([[float(x) if x else np.nan for x in row[1:]] for row in uwb])
    lines = (DATA / "motion_capture_dynamic_exp_mid.csv").read_text().splitlines()[1:]
    mocap = [row.split(",") for row in lines]
    mocap = [row for row in mocap if len(row) >= 8 and all(row[1:8])]
    t_m = np.array([_stamp(row[0]) for row in mocap])
    m = np.array([[float(x) for x in row[1:8]] for row in mocap])
    qw, qx, qy, qz = m[:, 3], m[:, 4], m[:, 5], m[:, 6]
    yaw = np.unwrap(np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))
    inside = (t_u >= t_m[0]) & (t_u <= t_m[-1])
    t = t_u[inside]
    x, y, z, th = (np.interp(t, t_m, col) for col in (m[:, 0], m[:, 1], m[:, 2], yaw))
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    lx, ly = TAGS_LOCAL[:, 0], TAGS_LOCAL[:, 1]
    tags = np.stack(
        (x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly, np.repeat(z[:, None], 3, 1)),
        -1,
    )
    # column a*3 + j is anchor a to tag j
    return Lias(t, raw[inside].reshape(-1, N_ANCHORS, N_TAGS), tags)


def horizontal(ranges_m: np.ndarray, tag_z_m: np.ndarray) -> np.ndarray:
    """(n, 8) slant ranges to (n, 8) horizontal ranges for a tag at a known height."""
    dz = ANCHORS_XYZ[None, :, 2] - tag_z_m[:, None]
    return np.sqrt(np.maximum(ranges_m * ranges_m - dz * dz, 0.0))


def calibrate(data: Lias, split: int) -> RangeBias:
    bias = RangeBias(mode="pair")
    for a in range(N_ANCHORS):
        for j in range(N_TAGS):
            true = np.linalg.norm(data.tags_xyz[:split, j] - ANCHORS_XYZ[a], axis=1)
            bias.add(a, 100 + j, data.ranges_m[:split, a, j], true)
    bias.fit()
    return bias


def errors(
    data: Lias, method: str, rows: slice, bias: RangeBias | None, max_rms_m: float = math.inf
) -> np.ndarray:
    """Horizontal position errors (m) of every tag fix in ``rows`` whose residual RMS is at
    most ``max_rms_m``."""
    out = []
    for j in range(N_TAGS):
        r = data.ranges_m[rows, :, j]
        if bias is not None:
            r = np.stack([bias.correct(a, 100 + j, r[:, a]) for a in range(N_ANCHORS)], 1)
        truth = data.tags_xyz[rows, j]
        rh = horizontal(r, truth[:, 2])
        fix = trilaterate_batch(ANCHORS_XYZ[:, :2], rh, method=method, sigmas=0.1)
        assert np.isfinite(fix.positions).all()
        assert np.isfinite(fix.covariances).all()
        keep = fix.residual_rms_m <= max_rms_m
        out.append(np.linalg.norm(fix.positions - truth[:, :2], axis=1)[keep])
    return np.concatenate(out)


def summary(err: np.ndarray) -> tuple[float, float, float]:
    return (
        float(np.sqrt(np.mean(err * err))),
        float(np.percentile(err, 95)),
        float(err.max()),
    )


@pytest.fixture(scope="module")
def lias() -> Lias:
    if not (DATA / "UWB_dynamic_exp_mid.csv").exists():
        pytest.skip(f"LIAS planar dataset not found at {DATA} (clone shared/ beside the repo)")
    return load_lias()


def test_dataset_alignment_matches_readme(lias: Lias) -> None:
    """Range − true distance over all pairs: README says median +0.17 m, std 0.094 m."""
    true = np.linalg.norm(lias.tags_xyz[:, None, :, :] - ANCHORS_XYZ[None, :, None, :], axis=-1)
    e = (lias.ranges_m - true)[np.isfinite(lias.ranges_m)]
    assert 12_000 < lias.t_s.size < 13_000
    assert 0.15 < float(np.median(e)) < 0.19
    assert 0.08 < float(np.std(e[np.abs(e) < 1.0])) < 0.11


# (method, bias-calibrated) -> RMSE upper bound in metres, measured on the evaluation segment
# (measured: centroid 0.572/0.369, linear 0.140/0.072, wls 0.156/0.074, robust 0.233/0.072)
RMSE_BOUND_M = {
    ("centroid", False): 0.66,
    ("linear", False): 0.17,
    ("wls", False): 0.18,
    ("robust", False): 0.27,
    ("centroid", True): 0.43,
    ("linear", True): 0.085,
    ("wls", True): 0.085,
    ("robust", True): 0.085,
}


@pytest.mark.parametrize(("method", "calibrated"), sorted(RMSE_BOUND_M))
def test_lias_rmse(lias: Lias, method: str, calibrated: bool) -> None:
    split = int(CALIBRATION_FRACTION * lias.t_s.size)
    bias = calibrate(lias, split) if calibrated else None
    rmse, p95, worst = summary(errors(lias, method, slice(split, None), bias))
    print(
        f"LIAS {method:8s} calibrated={calibrated!s:5s} "
        f"rmse={rmse:.3f} p95={p95:.3f} max={worst:.3f}"
    )
    assert rmse <= RMSE_BOUND_M[(method, calibrated)]


def test_calibration_beats_raw_and_residual_gate_removes_corrupt_rows(lias: Lias) -> None:
    """Calibrated WLS halves the RMSE; two UWB rows are scrambled (a dropped field shifts the
    columns), and the fix's residual RMS exposes them: gated, no fix is off by more than 0.6 m."""
    split = int(CALIBRATION_FRACTION * lias.t_s.size)
    bias = calibrate(lias, split)
    raw = summary(errors(lias, "wls", slice(split, None), None))
    cal = summary(errors(lias, "wls", slice(split, None), bias))
    assert cal[0] < 0.6 * raw[0]
    all_rows = errors(lias, "wls", slice(None), None)
    gated = errors(lias, "wls", slice(None), None, max_rms_m=0.5)
    print(f"LIAS wls gated rms<=0.5: kept {gated.size}/{all_rows.size} max={gated.max():.3f}")
    assert all_rows.max() > 1.5
    assert gated.size > 0.999 * all_rows.size
    assert gated.max() < 0.6


def test_scalar_matches_batch_on_real_rows(lias: Lias) -> None:
    rows = slice(5000, 5200)
    truth = lias.tags_xyz[rows, 0]
    rh = horizontal(lias.ranges_m[rows, :, 0], truth[:, 2])
    batch = trilaterate_batch(ANCHORS_XYZ[:, :2], rh, method="wls", sigmas=0.1, iterations=8)
    for i in range(rh.shape[0]):
        ok = np.isfinite(rh[i])
        fix = trilaterate(ANCHORS_XYZ[ok, :2], rh[i, ok], sigmas=0.1)
        # the scalar path stops at a 1e-3 σ step; the batch runs a fixed 8 iterations
        assert math.dist(fix.position.tolist(), batch.positions[i].tolist()) < 1e-4
