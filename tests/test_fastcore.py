"""teamd.fastcore: the compiled kernels agree exactly with the Python paths they replace.

Every comparison runs the same call twice, once with the kernel and once with
``fastcore.AVAILABLE`` forced off (the pure-Python/numpy reference), and asserts identical
flags, errors and cell sets and numbers equal to 1e-9.
"""

from __future__ import annotations

import copy
import math
import os
import shutil
import subprocess
import sys
import sysconfig
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from teamd import fastcore, grid
from teamd.errors import GeometryError
from teamd.grid import OccupancyGrid, ScanCells, trace_scan
from teamd.localize import Fix, trilaterate
from teamd.teamfilter import STATE, RoundResult, TeamFilter


def _compiler() -> str | None:
    cc = (sysconfig.get_config_var("CC") or "cc").split()
    return shutil.which(cc[0]) if cc else None


needs_kernel = pytest.mark.skipif(
    not fastcore.AVAILABLE, reason="teamd._fastcore is not built (no C compiler at install)"
)


def _reference(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn`` on the pure-Python/numpy path."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fastcore, "AVAILABLE", False)
        return fn(*args, **kwargs)


def _outcome(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    try:
        return fn(*args, **kwargs)
    except GeometryError as exc:
        return exc


def test_kernel_is_built_where_a_compiler_exists() -> None:
    if _compiler() is None:
        pytest.skip("no C compiler on this machine: the Python paths are the ones in use")
    if os.environ.get("TEAMD_FASTCORE", "1").strip().lower() in {"0", "false", "no", "off"}:
        pytest.skip("TEAMD_FASTCORE turns the kernel off for this run")
    assert fastcore.AVAILABLE, "a C compiler exists but teamd._fastcore did not build or load"
    assert fastcore.MAX_ANCHORS == 64


def test_environment_switch_turns_the_kernel_off() -> None:
    code = (
        "import teamd.fastcore as f; print(f.AVAILABLE, f.wls2([[0, 0], [1, 0], [0, 1]], [1] * 3))"
    )
    env = {**os.environ, "TEAMD_FASTCORE": "0"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "None"]


# --------------------------------------------------------------------------------------------
# Kernel 1: 2-D WLS trilateration
# --------------------------------------------------------------------------------------------


def _assert_same_fix(fast: Fix, ref: Fix) -> None:
    assert (fast.method, fast.anchors_used) == (ref.method, ref.anchors_used)
    assert (fast.degenerate, fast.ambiguous) == (ref.degenerate, ref.ambiguous)
    np.testing.assert_allclose(fast.position, ref.position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-9, atol=1e-15)
    assert fast.residual_rms_m == pytest.approx(ref.residual_rms_m, rel=1e-9, abs=1e-12)
    assert fast.chi2 == pytest.approx(ref.chi2, rel=1e-9, abs=1e-12)
    if ref.twin is None:
        assert fast.twin is None
    else:
        assert fast.twin is not None
        np.testing.assert_allclose(fast.twin, ref.twin, rtol=0, atol=1e-9)
    assert fast.position.dtype == np.float64
    assert fast.position.shape == ref.position.shape
    assert fast.covariance.shape == ref.covariance.shape
    assert fast.position.flags.writeable


def _compare(
    anchors: Any, ranges: Any, sigmas: Any = None, prior: Any = None, method: str = "wls"
) -> tuple[Any, fastcore.Wls2Fix | None]:
    """Both paths of ``trilaterate``; returns the reference outcome and the raw kernel result."""
    ref = _outcome(_reference, trilaterate, anchors, ranges, sigmas, method, prior)
    fast = _outcome(trilaterate, anchors, ranges, sigmas, method, prior)
    raw = fastcore.wls2(anchors, ranges, sigmas, prior)
    if isinstance(ref, GeometryError):
        assert isinstance(fast, GeometryError)
        assert str(fast) == str(ref)
        assert raw is None, "the kernel accepted an input the Python path rejects"
    else:
        assert isinstance(fast, Fix), fast
        _assert_same_fix(fast, ref)
        if raw is not None:
            wls = ref
            if method != "wls":
                wls = _reference(trilaterate, anchors, ranges, sigmas, "wls", prior)
            _assert_same_fix(_as_fix(raw, "wls"), wls)
    return ref, raw


def _as_fix(raw: fastcore.Wls2Fix, method: str) -> Fix:
    return Fix(
        raw.position,
        raw.covariance,
        raw.residual_rms_m,
        tuple(range(raw.n_anchors)),
        method,
        raw.degenerate,
        raw.ambiguous,
        raw.chi2,
        raw.twin,
    )


@st.composite
def _problems(draw: st.DrawFn, flat: bool = False) -> tuple[Any, ...]:
    k = draw(st.integers(3, 8))
    if flat:
        # anchors along a random line, spread across it by 0 .. 40 % of the length
        t = draw(hnp.arrays(np.float64, k, elements=st.floats(-15, 15)))
        across = draw(st.sampled_from([0.0, 1e-9, 1e-4, 2e-3, 0.05, 0.2, 0.4]))
        off = draw(hnp.arrays(np.float64, k, elements=st.floats(-1, 1))) * across * 15
        ang = draw(st.floats(0, math.pi))
        c = np.array(draw(st.tuples(st.floats(-5, 5), st.floats(-5, 5))))
        u, n = np.array([math.cos(ang), math.sin(ang)]), np.array([-math.sin(ang), math.cos(ang)])
        anchors = c + t[:, None] * u + off[:, None] * n
    else:
        anchors = draw(hnp.arrays(np.float64, (k, 2), elements=st.floats(-30, 30)))
    point = np.array(draw(st.tuples(st.floats(-20, 20), st.floats(-20, 20))))
    noise = draw(hnp.arrays(np.float64, k, elements=st.floats(-0.3, 0.3)))
    ranges = np.abs(np.linalg.norm(anchors - point, axis=1) + noise * draw(st.sampled_from([0, 1])))
    sigmas = draw(
        st.one_of(
            st.none(),
            st.floats(0.01, 1.0),
            hnp.arrays(np.float64, k, elements=st.floats(0.01, 1.0)),
        )
    )
    prior = draw(st.one_of(st.none(), st.just(point + 0.2), st.just(-point)))
    return anchors, ranges, sigmas, prior


@needs_kernel
@given(problem=_problems(), method=st.sampled_from(["wls", "robust"]))
def test_wls_matches_python_on_random_geometry(problem: tuple[Any, ...], method: str) -> None:
    anchors, ranges, sigmas, prior = problem
    ref, raw = _compare(anchors, ranges, sigmas, prior, method)
    if isinstance(ref, Fix) and not ref.degenerate:
        # the kernel declines only inputs the Python path rejects or flags degenerate
        assert raw is not None
        assert 1 <= raw.iterations <= 20
        assert raw.n_anchors == len(ranges)


@needs_kernel
@given(problem=_problems(flat=True))
def test_wls_matches_python_on_flat_anchor_sets(problem: tuple[Any, ...]) -> None:
    _compare(*problem)


@needs_kernel
def test_mirror_twin_is_resolved_by_the_prior_as_in_python() -> None:
    anchors = np.array([[0.0, 0.0], [2.0, 0.05], [4.0, -0.05], [6.0, 0.02]])
    truth = np.array([3.0, 2.5])
    ranges = np.linalg.norm(anchors - truth, axis=1)
    _, raw = _compare(anchors, ranges)
    assert raw is not None
    assert raw.ambiguous
    assert raw.degenerate
    assert raw.twin is not None
    for prior, want in (([3.0, 2.0], truth[1]), ([3.0, -2.0], -truth[1])):
        _, raw = _compare(anchors, ranges, None, prior)
        assert raw is not None
        assert not raw.ambiguous
        assert not raw.degenerate
        assert raw.position[1] == pytest.approx(want, abs=0.2)


@needs_kernel
def test_exact_ranges_recover_the_point_in_c() -> None:
    anchors = np.array([[-4.0, -3.0], [5.0, -4.0], [4.0, 6.0], [-5.0, 4.0]])
    point = np.array([0.7, -1.2])
    raw = fastcore.wls2(anchors, np.linalg.norm(anchors - point, axis=1))
    assert raw is not None
    np.testing.assert_allclose(raw.position, point, atol=1e-9)
    assert raw.residual_rms_m < 1e-9
    assert raw.chi2 < 1e-12


_GOOD_A = [[0.0, 0.0], [10.0, 0.0], [0.0, 8.0], [9.0, 9.0]]
_GOOD_R = [5.0, 7.0, 6.0, 8.0]


@needs_kernel
@pytest.mark.parametrize(
    ("anchors", "ranges", "sigmas", "prior"),
    [
        pytest.param(_GOOD_A, [5.0, math.nan, 6.0, 8.0], None, None, id="nan-range"),
        pytest.param(_GOOD_A, [5.0, math.inf, 6.0, 8.0], None, None, id="inf-range"),
        pytest.param(_GOOD_A, [5.0, -1.0, 6.0, 8.0], None, None, id="negative-range"),
        pytest.param(_GOOD_A, [5.0, 2e6, 6.0, 8.0], None, None, id="huge-range"),
        pytest.param([[0, 0], [math.nan, 0], [0, 8], [9, 9]], _GOOD_R, None, None, id="nan-anchor"),
        pytest.param([[0, 0], [2e6, 0], [0, 8], [9, 9]], _GOOD_R, None, None, id="far-anchor"),
        pytest.param(_GOOD_A[:2], _GOOD_R[:2], None, None, id="two-anchors"),
        pytest.param(_GOOD_A, _GOOD_R[:3], None, None, id="length-mismatch"),
        pytest.param([[1, 1], [1, 1], [1, 1], [4, 5]], _GOOD_R, None, None, id="two-positions"),
        pytest.param([[1, 1], [1, 1 + 1e-7], [3, 1]], [2.0, 2.0, 1.0], None, None, id="near-twin"),
        pytest.param(_GOOD_A, _GOOD_R, 0.0, None, id="zero-sigma"),
        pytest.param(_GOOD_A, _GOOD_R, [0.1, 0.1, -0.1, 0.1], None, id="negative-sigma"),
        pytest.param(_GOOD_A, _GOOD_R, [0.1, math.nan, 0.1, 0.1], None, id="nan-sigma"),
        pytest.param(_GOOD_A, _GOOD_R, [0.1, 0.1], None, id="sigma-shape"),
        pytest.param(_GOOD_A, _GOOD_R, None, [math.nan, 0.0], id="nan-prior"),
        pytest.param(_GOOD_A, _GOOD_R, None, [1.0], id="short-prior"),
        pytest.param([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], _GOOD_R, None, None, id="3-d"),
        pytest.param(_GOOD_A, [[5.0], [7.0], [6.0], [8.0]], None, None, id="ranges-2d"),
        pytest.param(_GOOD_A, ["5", "7", "6", "8"], None, None, id="strings"),
    ],
)
def test_degenerate_and_invalid_input_behave_as_python(
    anchors: Any, ranges: Any, sigmas: Any, prior: Any
) -> None:
    for method in ("wls", "robust"):
        _compare(anchors, ranges, sigmas, prior, method)


@needs_kernel
def test_rejected_inputs_raise_the_python_error() -> None:
    ref, raw = _compare(_GOOD_A, [5.0, math.nan, 6.0, 8.0])
    assert isinstance(ref, GeometryError)
    assert "range 1 is nan" in str(ref)
    assert raw is None
    ref, raw = _compare([[1, 1], [1, 1], [1, 1], [4, 5]], _GOOD_R)
    assert isinstance(ref, GeometryError)
    assert "coincide" in str(ref)
    assert raw is None


@needs_kernel
def test_far_solution_keeps_pythons_degenerate_flag() -> None:
    # a point far outside a small anchor set: F is near singular, the Python path floors it
    anchors = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3], [0.3, 0.3]])
    point = np.array([2e3, 1e3])
    ref, raw = _compare(anchors, np.linalg.norm(anchors - point, axis=1), 0.5)
    assert isinstance(ref, Fix)
    assert ref.degenerate
    assert raw is None


