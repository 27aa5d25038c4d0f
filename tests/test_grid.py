"""teamd.grid: exact beam traversal, the scan model, tiles on the wire, merging, map files,
rendering and map comparison."""

from __future__ import annotations

import itertools
import math
import random
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from teamd.errors import ConfigError, GeometryError, WireError
from teamd.grid import (
    GridConfig,
    MergedGrid,
    OccupancyGrid,
    ScanCells,
    TruthGrid,
    classify_log_odds,
    compare_maps,
    decode_tile,
    encode_tile,
    iter_tiles,
    merge,
    trace_scan,
)
from teamd.mapio import read_map_server, write_map_server
from teamd.png import decode_png

RES = 0.05
STEP = 0.0625
ANGLES_360 = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)


def _cells(grid: OccupancyGrid) -> dict[tuple[int, int], float]:
    """Every non-zero cell as {(ci, cj): log-odds}."""
    out: dict[tuple[int, int], float] = {}
    t = grid.config.tile_cells
    for (tx, ty), tile in grid.tiles.items():
        for r, c in zip(*np.nonzero(tile), strict=True):
            out[(tx * t + int(c), ty * t + int(r))] = float(tile[r, c])
    return out


def _reference_cells(
    x: float, y: float, phi: float, length: float, res: float
) -> tuple[list[tuple[int, int]], bool]:
    """Classic sequential Amanatides–Woo traversal of one segment, in cell units.

    Returns the visited cells and whether the segment passes within rounding of a lattice
    corner or ends on a grid line (where either neighbouring cell is a correct answer).
    """
    u0, v0 = x / res, y / res
    du, dv = length * math.cos(phi) / res, length * math.sin(phi) / res
    u1, v1 = u0 + du, v0 + dv
    ci, cj = math.floor(u0), math.floor(v0)
    ei, ej = math.floor(u1), math.floor(v1)
    near_line = any(abs(w - round(w)) < 1e-7 for w in (u0, v0, u1, v1))
    step_i = 1 if du > 0 else -1
    step_j = 1 if dv > 0 else -1
    t_max_i = ((ci + (step_i > 0)) - u0) / du if du != 0 else math.inf
    t_max_j = ((cj + (step_j > 0)) - v0) / dv if dv != 0 else math.inf
    t_delta_i = abs(1.0 / du) if du != 0 else math.inf
    t_delta_j = abs(1.0 / dv) if dv != 0 else math.inf
    cells = [(ci, cj)]
    ambiguous = near_line
    for _ in range(abs(ei - ci) + abs(ej - cj)):
        if abs(t_max_i - t_max_j) < 1e-9:
            ambiguous = True
        if t_max_i < t_max_j:
            ci += step_i
            t_max_i += t_delta_i
        else:
            cj += step_j
            t_max_j += t_delta_j
        cells.append((ci, cj))
    return cells, ambiguous or cells[-1] != (ei, ej)


# --- known geometry ---------------------------------------------------------------------------


def test_beam_along_x_frees_cells_before_endpoint_and_marks_it() -> None:
    grid = OccupancyGrid()
    touched = grid.integrate_scan((0.025, 0.025, 0.0), np.array([1.0]), np.array([0.0]), 3.5)
    # Endpoint x = 1.025 m lies in cell 20; cells 0..19 of row 0 were crossed.
    assert touched == 21
    cells = _cells(grid)
    assert cells == {**{(i, 0): -0.375 for i in range(20)}, (20, 0): 0.875}
    assert grid.explored_area_m2() == pytest.approx(21 * RES**2)
    assert grid.beam_counts.hits == 1


def test_beam_along_minus_y_in_negative_coordinates() -> None:
    grid = OccupancyGrid()
    grid.integrate_scan((-3.01, -2.01, -math.pi / 2), np.array([0.5]), np.array([0.0]), 3.5)
    cells = _cells(grid)
    # Start y = -2.01 → cj = -41; endpoint y = -2.51 → cj = -51; column floor(-3.01/0.05) = -61.
    assert cells[(-61, -51)] == 0.875
    assert sorted(j for (_, j), v in cells.items() if v < 0) == list(range(-50, -40))
    assert {i for i, _ in cells} == {-61}
    assert set(grid.tiles) == {(-1, -1)}
    dense, origin = grid.to_dense()
    assert dense.shape == (64, 64)
    assert origin == pytest.approx((-64 * RES, -64 * RES))


