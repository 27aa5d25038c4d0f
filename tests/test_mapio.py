"""ROS map_server YAML + PGM I/O: round-trips, orientation, the threshold rule, bad files."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from teamd.errors import ConfigError
from teamd.mapio import (
    classify_pixels,
    read_map_server,
    read_pgm,
    write_map_server,
    write_pgm,
)
from teamd.png import decode_png, encode_png, read_png, write_png

_YAML = """\
image: {image}
resolution: 0.05
origin: [-10.0, -5.5, 0.0]
negate: {negate}
occupied_thresh: 0.65
free_thresh: 0.196
"""


def _write_map(tmp_path: Path, pixels_top_first: np.ndarray, *, negate: int = 0) -> Path:
    write_pgm(tmp_path / "m.pgm", pixels_top_first.astype(np.uint8))
    path = tmp_path / "m.yaml"
    path.write_text(_YAML.format(image="m.pgm", negate=negate))
    return path


def test_round_trip_keeps_values_resolution_origin(tmp_path: Path) -> None:
    occ = np.array([[-1, 0, 100, 0], [100, 100, -1, 0], [0, 0, 0, -1]], dtype=np.int8)
    pgm = write_map_server(tmp_path / "map.yaml", occ, 0.05, (-3.275, 12.125))
    assert pgm == tmp_path / "map.pgm"
    m = read_map_server(tmp_path / "map.yaml")
    np.testing.assert_array_equal(m.occupancy, occ)
    assert m.occupancy.dtype == np.int8
    assert m.resolution_m == 0.05
    assert m.origin == (-3.275, 12.125, 0.0)
    assert m.negate is False
    assert (m.occupied_thresh, m.free_thresh) == (0.65, 0.196)
    assert m.image_path == pgm


@given(
    occ=hnp.arrays(
        np.int8,
        hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=12),
        elements=st.sampled_from([-1, 0, 100]),
    ),
    resolution_m=st.floats(1e-3, 10.0),
    origin=st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)),
)
def test_round_trip_property(
    tmp_path_factory: pytest.TempPathFactory,
    occ: np.ndarray,
    resolution_m: float,
    origin: tuple[float, float],
) -> None:
    path = tmp_path_factory.mktemp("rt") / "map.yaml"
    write_map_server(path, occ, resolution_m, origin)
    m = read_map_server(path)
    np.testing.assert_array_equal(m.occupancy, occ)
    assert m.resolution_m == resolution_m
    assert m.origin[:2] == origin


def test_first_pgm_row_is_top_of_map(tmp_path: Path) -> None:
    # One occupied pixel in the first (top) PGM row, column 2: it is row H-1 (largest y) here.
    pixels = np.full((4, 5), 254, dtype=np.uint8)
    pixels[0, 2] = 0
    m = read_map_server(_write_map(tmp_path, pixels))
    assert m.occupancy.shape == (4, 5)
    assert np.argwhere(m.occupancy == 100).tolist() == [[3, 2]]
    assert m.image[3, 2] == 0
    # And writing puts row H-1 back as the first PGM row.
    write_map_server(tmp_path / "w.yaml", m.occupancy, 0.05, (0.0, 0.0))
    assert read_pgm(tmp_path / "w.pgm")[0, 2] == 0


def test_map_saver_values_and_threshold_rule() -> None:
    # p = (255 - v) / 255: 0 → 1.0 occupied, 254 → 0.004 free, 205 → 0.196 (not < 0.196) unknown.
    image = np.array([[0, 254, 205, 100, 90, 210]], dtype=np.uint8)
    occ = classify_pixels(image, negate=False, occupied_thresh=0.65, free_thresh=0.196)
    # 100 → p 0.608 unknown; 90 → p 0.647 unknown; 210 → p 0.176 free.
    assert occ.tolist() == [[100, 0, -1, -1, -1, 0]]
    negated = classify_pixels(image, negate=True, occupied_thresh=0.65, free_thresh=0.196)
    assert negated.tolist() == [[0, 100, 100, -1, -1, 100]]


def test_negate_flag_from_file(tmp_path: Path) -> None:
    pixels = np.array([[0, 254]], dtype=np.uint8)
    m = read_map_server(_write_map(tmp_path, pixels, negate=1))
    assert m.negate is True
    assert m.occupancy.tolist() == [[0, 100]]


def test_scale_and_raw_modes() -> None:
    image = np.array([[0, 254, 128, 50, 101, 255]], dtype=np.uint8)
    scale = classify_pixels(
        image, negate=False, occupied_thresh=0.65, free_thresh=0.196, mode="scale"
    )
    # 128 → p = 0.498 → 99 * (0.498 - 0.196) / 0.454 = 65.9 → 66.
    assert scale.tolist() == [[100, 0, 66, 100, 89, 0]]
    raw = classify_pixels(image, negate=False, occupied_thresh=0.65, free_thresh=0.196, mode="raw")
    assert raw.tolist() == [[0, -1, -1, 50, -1, -1]]


def test_write_classifies_intermediate_values_like_map_saver(tmp_path: Path) -> None:
    occ = np.array([[-1, 0, 25, 26, 64, 65, 100]], dtype=np.int8)
    write_map_server(tmp_path / "m.yaml", occ, 0.1, (0.0, 0.0))
    assert read_pgm(tmp_path / "m.pgm").tolist() == [[205, 254, 254, 205, 205, 0, 0]]


def test_reads_p2_with_comments_and_16_bit_p5(tmp_path: Path) -> None:
    (tmp_path / "a.pgm").write_bytes(b"P2\n# made by hand\n3 2 # w h\n15\n0 15 3\n# mid\n15 0 6\n")
    assert read_pgm(tmp_path / "a.pgm").tolist() == [[0, 255, 51], [255, 0, 102]]
    wide = np.array([[0, 65535, 32768]], dtype=">u2").tobytes()
    (tmp_path / "b.pgm").write_bytes(b"P5 3 1 65535\n" + wide)
    assert read_pgm(tmp_path / "b.pgm").tolist() == [[0, 255, 128]]


def test_block_list_origin_quotes_and_comments(tmp_path: Path) -> None:
    write_pgm(tmp_path / "my map.pgm", np.array([[0, 254]], dtype=np.uint8))
    (tmp_path / "m.yaml").write_text(
        "# saved by hand\n"
        "image: 'my map.pgm'  # quoted\n"
        "mode: trinary\n"
        "resolution: 0.025\n"
        "origin:\n  - 1.5\n  - -2\n  - 0.0\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    m = read_map_server(tmp_path / "m.yaml")
    assert m.origin == (1.5, -2.0, 0.0)
    assert m.resolution_m == 0.025
    assert m.occupancy.tolist() == [[100, 0]]


@pytest.mark.parametrize(
    ("replace", "by", "message"),
    [
        ("resolution: 0.05\n", "", "missing key(s) resolution"),
        ("resolution: 0.05", "resolution: -0.05", "'resolution': must be > 0"),
        ("resolution: 0.05", "resolution: nan", "'resolution': must be finite"),
        ("resolution: 0.05", "resolution: fast", "'resolution': expected a number"),
        ("origin: [-10.0, -5.5, 0.0]", "origin: [1, 2]", "'origin': expected [x, y, yaw]"),
        ("origin: [-10.0, -5.5, 0.0]", "origin: [1, 2, x]", "'origin': expected finite"),
        ("origin: [-10.0, -5.5, 0.0]", "origin: [1, 2, 3", "unterminated list"),
        ("negate: 0", "negate: 2", "'negate': expected 0 or 1"),
        ("free_thresh: 0.196", "free_thresh: 0.9", "exceeds occupied_thresh"),
        ("occupied_thresh: 0.65", "occupied_thresh: 1.5", "must be within [0, 1]"),
        ("free_thresh: 0.196", "free_thresh: 0.196\nfree_threshold: 0.1", "unknown key"),
        ("negate: 0", "negate: 0\nnegate: 1", "given twice"),
        ("negate: 0", "negate: 0\nmode: fancy", "'mode': expected one of"),
        ("image: m.pgm", "image: nowhere.pgm", "cannot read PGM"),
        ("negate: 0", "  negate: 0", "cannot parse"),
    ],
)
def test_bad_yaml_names_file_and_problem(
    tmp_path: Path, replace: str, by: str, message: str
) -> None:
    path = _write_map(tmp_path, np.zeros((2, 2), dtype=np.uint8))
    path.write_text(path.read_text().replace(replace, by))
    with pytest.raises(ConfigError) as info:
        read_map_server(path)
    assert message in str(info.value)
    assert "m.yaml" in str(info.value) or "nowhere.pgm" in str(info.value)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "magic b''"),
        (b"P6\n2 2\n255\n" + bytes(12), "magic b'P6'"),
        (b"P5\n2 2\n255\n\x00\x00\x00", "raster short: 3 bytes, need 4"),
        (b"P5\n2 2\n", "header truncated"),
        (b"P5\n2 x\n255\n" + bytes(4), "height b'x' is not a number"),
        (b"P5\n0 2\n255\n", "size 0x2"),
        (b"P5\n2 2\n0\n" + bytes(4), "maxval 0"),
        (b"P5\n99999999 99999999\n255\n", "size 99999999x99999999"),
        (b"P2\n2 1\n10\n3 11\n", "sample outside 0..maxval 10"),
        (b"P2\n2 1\n10\n3\n", "raster short: 1 samples, need 2"),
        (b"P2\n2 1\n10\n3 z\n", "non-integer sample"),
    ],
)
def test_broken_pgm_raises_config_error(tmp_path: Path, data: bytes, message: str) -> None:
    (tmp_path / "bad.pgm").write_bytes(data)
    with pytest.raises(ConfigError) as info:
        read_pgm(tmp_path / "bad.pgm")
    assert message in str(info.value)
    assert "bad.pgm" in str(info.value)


@given(data=st.binary(max_size=64))
def test_random_bytes_never_crash(tmp_path_factory: pytest.TempPathFactory, data: bytes) -> None:
    path = tmp_path_factory.mktemp("fuzz") / "f.pgm"
    path.write_bytes(b"P5" + data)
    try:
        out = read_pgm(path)
    except ConfigError:
        return
    assert out.dtype == np.uint8
    assert out.ndim == 2


@pytest.mark.parametrize(
    ("occ", "res", "message"),
    [
        (np.zeros((0, 3), np.int8), 0.05, "non-empty (H, W)"),
        (np.zeros(3, np.int8), 0.05, "non-empty (H, W)"),
        (np.zeros((2, 2), np.float32), 0.05, "must be integer"),
        (np.full((2, 2), 101, np.int16), 0.05, "-1..100"),
        (np.zeros((2, 2), np.int8), 0.0, "resolution_m"),
        (np.zeros((2, 2), np.int8), float("inf"), "resolution_m"),
    ],
)
def test_write_rejects_bad_input(tmp_path: Path, occ: np.ndarray, res: float, message: str) -> None:
    with pytest.raises(ConfigError, match=r"m\.yaml") as info:
        write_map_server(tmp_path / "m.yaml", occ, res, (0.0, 0.0))
    assert message in str(info.value)
    assert not (tmp_path / "m.pgm").exists()


# --- teamd.png --------------------------------------------------------------------------------


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _png_with_filters(pixels: np.ndarray, filters: list[int], colour: int) -> bytes:
    """A PNG whose rows use the given filter types, filtered by the spec's definitions."""
    height, width = pixels.shape[:2]
    bpp = 1 if pixels.ndim == 2 else pixels.shape[2]
    rows = pixels.reshape(height, -1).astype(int)
    out = bytearray()
    prev = [0] * rows.shape[1]
    for r, kind in enumerate(filters):
        line = rows[r].tolist()
        out.append(kind)
        for i, x in enumerate(line):
            a = line[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            pred = [0, a, b, (a + b) // 2, _paeth(a, b, c)][kind]
            out.append((x - pred) & 0xFF)
        prev = line

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(bytes(out)))
        + chunk(b"IEND", b"")
    )