@needs_kernel
@pytest.mark.parametrize(
    "form",
    ["list", "tuple", "fortran", "strided", "readonly", "float32", "int", "numpy-rows"],
)
def test_input_forms_agree(form: str) -> None:
    A = np.array([[-4.0, -3.0], [5.0, -4.0], [4.0, 6.0], [-5.0, 4.0], [0.5, 7.0]])
    r = np.linalg.norm(A - [0.7, -1.2], axis=1) + np.array([0.02, -0.01, 0.03, 0.0, -0.02])
    s = np.full(5, 0.05)
    wide = np.zeros((5, 4))
    wide[:, ::2] = A
    anchors: Any = {
        "list": A.tolist(),
        "tuple": tuple(map(tuple, A.tolist())),
        "fortran": np.asfortranarray(A),
        "strided": wide[:, ::2],
        "readonly": np.frombuffer(A.tobytes()).reshape(5, 2),
        "float32": A.astype(np.float32),
        "int": np.round(A).astype(np.int64),
        "numpy-rows": list(A),
    }[form]
    ranges: Any = r.tolist() if form in ("list", "tuple") else np.repeat(r, 2)[::2]
    ref, raw = _compare(anchors, ranges, s[::1] if form != "tuple" else 0.05, (0.0, 0.0))
    assert isinstance(ref, Fix)
    assert (raw is None) == (form in ("float32", "int"))  # other dtypes stay in Python