def test_diagonal_beam_visits_a_4_connected_chain() -> None:
    cells = trace_scan((0.012, 0.031, 0.3), [2.0], [0.0], resolution_m=RES, max_range_m=3.5)
    ci0, cj0 = cells.origin_cell
    visited = {(ci0 + int(c), cj0 + int(r)) for r, c in zip(*np.nonzero(cells.codes), strict=True)}
    reference, ambiguous = _reference_cells(0.012, 0.031, 0.3, 2.0, RES)
    assert not ambiguous
    assert visited == set(reference)
    assert len(reference) == len(set(reference))  # no cell twice along a ray
    for a, b in itertools.pairwise(reference):
        assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1


@given(
    x=st.floats(-20.0, 20.0),
    y=st.floats(-20.0, 20.0),
    theta=st.floats(-math.pi, math.pi),
    beams=st.lists(
        st.tuples(st.floats(-math.pi, math.pi), st.floats(0.01, 3.4)), min_size=1, max_size=8
    ),
)
def test_vectorised_traversal_equals_sequential_amanatides_woo(
    x: float, y: float, theta: float, beams: list[tuple[float, float]]
) -> None:
    # Offsets keep hypothesis's round numbers off the grid lines (those cases are ambiguous).
    x, y = x + 0.001234567, y - 0.002345678
    beams = [(a + 1.3e-5, r + 0.000987) for a, r in beams]
    angles = np.array([a for a, _ in beams])
    ranges = np.array([r for _, r in beams])
    cells = trace_scan((x, y, theta), ranges, angles, resolution_m=RES, max_range_m=3.5)
    free: set[tuple[int, int]] = set()
    occupied: set[tuple[int, int]] = set()
    for angle, rng in beams:
        ref, ambiguous = _reference_cells(x, y, theta + angle, rng, RES)
        assume(not ambiguous)
        free.update(ref)
        occupied.add(ref[-1])
    ci0, cj0 = cells.origin_cell
    got_free = {(ci0 + int(c), cj0 + int(r)) for r, c in zip(*np.nonzero(cells.free), strict=True)}
    got_occ = {
        (ci0 + int(c), cj0 + int(r)) for r, c in zip(*np.nonzero(cells.occupied), strict=True)
    }
    assert got_occ == occupied
    assert got_free == free - occupied


# --- the reading rules ------------------------------------------------------------------------


def test_max_range_and_no_return_clear_but_mark_nothing() -> None:
    grid = OccupancyGrid()
    ranges = np.array([3.5, 7.0, np.inf, np.nan])
    angles = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2])
    grid.integrate_scan((0.025, 0.025, 0.0), ranges, angles, 3.5)
    values = np.array(list(_cells(grid).values()))
    assert values.size > 0
    assert np.all(values == -0.375)
    assert grid.beam_counts.no_return == 4
    # Along +x free space reaches the max-range cell (3.525 m → cell 70) and stops there.
    probe = np.array([[3.4, 0.025], [3.52, 0.025], [3.6, 0.025], [0.025, -3.4], [-3.4, 0.025]])
    np.testing.assert_array_equal(grid.log_odds_at(probe), [-0.375, -0.375, 0.0, -0.375, -0.375])


def test_negative_minus_inf_zero_and_too_short_ranges_are_skipped_and_counted() -> None:
    grid = OccupancyGrid()
    ranges = np.array([-1.0, -np.inf, 0.0, 0.05, 1.0, 2.0])
    angles = np.array([0.0, 0.5, 1.0, 1.5, 2.0, np.nan])
    touched = grid.integrate_scan((1.0, 1.0, 0.0), ranges, angles, 3.5, min_range=0.12)
    # Only the 1.0 m beam at angle 2.0 rad counts; the 2.0 m beam has a NaN angle.
    assert grid.beam_counts.hits == 1
    assert grid.beam_counts.skipped == 5
    assert touched == sum(1 for _ in _cells(grid))
    assert sum(1 for v in _cells(grid).values() if v > 0) == 1
    assert not np.isnan(grid.to_dense()[0]).any()


def test_nothing_usable_leaves_the_grid_untouched() -> None:
    grid = OccupancyGrid()
    assert grid.integrate_scan((0.0, 0.0, 0.0), np.array([np.nan]), np.array([np.nan]), 3.5) == 0
    assert grid.integrate_scan((0.0, 0.0, 0.0), np.zeros(0), np.zeros(0), 3.5) == 0
    assert grid.tiles == {}
    assert grid.pop_dirty() == set()