@given(
    image=hnp.arrays(
        np.uint8,
        st.tuples(st.integers(1, 6), st.integers(1, 7), st.sampled_from([3, 4])),
    ),
    filters=st.lists(st.integers(0, 4), min_size=6, max_size=6),
)
def test_png_reader_undoes_every_filter(image: np.ndarray, filters: list[int]) -> None:
    colour = 2 if image.shape[2] == 3 else 6
    data = _png_with_filters(image, filters[: image.shape[0]], colour)
    np.testing.assert_array_equal(decode_png(data), image)


@given(
    image=hnp.arrays(
        np.uint8,
        st.one_of(
            st.tuples(st.integers(1, 9), st.integers(1, 9)),
            st.tuples(st.integers(1, 9), st.integers(1, 9), st.sampled_from([2, 3, 4])),
        ),
    )
)
def test_png_write_read_round_trip(image: np.ndarray) -> None:
    np.testing.assert_array_equal(decode_png(encode_png(image)), image)


def test_png_errors_name_the_problem(tmp_path: Path) -> None:
    good = encode_png(np.zeros((2, 2), np.uint8))
    with pytest.raises(ConfigError, match="bad signature"):
        decode_png(b"GIF89a" + good[6:])
    broken = bytearray(good)
    broken[20] ^= 0xFF  # inside IHDR
    with pytest.raises(ConfigError, match="bad CRC"):
        decode_png(bytes(broken), source="x.png")
    with pytest.raises(ConfigError, match="truncated"):
        decode_png(good[:-12])
    with pytest.raises(ConfigError, match="cannot read PNG"):
        read_png(tmp_path / "missing.png")
    with pytest.raises(ConfigError, match="uint8"):
        encode_png(np.zeros((2, 2), np.float32))
    write_png(tmp_path / "ok.png", np.full((3, 4, 3), 7, np.uint8))
    assert read_png(tmp_path / "ok.png").shape == (3, 4, 3)