@needs_kernel
def test_more_anchors_than_the_kernel_holds_fall_back() -> None:
    rng = np.random.default_rng(3)
    A = rng.uniform(-10, 10, (fastcore.MAX_ANCHORS + 1, 2))
    r = np.linalg.norm(A - [1.0, 2.0], axis=1)
    ref, raw = _compare(A, r)
    assert raw is None
    assert isinstance(ref, Fix)
    ref, raw = _compare(A[:-1], r[:-1])
    assert raw is not None


@needs_kernel
def test_kernel_rejects_bad_output_arrays() -> None:
    ext: Any = fastcore._ext
    with pytest.raises(ValueError, match="position"):
        ext.wls2(_GOOD_A, _GOOD_R, None, None, np.empty(3), np.empty((2, 2)))
    with pytest.raises(ValueError, match="covariance"):
        ext.wls2(_GOOD_A, _GOOD_R, None, None, np.empty(2), np.empty((2, 2), np.float32))
    with pytest.raises(TypeError):
        ext.wls2(_GOOD_A, _GOOD_R)


# --------------------------------------------------------------------------------------------
# Kernel 2: beam tracing
# --------------------------------------------------------------------------------------------


def _traced_by_kernel(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []
    real = fastcore.trace_cells

    def spy(*args: Any) -> Any:
        out = real(*args)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(fastcore, "trace_cells", spy)
    return calls


def _assert_same_cells(fast: ScanCells, ref: ScanCells) -> None:
    assert fast.counts == ref.counts
    assert fast.origin_cell == ref.origin_cell
    assert fast.codes.dtype == np.uint8
    assert fast.codes.shape == ref.codes.shape
    np.testing.assert_array_equal(fast.codes, ref.codes)


def _both(*args: Any, **kwargs: Any) -> tuple[Any, Any]:
    ref = _outcome(_reference, trace_scan, *args, **kwargs)
    fast = _outcome(trace_scan, *args, **kwargs)
    if isinstance(ref, GeometryError):
        assert isinstance(fast, GeometryError)
        assert str(fast) == str(ref)
    else:
        _assert_same_cells(fast, ref)
    return fast, ref


_specials = st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0, 1e-300, 3.5, 100.0])