@pytest.mark.parametrize(
    ("pose", "ranges", "angles", "max_range", "min_range", "message"),
    [
        ((math.nan, 0.0, 0.0), [1.0], [0.0], 3.5, 0.0, "pose must be finite"),
        ((0.0, 0.0, math.inf), [1.0], [0.0], 3.5, 0.0, "pose must be finite"),
        ((0.0, 0.0, 0.0), [1.0, 2.0], [0.0], 3.5, 0.0, "must match"),
        ((0.0, 0.0, 0.0), [[1.0]], [[0.0]], 3.5, 0.0, "must match"),
        ((0.0, 0.0, 0.0), [1.0], [0.0], 0.0, 0.0, "max_range"),
        ((0.0, 0.0, 0.0), [1.0], [0.0], math.nan, 0.0, "max_range"),
        ((0.0, 0.0, 0.0), [1.0], [0.0], 3.5, 3.5, "min_range"),
        ((0.0, 0.0, 0.0), [1.0], [0.0], 1e6, 0.0, "too many"),
    ],
)
def test_bad_scan_arguments_raise_geometry_error(
    pose: tuple[float, float, float],
    ranges: list[float],
    angles: list[float],
    max_range: float,
    min_range: float,
    message: str,
) -> None:
    with pytest.raises(GeometryError, match=message):
        OccupancyGrid().integrate_scan(
            pose, np.array(ranges), np.array(angles), max_range, min_range
        )


def test_log_odds_clamp_and_saturation_stops_versions() -> None:
    grid = OccupancyGrid()
    ranges = np.full(360, 1.0)
    pose = (0.51, 0.52, 0.0)
    for _ in range(40):
        grid.integrate_scan(pose, ranges, ANGLES_360, 3.5)
    values = np.array(list(_cells(grid).values()))
    assert values.min() == -4.0
    assert values.max() == 4.0
    grid.pop_dirty()
    versions = grid.versions()
    grid.integrate_scan(pose, ranges, ANGLES_360, 3.5)
    assert grid.pop_dirty() == set()  # nothing changed: nothing to publish
    assert grid.versions() == versions


def test_dirty_set_and_versions_track_changed_tiles() -> None:
    grid = OccupancyGrid()
    grid.integrate_scan((0.1, 0.1, 0.0), np.array([1.0, 1.0]), np.array([0.0, math.pi]), 3.5)
    # From x = 0.1 m, +x stays in tile (0, 0) and -x reaches x = -0.9 m, tile (-1, 0).
    assert grid.pop_dirty() == {(0, 0), (-1, 0)}
    assert grid.pop_dirty() == set()
    assert grid.version((0, 0)) == 1
    assert grid.version((5, 5)) == 0
    grid.integrate_scan((0.1, 0.1, 0.0), np.array([1.0]), np.array([0.0]), 3.5)
    assert grid.pop_dirty() == {(0, 0)}
    assert grid.version((0, 0)) == 2
    assert grid.version((-1, 0)) == 1


def test_map_grows_in_every_direction_without_touching_old_tiles() -> None:
    grid = OccupancyGrid()
    grid.integrate_scan((0.5, 0.5, 0.0), np.array([1.0]), np.array([0.0]), 3.5)
    first = grid.tiles[(0, 0)]
    for x, y in [(-30.0, -40.0), (25.0, -3.0), (-7.0, 33.0)]:
        grid.integrate_scan((x, y, 0.0), np.array([2.0]), np.array([1.0]), 3.5)
    assert grid.tiles[(0, 0)] is first
    keys = set(grid.tiles)
    assert (-10, -13) in keys  # x = -30 m → ci -600 → tx -10; y -40 → cj -800 → ty -13
    dense, (x0, y0) = grid.to_dense()
    assert x0 <= -30.0
    assert y0 <= -40.0
    assert dense.shape[1] * RES >= 55.0
    # The dense array holds the same cells at the same places as the tiles.
    ci, cj = grid.cell_of(-30.0, -40.0)
    r, c = cj - round(y0 / RES), ci - round(x0 / RES)
    assert dense[r, c] == grid.log_odds_at([[-30.0, -40.0]])[0] == -0.375


# --- splitting a scan -------------------------------------------------------------------------

_ranges = st.one_of(
    st.floats(0.0, 4.0),
    st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 3.5, 0.0]),
)


@given(
    pose=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi)),
    ranges=st.lists(_ranges, min_size=1, max_size=40),
    cuts=st.lists(st.integers(0, 40), max_size=3),
    seed=st.integers(0, 2**32 - 1),
)
def test_scan_in_parts_equals_scan_whole(
    pose: tuple[float, float, float], ranges: list[float], cuts: list[int], seed: int
) -> None:
    n = len(ranges)
    angles = np.random.default_rng(seed).uniform(-math.pi, math.pi, n)
    r = np.array(ranges)
    whole = OccupancyGrid()
    touched = whole.integrate_scan(pose, r, angles, 3.5, 0.1)

    bounds = sorted({0, n, *(c % (n + 1) for c in cuts)})
    parts = ScanCells.empty()
    split = OccupancyGrid()
    for a, b in itertools.pairwise(bounds):
        parts = parts.union(split.trace_scan(pose, r[a:b], angles[a:b], 3.5, 0.1))
    assert split.apply(parts) == touched
    assert split.same_cells(whole)
    assert split.versions() == whole.versions()
    assert split.beam_counts == whole.beam_counts

    order = np.random.default_rng(seed + 1).permutation(n)
    shuffled = OccupancyGrid()
    shuffled.integrate_scan(pose, r[order], angles[order], 3.5, 0.1)
    assert shuffled.same_cells(whole)


def test_sequential_halves_count_shared_cells_twice() -> None:
    # Documented behaviour: the dedupe unit is one integrate_scan call.
    whole, halves = OccupancyGrid(), OccupancyGrid()
    ranges = np.full(4, 1.0)
    angles = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2])
    whole.integrate_scan((0.025, 0.025, 0.0), ranges, angles, 3.5)
    halves.integrate_scan((0.025, 0.025, 0.0), ranges[:2], angles[:2], 3.5)
    halves.integrate_scan((0.025, 0.025, 0.0), ranges[2:], angles[2:], 3.5)
    assert _cells(whole)[(0, 0)] == -0.375
    assert _cells(halves)[(0, 0)] == -0.75
    assert {k: v for k, v in _cells(halves).items() if k != (0, 0)} == {
        k: v for k, v in _cells(whole).items() if k != (0, 0)
    }


# --- tile wire format -------------------------------------------------------------------------

_tiles = hnp.arrays(np.int8, (64, 64), elements=st.integers(-64, 64)).map(
    lambda units: units.astype(np.float32) * np.float32(STEP)
)


@given(tile=_tiles)
def test_tile_encoding_round_trips_bit_exactly(tile: np.ndarray) -> None:
    data = encode_tile(tile)
    back = decode_tile(data)
    assert back.dtype == np.float32
    assert back.tobytes() == tile.tobytes()
    assert encode_tile(back) == data


def test_grid_tiles_round_trip_and_compress() -> None:
    grid = OccupancyGrid()
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-3, 3))
        grid.integrate_scan(pose, rng.uniform(0.2, 4.0, 360), ANGLES_360, 3.5, 0.12)
    sizes = []
    for key in grid.tiles:
        data = grid.encode_tile(key)
        sizes.append(len(data))
        np.testing.assert_array_equal(OccupancyGrid.decode_tile(data), grid.tiles[key])
        assert encode_tile(decode_tile(data)) == data
    assert max(sizes) < 64 * 64  # smaller than raw int8
    assert grid.encode_tile((99, 99)) == encode_tile(np.zeros((64, 64), np.float32))


def test_encode_rejects_off_lattice_values() -> None:
    tile = np.zeros((64, 64), np.float32)
    tile[3, 4] = 0.1
    with pytest.raises(GeometryError, match="lattice"):
        encode_tile(tile)
    with pytest.raises(GeometryError, match="square"):
        encode_tile(np.zeros((4, 8), np.float32))


@given(position=st.integers(6, 200), flip=st.integers(1, 255))
def test_any_corrupted_stream_byte_is_a_wire_error(position: int, flip: int) -> None:
    grid = OccupancyGrid()
    grid.integrate_scan((0.3, 0.3, 0.0), np.full(360, 2.0), ANGLES_360, 3.5)
    data = bytearray(grid.encode_tile((0, 0)))
    assume(position < len(data))
    data[position] ^= flip
    with pytest.raises(WireError):
        decode_tile(bytes(data))


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"", "truncated"),
        (b"TG\x01", "truncated"),
        (b"XX\x01\x04\x00\x40" + zlib.compress(bytes(4096)), "magic"),
        (b"TG\x02\x04\x00\x40" + zlib.compress(bytes(4096)), "version 2"),
        (b"TG\x01\x04\x00\x20" + zlib.compress(bytes(1024)), "32 cells"),
        (b"TG\x01\x10\x00\x40" + zlib.compress(bytes(4096)), "exponent 16"),
        (b"TG\x01\x04\x00\x40" + zlib.compress(bytes(4095)), "inflated to 4095"),
        (b"TG\x01\x04\x00\x40" + zlib.compress(bytes(10**5)), "inflated to 4097"),  # a bomb
        (b"TG\x01\x04\x00\x40" + zlib.compress(bytes(4096)) + b"x", "trailing=1"),
        (b"TG\x01\x04\x00\x40" + zlib.compress(bytes(4096))[:-3], "complete=False"),
        (b"TG\x01\x04\x00\x40" + bytes(5000), "oversized"),
        (b"TG\x01\x04\x00\x40" + zlib.compress(b"\x80" * 4096), "-128"),
    ],
)
def test_bad_tile_bytes_name_the_problem(payload: bytes, message: str) -> None:
    with pytest.raises(WireError, match=message):
        decode_tile(payload)