@needs_kernel
@given(
    pose=st.tuples(st.floats(-60, 60), st.floats(-60, 60), st.floats(-7, 7)),
    ranges=hnp.arrays(
        np.float64, st.integers(1, 90), elements=st.one_of(st.floats(0.0, 4.0), _specials)
    ),
    resolution=st.sampled_from([0.05, 0.1, 0.025, 0.3, 1.0]),
    min_range=st.sampled_from([0.0, 0.12]),
    lattice=st.booleans(),
)
def test_trace_matches_numpy_on_random_scans(
    pose: tuple[float, float, float],
    ranges: np.ndarray,
    resolution: float,
    min_range: float,
    lattice: bool,
) -> None:
    x, y, th = pose
    if lattice:  # start on a lattice corner: the floor() ties the numpy path resolves
        x, y = round(x / resolution) * resolution, round(y / resolution) * resolution
    angles = np.linspace(-math.pi, math.pi, ranges.size, endpoint=False)
    with pytest.MonkeyPatch.context() as mp:
        calls = _traced_by_kernel(mp)
        _both(
            (x, y, th),
            ranges,
            angles,
            resolution_m=resolution,
            max_range_m=3.5,
            min_range_m=min_range,
        )
    assert calls in ([], [False, True])  # the reference declined, then the kernel traced