def test_decode_rejects_non_bytes() -> None:
    with pytest.raises(WireError, match="bytes"):
        decode_tile("TG")  # type: ignore[arg-type]


# --- merging ----------------------------------------------------------------------------------


def _robot_grids(seed: int, n_robots: int = 3, n_scans: int = 6) -> dict[str, OccupancyGrid]:
    grids = {}
    for i in range(n_robots):
        rng = np.random.default_rng([seed, i])  # per robot, so fewer scans give a prefix
        grid = OccupancyGrid()
        for _ in range(n_scans):
            pose = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-3, 3))
            grid.integrate_scan(pose, rng.uniform(0.3, 4.0, 90), ANGLES_360[::4], 3.5, 0.12)
        grids[f"robot{i}"] = grid
    return grids


def _messages(
    seed: int,
) -> tuple[dict[str, OccupancyGrid], list[tuple[str, tuple[int, int], int, bytes]]]:
    """Every robot's tiles at an old and the final version, with duplicates."""
    grids = _robot_grids(seed)
    old = _robot_grids(seed, n_scans=3)  # the same robots earlier on
    msgs = []
    for name, grid in grids.items():
        for key in grid.tiles:
            msgs.append((name, key, grid.version(key), grid.encode_tile(key)))
            msgs.append((name, key, grid.version(key), grid.encode_tile(key)))
        for key in old[name].tiles:
            if old[name].version(key) < grid.version(key):
                msgs.append((name, key, old[name].version(key), old[name].encode_tile(key)))
    return grids, msgs


@settings(max_examples=30)
@given(seed=st.integers(0, 1000), order=st.randoms(use_true_random=False))
def test_merge_is_order_independent_and_idempotent(seed: int, order: random.Random) -> None:
    grids, msgs = _messages(seed)
    reference = merge(grids.values())

    sink = MergedGrid()
    shuffled = list(msgs)
    order.shuffle(shuffled)
    for msg in shuffled:
        sink.apply(*msg)
    assert sink.merged().same_cells(reference)
    assert sink.holdings() == {n: g.versions() for n, g in grids.items()}

    # Receiving everything again, or any older version, changes nothing.
    before = sink.merged()
    assert not any(sink.apply(*msg) for msg in msgs)
    assert sink.merged().same_cells(before)


def test_merged_sink_equals_merge_of_in_memory_maps_exactly() -> None:
    grids = _robot_grids(7)
    sink = MergedGrid()
    for name, grid in grids.items():
        for key, version, data in iter_tiles(grid):
            assert sink.apply(name, key, version, data)
    fused = sink.merged()
    # By hand: sum of the robots' log-odds, clamped once.
    keys = set().union(*(g.tiles for g in grids.values()))
    for key in keys:
        total = sum(
            (g.tiles[key].astype(np.float64) if key in g.tiles else 0.0) for g in grids.values()
        )
        expected = np.clip(total, -4.0, 4.0).astype(np.float32)
        got = fused.tiles.get(key, np.zeros((64, 64), np.float32))
        np.testing.assert_array_equal(got, expected)
    assert fused.same_cells(merge(grids.values()))


def test_merge_sums_then_clamps_once() -> None:
    a, b, c = (np.zeros((64, 64), np.float32) for _ in range(3))
    a[0, 0], b[0, 0], c[0, 0] = 3.0, 3.0, -3.0
    a[0, 1], b[0, 1] = 3.0, -1.0
    fused = merge([{(0, 0): a}, {(0, 0): b}, {(0, 0): c}])
    assert fused.tiles[(0, 0)][0, 0] == 3.0  # 3 + 3 - 3, not clamp(6) - 3 = 1
    assert fused.tiles[(0, 0)][0, 1] == 2.0
    assert merge([{(0, 0): a}, {(0, 0): a}, {(0, 0): a}]).tiles[(0, 0)][0, 0] == 4.0
    for perm in ([c, b, a], [b, c, a]):
        assert merge([{(0, 0): t} for t in perm]).same_cells(fused)