@needs_kernel
@pytest.mark.parametrize(
    "theta", [0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, -3 * math.pi / 4]
)
@pytest.mark.parametrize("start", [(0.0, 0.0), (0.05, -0.1), (1.025, 2.025), (-0.0, 3.0)])
def test_axis_and_diagonal_beams_through_corners(theta: float, start: tuple[float, float]) -> None:
    angles = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, 3 * math.pi / 4])
    ranges = np.array([0.5, 1.0, 0.05, 3.4, 2.0 * math.sqrt(2.0), math.inf])
    fast, _ = _both((*start, theta), ranges, angles, resolution_m=0.05, max_range_m=3.5)
    assert int((fast.codes == grid.CODE_OCCUPIED).sum()) >= 1


@needs_kernel
def test_bad_angles_and_all_skipped_scans_agree() -> None:
    ranges = np.array([1.0, 2.0, -1.0, math.nan])
    angles = np.array([0.0, math.nan, 1.0, math.inf])
    fast, _ = _both((0.3, 0.4, 0.0), ranges, angles, resolution_m=0.05, max_range_m=3.5)
    assert fast.counts == grid.BeamCounts(hits=1, no_return=0, skipped=3)
    fast, _ = _both((0.3, 0.4, 0.0), [-1.0, 0.0], [0.0, 1.0], resolution_m=0.05, max_range_m=3.5)
    assert fast.codes.size == 0
    _both((math.nan, 0.0, 0.0), [1.0], [0.0], resolution_m=0.05, max_range_m=3.5)


@needs_kernel
def test_integrated_grid_is_identical_and_occupied_wins() -> None:
    rng = np.random.default_rng(7)
    angles = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)
    fast_grid, ref_grid = OccupancyGrid(), OccupancyGrid()
    for _ in range(20):
        pose = (float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)))
        ranges = rng.uniform(0.2, 4.0, 360)
        ranges[rng.random(360) < 0.1] = math.inf
        fast_grid.integrate_scan(pose, ranges, angles, 3.5, 0.12)
        _reference(ref_grid.integrate_scan, pose, ranges, angles, 3.5, 0.12)
    assert fast_grid.same_cells(ref_grid)
    assert fast_grid.beam_counts == ref_grid.beam_counts
    # a wall hit by one beam stays occupied though another beam of the scan crosses it
    cells = trace_scan(
        (0.01, 0.01, 0.0), [1.0, 2.0], [0.0, 0.0], resolution_m=0.05, max_range_m=3.5
    )
    ci = 20 - cells.origin_cell[0]
    assert cells.codes[-cells.origin_cell[1], ci] == grid.CODE_OCCUPIED


@needs_kernel
def test_kernel_input_errors_name_the_problem() -> None:
    du, dv, hit = np.ones(3), np.ones(3), np.ones(3, bool)
    with pytest.raises(TypeError, match="du must be a 1-D float64"):
        fastcore.trace_cells(0.5, 0.5, du.astype(np.float32), dv, hit)
    with pytest.raises(TypeError, match="hit must be a 1-D bool"):
        fastcore.trace_cells(0.5, 0.5, du, dv, hit.astype(np.float64))
    with pytest.raises(ValueError, match="same length"):
        fastcore.trace_cells(0.5, 0.5, du, dv[:2], hit)
    with pytest.raises(ValueError, match="finite"):
        fastcore.trace_cells(0.5, 0.5, np.array([1.0, math.nan, 1.0]), dv, hit)
    with pytest.raises(ValueError, match="too large"):
        fastcore.trace_cells(0.5, 0.5, np.array([3e6, 0.0, 0.0]), dv, hit)
    cmin, rmin, codes = fastcore.trace_cells(0.5, 0.5, du, dv, hit) or (0, 0, None)
    assert (cmin, rmin) == (-1, -1)
    assert codes is not None
    np.testing.assert_array_equal(codes, [[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 2, 0], [0, 0, 0, 0]])
    assert codes.flags.writeable


# --------------------------------------------------------------------------------------------
# Kernel 3: one range round of the joint team filter
# --------------------------------------------------------------------------------------------


def _team(n: int, rng: np.random.Generator, spread: float = 0.05) -> TeamFilter:
    """A team of n robots with correlated poses, biases and scales (as after some rounds)."""
    poses = {
        r: (float(rng.uniform(-8, 8)), float(rng.uniform(-8, 8)), float(rng.uniform(-3, 3)))
        for r in range(n)
    }
    f = TeamFilter(poses, {r: np.diag([1e-3, 1e-3, 1e-4]) for r in range(n)})
    A = rng.normal(0.0, spread, (STATE * n, STATE * n))
    f.P = f.P + A @ A.T / (STATE * n)
    return f