def test_sink_replaces_a_robots_tile_with_its_newer_version() -> None:
    sink = MergedGrid()
    t1 = np.zeros((64, 64), np.float32)
    t1[5, 5] = 1.0
    t2 = np.zeros((64, 64), np.float32)
    t2[5, 5] = -2.0
    assert sink.apply("r0", (0, 0), 1, encode_tile(t1))
    assert sink.apply("r1", (0, 0), 4, t1)
    assert sink.merged().tiles[(0, 0)][5, 5] == 2.0
    assert sink.apply("r0", (0, 0), 2, encode_tile(t2))
    assert sink.merged().tiles[(0, 0)][5, 5] == -1.0
    assert not sink.apply("r0", (0, 0), 1, encode_tile(t1))  # stale: ignored
    assert not sink.apply("r0", (0, 0), 2, encode_tile(t1))  # same version: ignored
    assert sink.merged().tiles[(0, 0)][5, 5] == -1.0
    assert sink.holdings() == {"r0": {(0, 0): 2}, "r1": {(0, 0): 4}}
    assert sink.pop_dirty() == {(0, 0)}
    assert sink.merged().version((0, 0)) == 3


@settings(max_examples=25)
@given(seed=st.integers(0, 1000), picks=st.lists(st.integers(0, 2**16), min_size=3, max_size=3))
def test_join_is_commutative_associative_idempotent(seed: int, picks: list[int]) -> None:
    # Three sinks, each having heard a different random subset of the same robots' messages.
    _, msgs = _messages(seed)
    sinks = []
    for pick in picks:
        keep = np.random.default_rng(pick).random(len(msgs)) < 0.5
        sink = MergedGrid()
        for msg, kept in zip(msgs, keep, strict=True):
            if kept:
                sink.apply(*msg)
        sinks.append(sink)

    def joined(*parts: MergedGrid) -> MergedGrid:
        out = MergedGrid()
        for part in parts:
            out.join(part)
        return out

    a, b, c = sinks
    ab_c = joined(joined(a, b), c)
    for other in (joined(a, joined(b, c)), joined(c, b, a), joined(ab_c, ab_c, a)):
        assert other.holdings() == ab_c.holdings()
        assert other.merged().same_cells(ab_c.merged())
    assert joined(a, b).merged().same_cells(joined(b, a).merged())


@pytest.mark.parametrize(
    ("key", "version", "data", "message"),
    [
        ((0, 0), -1, np.zeros((64, 64)), "version"),
        ((0, 0), True, np.zeros((64, 64)), "version"),
        ((0,), 1, np.zeros((64, 64)), "key"),
        ((0, 0), 1, np.zeros((32, 32)), r"\(64, 64\)"),
        ((0, 0), 1, np.full((64, 64), 0.1), "multiples"),
        ((0, 0), 1, np.full((64, 64), np.nan), "multiples"),
        ((0, 0), 1, np.full((64, 64), 9.0), "127"),
        ((0, 0), 1, b"junk", "truncated"),
        ((0, 0), 1, encode_tile(np.zeros((64, 64), np.float32), step_exponent=3), "step"),
    ],
)
def test_sink_rejects_bad_tiles(
    key: tuple[int, ...], version: int, data: object, message: str
) -> None:
    sink = MergedGrid()
    with pytest.raises(WireError, match=message):
        sink.apply("r0", key, version, data)  # type: ignore[arg-type]
    assert sink.holdings() == {}


# --- configuration ----------------------------------------------------------------------------


def test_config_snaps_log_odds_to_the_lattice() -> None:
    cfg = GridConfig(l_free=-0.4, l_occ=0.85)
    assert (cfg.l_free, cfg.l_occ) == (-0.375, 0.875)
    assert cfg.step_exponent == 4
    assert GridConfig(log_odds_step=0.03125, l_min=-3.5, l_max=3.5).step_exponent == 5


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"resolution_m": 0.0}, "resolution_m"),
        ({"resolution_m": math.nan}, "resolution_m"),
        ({"tile_cells": 2}, "tile_cells"),
        ({"log_odds_step": 0.1}, "2\\*\\*-k"),
        ({"l_max": 9.0}, "127 steps"),
        ({"l_free": 0.01}, "l_free < 0"),
        ({"l_occ": 5.0}, "l_occ <= l_max"),
        ({"l_min": math.inf}, "finite"),
        ({"occupied_probability": 0.4}, "occupied_probability"),
    ],
)
def test_bad_config_is_a_config_error(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        GridConfig(**kwargs)  # type: ignore[arg-type]


def test_set_tile_validates() -> None:
    grid = OccupancyGrid()
    with pytest.raises(GeometryError, match="within"):
        grid.set_tile((0, 0), np.full((64, 64), 4.0625))
    with pytest.raises(GeometryError, match="multiples"):
        grid.set_tile((0, 0), np.full((64, 64), 0.3))
    assert not grid.set_tile((0, 0), np.zeros((64, 64)))  # all unknown: nothing stored
    assert grid.set_tile((0, 0), np.full((64, 64), 1.5))
    assert not grid.set_tile((0, 0), np.full((64, 64), 1.5))
    assert grid.version((0, 0)) == 1


# --- map files and images ---------------------------------------------------------------------


def test_map_server_round_trip(tmp_path: Path) -> None:
    grid = OccupancyGrid()
    rng = np.random.default_rng(11)
    for _ in range(10):
        pose = (rng.uniform(-4, -1), rng.uniform(-1, 2), rng.uniform(-3, 3))
        grid.integrate_scan(pose, rng.uniform(0.3, 4.0, 360), ANGLES_360, 3.5, 0.12)
    pgm = grid.save_map_server(tmp_path / "map.yaml")
    assert pgm.exists()
    loaded = OccupancyGrid.load_map_server(tmp_path / "map.yaml")
    bounds = grid.bounds_cells(crop=True)
    assert bounds is not None
    occ = classify_log_odds(grid.window(*bounds), grid.config)
    assert set(np.unique(occ).tolist()) == {-1, 0, 100}
    np.testing.assert_array_equal(classify_log_odds(loaded.window(*bounds), loaded.config), occ)
    origin = (bounds[0] * RES, bounds[1] * RES)
    image = read_map_server(tmp_path / "map.yaml")
    assert image.origin[:2] == pytest.approx(origin)
    np.testing.assert_array_equal(image.occupancy, occ)


def test_load_map_with_off_lattice_origin_resamples_by_world_position(tmp_path: Path) -> None:
    occ = np.zeros((4, 6), np.int8)
    occ[1, 2] = 100  # centre x = 1.013 + 2.5 * 0.05 = 1.138, y = -0.51 + 1.5 * 0.05 = -0.435
    occ[3, 5] = -1
    write_map_server(tmp_path / "m.yaml", occ, 0.05, (1.013, -0.51))
    grid = OccupancyGrid.load_map_server(tmp_path / "m.yaml")
    assert grid.log_odds_at([[1.138, -0.435]])[0] == 4.0
    assert grid.log_odds_at([[1.04, -0.49]])[0] == -4.0
    assert grid.log_odds_at([[0.9, -0.49]])[0] == 0.0  # outside the map


def test_render_png_is_a_valid_png_with_overlays(tmp_path: Path) -> None:
    grid = OccupancyGrid()
    grid.integrate_scan((0.025, 0.025, 0.0), np.array([1.0]), np.array([0.0]), 3.5)
    truth = TruthGrid(np.ones((1, 1), bool), RES, origin_xy=(0.0, 0.5))  # a wall cell at y 0.5
    path = tmp_path / "map.png"
    grid.render_png(
        path, trajectories={"r0": np.array([[0.0, 0.22], [1.0, 0.22]])}, truth=truth, margin_m=0.12
    )
    image = decode_png(path.read_bytes())
    # Cells: x 0..20 (map) and y 0..10 (truth), plus ceil(0.12 / 0.05) = 3 cells of margin.
    assert image.shape == (11 + 6, 21 + 6, 3)
    assert image.dtype == np.uint8

    def pixel(x: float, y: float) -> tuple[int, ...]:
        col = math.floor(x / RES) + 3
        row = image.shape[0] - 1 - (math.floor(y / RES) + 3)
        return tuple(int(v) for v in image[row, col])

    assert pixel(1.025, 0.025) == (0, 0, 0)  # the endpoint: occupied, black
    assert pixel(0.5, 0.025) == (254, 254, 254)  # one free observation classifies "free"
    assert pixel(0.025, 0.525) == (255, 0, 0)  # the truth wall
    assert pixel(0.5, 0.225) == (31, 119, 180)  # the trajectory
    assert pixel(-0.075, 0.6) == (205, 205, 205)


def test_render_scales_and_grey_levels_match_map_saver(tmp_path: Path) -> None:
    grid = OccupancyGrid()
    for _ in range(4):
        grid.integrate_scan((0.025, 0.025, 0.0), np.array([0.5]), np.array([0.0]), 3.5)
    image = grid.render(scale=3, margin_m=0.0)
    assert image.shape == (3, 33, 3)
    assert set(np.unique(image).tolist()) == {0, 254}
    grid.render_png(tmp_path / "x.png", scale=2)
    assert decode_png((tmp_path / "x.png").read_bytes()).shape[0] % 2 == 0
    with pytest.raises(GeometryError, match="scale"):
        grid.render(scale=0)
    with pytest.raises(GeometryError, match=r"\(n, 2\)"):
        grid.render(trajectories={"bad": np.zeros((3, 3))})


# --- map comparison ---------------------------------------------------------------------------


def _wall_world(offset_cells: int) -> tuple[OccupancyGrid, np.ndarray]:
    truth = np.zeros((40, 40), bool)
    truth[:, 10] = True
    est = np.full((40, 40), -4.0, np.float32)
    est[:, 10 + offset_cells] = 4.0
    return OccupancyGrid.from_dense(est, origin_xy=(-1.0, -1.0)), truth


def test_compare_identical_maps_has_zero_error() -> None:
    grid, truth = _wall_world(0)
    err = compare_maps(grid, truth, RES, (-1.0, -1.0))
    assert err.absolute_pixel_error == 0
    assert err.normalised == 0.0
    assert err.occupied_f1 == 1.0
    assert err.coverage == 1.0
    assert err.confusion.tolist() == [[0, 0, 0], [0, 1560, 0], [0, 0, 40]]


def test_compare_a_one_cell_offset_costs_two_pixels_per_wall_cell() -> None:
    grid, truth = _wall_world(1)
    err = compare_maps(grid, truth, RES, (-1.0, -1.0))
    assert err.absolute_pixel_error == 80
    assert err.normalised == pytest.approx(80 / 1600)
    assert err.known_error == pytest.approx(80 / 1600)
    assert err.occupied_f1 == 0.0
    within = compare_maps(grid, truth, RES, (-1.0, -1.0), tolerance_m=RES)
    assert within.absolute_pixel_error == 80
    assert within.occupied_f1 == 1.0


def test_compare_counts_unknown_cells_as_errors_against_known_truth() -> None:
    truth = np.zeros((40, 40), bool)
    truth[:, 10] = True
    est = np.full((40, 40), -4.0, np.float32)
    est[:, 10] = 4.0
    est[20:, :] = 0.0  # the upper half was never observed
    grid = OccupancyGrid.from_dense(est, origin_xy=(-1.0, -1.0))
    err = compare_maps(grid, TruthGrid(truth, RES, (-1.0, -1.0)))
    assert err.absolute_pixel_error == 800
    assert err.coverage == 0.5
    assert err.known_error == 0.0
    assert err.occupied_recall == 0.5
    assert err.occupied_precision == 1.0
    # Where the truth itself is unknown (inside rock), an unknown estimate is right.
    rock = TruthGrid(truth, RES, (-1.0, -1.0), free=np.zeros_like(truth))
    err_rock = compare_maps(grid, rock)
    assert err_rock.confusion[0, 0] == 780  # truth-unknown, estimate-unknown: correct
    assert err_rock.absolute_pixel_error == 780 + 20


def test_compare_aligns_by_world_position_across_resolutions() -> None:
    # Truth at 0.1 m over x, y in [0, 2); the estimate at 0.05 m with its wall at x = 1.0..1.1.
    truth = np.zeros((20, 20), bool)
    truth[:, 10] = True
    est = np.full((40, 40), -4.0, np.float32)
    est[:, 20:22] = 4.0
    grid = OccupancyGrid.from_dense(est)
    err = compare_maps(grid, truth, 0.1, (0.0, 0.0))
    assert err.absolute_pixel_error == 0
    # Truth shifted by one of its cells: its wall is now at x = 1.1..1.2. Wrong: the column
    # the estimate's wall falls in, the truth wall column, and the last column (x 2.0..2.1,
    # outside the estimate: unknown against free), 20 cells each.
    shifted = compare_maps(grid, truth, 0.1, (0.1, 0.0))
    assert shifted.absolute_pixel_error == 60


def test_compare_empty_estimate_and_bad_truth() -> None:
    truth = np.zeros((5, 5), bool)
    truth[2, 2] = True
    err = compare_maps(OccupancyGrid(), truth, RES, (0.0, 0.0))
    assert err.absolute_pixel_error == 25
    assert err.occupied_f1 == 0.0
    assert err.known_error == 0.0
    with pytest.raises(GeometryError, match="resolution_m and origin_xy"):
        compare_maps(OccupancyGrid(), truth)
    with pytest.raises(GeometryError, match="non-empty"):
        TruthGrid(np.zeros((0, 3), bool), RES)
    with pytest.raises(GeometryError, match="tolerance"):
        compare_maps(OccupancyGrid(), truth, RES, (0.0, 0.0), tolerance_m=-1.0)