def _assert_same_round(
    f: TeamFilter, args: tuple[Any, ...], consider: bool = False
) -> tuple[RoundResult, RoundResult]:
    """The round on both paths from copies of ``f``: same result, counters, state."""
    ref_f = copy.deepcopy(f)
    ref = _outcome(_reference, ref_f.update_ranges, *args, consider_peers=consider)
    fast = _outcome(f.update_ranges, *args, consider_peers=consider)
    if isinstance(ref, GeometryError):
        assert isinstance(fast, GeometryError)
        assert str(fast) == str(ref)
    else:
        assert fast == ref
    assert f.counters == ref_f.counters
    scale = float(np.max(np.abs(ref_f.P[np.isfinite(ref_f.P)])))
    np.testing.assert_allclose(f.x, ref_f.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(f.P, ref_f.P, rtol=0, atol=1e-12 * scale)
    np.testing.assert_array_equal(f.P, f.P.T)
    return fast, ref


@st.composite
def _rounds(draw: st.DrawFn) -> tuple[TeamFilter, tuple[Any, ...]]:
    n = draw(st.integers(2, 16))
    k = draw(st.integers(1, 10))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    f = _team(n, rng, draw(st.sampled_from([0.0, 0.05, 0.3])))
    me = int(rng.integers(n))
    # peers: mostly team members, some the mover itself or robots not in the team
    peers = [int(p) for p in rng.integers(0, n, k)]
    for j in np.flatnonzero(rng.random(k) < 0.15):
        peers[j] = int(rng.choice([-1, n, me]))
    error_m = draw(st.sampled_from([0.01, 0.3]))  # 0.3 m: steps > 5 cm relinearise
    truth = f.x.reshape(n, STATE)[:, :2] + rng.normal(0.0, error_m, (n, 2))
    moving = draw(st.booleans())
    off = rng.normal(0.0, 0.5, (k, 2)) if moving else np.zeros((k, 2))
    far = np.array([truth[p] if 0 <= p < n else (0.0, 0.0) for p in peers])
    sig = rng.uniform(0.01, 0.1, k)
    ranges = np.linalg.norm(truth[me] - far - off, axis=1) + rng.normal(0.0, 1.0, k) * sig
    nlos = rng.random(k) < draw(st.sampled_from([0.0, 0.3, 1.0]))
    ranges[nlos] += rng.uniform(0.5, 5.0, int(nlos.sum()))  # long: the gate refuses them
    bad = rng.random(k) < 0.1
    ranges[bad] = rng.choice([math.nan, -1.0, math.inf], int(bad.sum()))
    if draw(st.booleans()):
        sig[rng.random(k) < 0.1] = 0.0
    return f, (me, peers, ranges, sig, off if moving else None)


@needs_kernel
@given(_rounds())
def test_team_round_matches_python(problem: tuple[TeamFilter, tuple[Any, ...]]) -> None:
    f, args = problem
    me, peers, ranges, sig, offsets = args
    bases = [STATE * p if 0 <= p < len(f.ids) and p != me else -1 for p in peers]
    raw = fastcore.team_range_update(f.x, f.P, STATE * me, bases, ranges, sig, offsets, 10.83)
    assert raw is not None, "the kernel declined a well-formed round"
    _assert_same_round(f, args)
    # a second round from the updated state: the hand-over keeps agreeing
    _assert_same_round(f, args)


@needs_kernel
def test_team_round_gates_and_relinearises_as_python() -> None:
    rng = np.random.default_rng(11)
    f = _team(6, rng)
    truth = f.x.reshape(6, STATE)[:, :2].copy()
    # the mover is 0.4 m off with a prior that admits it: steps > 5 cm relinearise
    f.x[0:2] += 0.4
    f.P[0, 0] += 0.25
    f.P[1, 1] += 0.25
    peers = [1, 2, 3, 4, 5]
    off = rng.normal(0.0, 0.3, (5, 2))
    r = np.linalg.norm(truth[0] - truth[peers] - off, axis=1)
    r[2] += 4.0  # NLOS
    before = f.x[:2].copy()
    fast, _ = _assert_same_round(f, (0, peers, r, np.full(5, 0.03), off))
    assert fast == RoundResult(4, 1)
    assert np.max(np.abs(f.x[:2] - before)) > 0.3
    np.testing.assert_allclose(f.x[:2], truth[0], atol=0.02)


@needs_kernel
def test_team_round_declines_what_python_decides() -> None:
    rng = np.random.default_rng(5)
    f = _team(4, rng)
    x, P = f.x, f.P
    r = np.hypot(x[0] - x[[5, 10]], x[1] - x[[6, 11]])
    s, off = np.array([0.03, 0.03]), np.zeros((2, 2))
    good = fastcore.team_range_update(x, P, 0, [5, 10], r, s, off, 10.83)
    assert good is not None
    assert good.x is not None
    declined = [
        (x, P, 0, [5, 10], r, s[:1], off, 10.83),  # sigmas shorter than ranges
        (x, P, 0, [5, 10], r, s, off[:1], 10.83),  # offsets not (k, 2)
        (x, P, 0, [5, 10], r, s, np.zeros((2, 3)), 10.83),
        (x, P, 0, [5, 10], r[:, None], s, off, 10.83),  # 2-D ranges
        (x, P, 0, [5, 10], r.astype(np.float32), s, off, 10.83),  # another dtype
        (x, P, 0, [5], r, s, off, 10.83),  # peers and ranges disagree
        (x, P, 0, (5, 10), r, s, off, 10.83),  # peer bases not a list
        (x, P, 18, [5, 10], r, s, off, 10.83),  # mover block outside the state
        (x, P, 0, [5, 19], r, s, off, 10.83),  # peer block outside the state
        (x[:-1], P, 0, [5, 10], r, s, off, 10.83),  # mean and covariance disagree
        (x, np.asfortranarray(P + 0.01 * np.eye(20)[::-1]), 0, [5, 10], r, s, off, 10.83),
        (x, P, 0, [5] * 65, np.ones(65), np.ones(65), None, 10.83),  # > MAX_ANCHORS
    ]
    for args in declined:
        assert fastcore.team_range_update(*args) is None, args
    # through the filter: the Python path raises or decides exactly as before
    for args in [
        (0, [1, 2], r, s[:1], off),
        (0, [1, 2], r, s, np.zeros((3, 2))),
        (9, [1, 2], r, s, off),
        (0, [1, 2], r[:, None], s, off),
        (0, [1, 2], r.astype(np.float32), s.astype(np.float32), off),
        (0, [1, 2, 3], [2.0, 3.0, 2.5], [0.03] * 3, [(0.1, 0.0)] * 3),  # lists
        (0, [1] * 65, np.full(65, 2.0), np.full(65, 0.03), None),
    ]:
        _assert_same_round(f, args)
    for fn in (f.update_ranges, lambda *a: _reference(f.update_ranges, *a)):
        with pytest.raises(TypeError, match="unhashable"):
            fn(0, [1, [2]], r, s, off)
    # the consider (Schmidt) update stays in Python, and agrees with itself
    _assert_same_round(f, (0, [1, 2], r, s, off), consider=True)


@needs_kernel
def test_team_round_with_a_broken_covariance_is_left_to_python() -> None:
    f = TeamFilter({0: (0.0, 0.0, 0.0), 1: (3.0, 0.0, 0.0), 2: (0.0, 3.0, 0.0)},
                   dict.fromkeys(range(3), np.eye(3) * 1e-4))  # fmt: skip
    # an indefinite prior (x, y of the mover): S has a positive diagonal, so both ranges pass
    # the gate, but it is not positive definite; numpy's solve decides such a round
    f.P[0, 0] = f.P[1, 1] = 0.5
    f.P[0, 1] = f.P[1, 0] = 1.0
    r, s = np.array([3.0, 3.0]), np.array([0.03, 0.03])
    assert fastcore.team_range_update(f.x, f.P, 0, [5, 10], r, s, None, 10.83) is None
    fast, _ = _assert_same_round(f, (0, [1, 2], r, s, None))
    assert fast.used == 2
    r, s = np.array([2.0, 3.0]), np.array([0.03, 0.03])
    g = _team(3, np.random.default_rng(8))
    g.P[7, 3] = g.P[3, 7] = math.inf  # a non-finite result keeps the state on both paths
    x0 = g.x.copy()
    fast, _ = _assert_same_round(g, (0, [1, 2], r, s, None))
    assert fast.used == 0
    np.testing.assert_array_equal(g.x, x0)
