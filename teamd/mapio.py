"""ROS map_server maps (YAML + PGM) as plain numpy arrays.

The format is the one ROS 1 ``map_server`` / ROS 2 ``nav2_map_server`` read and write, so a map
saved here opens in RViz and Nav2, and a map saved by ``map_saver`` loads here.

Orientation: in the PGM the first row is the *top* of the map (largest y). Every array this
module takes or returns uses the opposite, simulator convention: **row 0 is the lowest y**, so
``array[row, col]`` is the cell whose centre is at
``(origin_x + (col + 0.5) * resolution_m, origin_y + (row + 0.5) * resolution_m)``.
The YAML ``origin`` is the world pose of the lower-left corner of the lower-left cell.

Occupancy values are ROS ``nav_msgs/OccupancyGrid`` ones: -1 unknown, 0 free, 100 occupied.

The YAML is read by a strict parser for the map_server keys only (no PyYAML): ``key: value``
lines, ``#`` comments, quoted or bare strings, numbers, ``origin`` as a flow list ``[x, y, yaw]``
or a block list. Unknown or repeated keys are errors, as a typo would otherwise be ignored.
"""

from __future__ import annotations

import logging
import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from teamd.errors import ConfigError

__all__ = [
    "FREE",
    "OCCUPIED",
    "PGM_FREE",
    "PGM_OCCUPIED",
    "PGM_UNKNOWN",
    "UNKNOWN",
    "MapServerImage",
    "classify_pixels",
    "read_map_server",
    "read_pgm",
    "write_map_server",
    "write_pgm",
]

_log = logging.getLogger(__name__)

UNKNOWN = -1
FREE = 0
OCCUPIED = 100

# Pixel values map_saver writes (map_saver.cpp): free 254, occupied 0, unknown 205.
PGM_FREE = 254
PGM_OCCUPIED = 0
PGM_UNKNOWN = 205

# map_saver's default thresholds, written into every YAML we save.
_SAVE_OCCUPIED_THRESH = 0.65
_SAVE_FREE_THRESH = 0.196
# map_saver classifies OccupancyGrid values 0..25 as free and 65..100 as occupied.
_SAVE_FREE_MAX = 25
_SAVE_OCCUPIED_MIN = 65

_REQUIRED_KEYS = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
_OPTIONAL_KEYS = ("mode",)
_MODES = ("trinary", "scale", "raw")

# Largest side we accept, so a corrupt header cannot ask for terabytes.
_MAX_SIDE = 1 << 16


@dataclass(frozen=True, slots=True)
class MapServerImage:
    """A loaded map_server map. Arrays have row 0 = lowest y (see the module docstring).

    ``image`` holds the stored grey levels (8-bit; PGMs with maxval != 255 are rescaled to
    0..255), ``occupancy`` the values after negate/thresholds were applied per ``mode``.
    """

    image: NDArray[np.uint8]  # (H, W) grey levels, row 0 = lowest y
    occupancy: NDArray[np.int8]  # (H, W) in {-1, 0, 100} (trinary) or -1..100 (scale, raw)
    resolution_m: float
    origin: tuple[float, float, float]  # (x_m, y_m, yaw_rad) of the lower-left corner
    negate: bool
    occupied_thresh: float
    free_thresh: float
    path: Path  # the YAML file
    mode: str = "trinary"
    image_path: Path | None = None  # the PGM the YAML names


def classify_pixels(
    image: NDArray[np.uint8],
    *,
    negate: bool,
    occupied_thresh: float,
    free_thresh: float,
    mode: str = "trinary",
) -> NDArray[np.int8]:
    """Occupancy from grey levels by the map_server rule (image_loader.cpp, nav2 map_io.cpp).

    ``p = (255 - v) / 255`` (or ``v / 255`` when ``negate``); ``p > occupied_thresh`` is 100,
    ``p < free_thresh`` is 0, otherwise unknown (-1) in trinary mode, or in scale mode
    ``round(99 * (p - free) / (occupied - free))``. Raw mode keeps ``v`` when it is 0..100 and
    makes every other value unknown.
    """
    v = image.astype(np.float64)
    if mode == "raw":
        return np.where(image <= OCCUPIED, image, UNKNOWN).astype(np.int8)
    p = v / 255.0 if negate else (255.0 - v) / 255.0
    out = np.full(image.shape, UNKNOWN, dtype=np.int8)
    if mode == "scale":
        span = occupied_thresh - free_thresh
        if span > 0:
            middle = np.rint(99.0 * (p - free_thresh) / span)
            out[:] = np.clip(middle, 0, 99).astype(np.int8)
    out[p > occupied_thresh] = OCCUPIED
    out[p < free_thresh] = FREE
    return out


def read_map_server(path_yaml: Path | str) -> MapServerImage:
    """Load a map_server YAML and the image it names (PGM P5 or P2).

    Raises:
        ConfigError: naming the file and the problem (missing or unknown key, bad number,
            unreadable, short or malformed PGM, wrong magic).
    """
    path_yaml = Path(path_yaml)
    try:
        text = path_yaml.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path_yaml}: cannot read map YAML: {exc}") from exc
    fields = _parse_map_yaml(text, path_yaml)

    image_name = fields["image"]
    if not isinstance(image_name, str) or not image_name:
        raise ConfigError(f"{path_yaml}: key 'image': expected a file name, got {image_name!r}")
    resolution_m = _number(fields, "resolution", path_yaml)
    if not resolution_m > 0:
        raise ConfigError(f"{path_yaml}: key 'resolution': must be > 0, got {resolution_m!r}")
    origin = _origin(fields["origin"], path_yaml)
    negate = _negate(fields["negate"], path_yaml)
    occupied_thresh = _number(fields, "occupied_thresh", path_yaml)
    free_thresh = _number(fields, "free_thresh", path_yaml)
    for key, value in (("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh)):
        if not 0.0 <= value <= 1.0:
            raise ConfigError(f"{path_yaml}: key {key!r}: must be within [0, 1], got {value!r}")
    if free_thresh > occupied_thresh:
        raise ConfigError(
            f"{path_yaml}: free_thresh {free_thresh!r} exceeds occupied_thresh {occupied_thresh!r}"
        )
    mode = fields.get("mode", "trinary")
    if mode not in _MODES:
        raise ConfigError(f"{path_yaml}: key 'mode': expected one of {_MODES}, got {mode!r}")
    assert isinstance(mode, str)

    image_path = Path(image_name)
    if not image_path.is_absolute():
        image_path = path_yaml.parent / image_path
    image_top_first = read_pgm(image_path)
    image = np.ascontiguousarray(image_top_first[::-1])
    occupancy = classify_pixels(
        image,
        negate=negate,
        occupied_thresh=occupied_thresh,
        free_thresh=free_thresh,
        mode=mode,
    )
    _log.debug("loaded map %s: %s cells at %.3f m", path_yaml, image.shape, resolution_m)
    return MapServerImage(
        image=image,
        occupancy=occupancy,
        resolution_m=resolution_m,
        origin=origin,
        negate=negate,
        occupied_thresh=occupied_thresh,
        free_thresh=free_thresh,
        path=path_yaml,
        mode=mode,
        image_path=image_path,
    )


def write_map_server(
    path_yaml: Path | str,
    occupancy: NDArray[np.int8],
    resolution_m: float,
    origin_xy: tuple[float, float],
    *,
    origin_yaw_rad: float = 0.0,
) -> Path:
    """Write ``occupancy`` (H, W), row 0 = lowest y, as map_server YAML + binary PGM (P5).

    The PGM goes next to the YAML with the same stem. Values are classified as map_saver does:
    -1 (or any negative) unknown → 205, 0..25 free → 254, 65..100 occupied → 0, 26..64
    unknown → 205. The YAML carries map_saver's thresholds (0.65 / 0.196, negate 0, trinary),
    so a {-1, 0, 100} array reads back identical. Both files are written atomically.
    Returns the PGM path.

    Raises:
        ConfigError: bad shape, dtype, values, resolution or origin.
    """
    path_yaml = Path(path_yaml)
    occ = np.asarray(occupancy)
    if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
        raise ConfigError(
            f"{path_yaml}: occupancy must be a non-empty (H, W) array, got {occ.shape}"
        )
    if not np.issubdtype(occ.dtype, np.integer):
        raise ConfigError(f"{path_yaml}: occupancy must be integer (int8), got {occ.dtype}")
    if occ.size and (int(occ.max()) > OCCUPIED or int(occ.min()) < UNKNOWN):
        raise ConfigError(f"{path_yaml}: occupancy values must lie in -1..100")
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise ConfigError(f"{path_yaml}: resolution_m must be finite and > 0, got {resolution_m!r}")
    ox, oy = float(origin_xy[0]), float(origin_xy[1])
    if not all(math.isfinite(v) for v in (ox, oy, origin_yaw_rad)):
        raise ConfigError(f"{path_yaml}: origin must be finite, got {(ox, oy, origin_yaw_rad)!r}")

    pixels = np.full(occ.shape, PGM_UNKNOWN, dtype=np.uint8)
    pixels[(occ >= 0) & (occ <= _SAVE_FREE_MAX)] = PGM_FREE
    pixels[occ >= _SAVE_OCCUPIED_MIN] = PGM_OCCUPIED
    path_pgm = path_yaml.with_suffix(".pgm")
    write_pgm(path_pgm, pixels[::-1])

    # repr() of a float round-trips exactly, and YAML reads it as the same number.
    yaml_text = (
        f"image: {path_pgm.name}\n"
        "mode: trinary\n"
        f"resolution: {float(resolution_m)!r}\n"
        f"origin: [{ox!r}, {oy!r}, {float(origin_yaw_rad)!r}]\n"
        "negate: 0\n"
        f"occupied_thresh: {_SAVE_OCCUPIED_THRESH}\n"
        f"free_thresh: {_SAVE_FREE_THRESH}\n"
    )
    _atomic_write(path_yaml, yaml_text.encode("utf-8"))
    return path_pgm


def read_pgm(path: Path | str) -> NDArray[np.uint8]:
    """Read a PGM (P5 binary or P2 ASCII) as uint8 (H, W) in file order (row 0 = top).

    Samples are rescaled to 0..255 when maxval is not 255 (16-bit P5 is big-endian).

    Raises:
        ConfigError: unreadable file, wrong magic, bad header, sample above maxval, short raster.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read PGM: {exc}") from exc
    return _parse_pgm(data, path)


def write_pgm(path: Path | str, pixels: NDArray[np.uint8]) -> None:
    """Write uint8 (H, W) pixels in file order (row 0 = top) as binary PGM (P5), atomically."""
    path = Path(path)
    arr = np.ascontiguousarray(pixels, dtype=np.uint8)
    if arr.ndim != 2:
        raise ConfigError(f"{path}: PGM pixels must be 2-D, got shape {arr.shape}")
    header = f"P5\n{arr.shape[1]} {arr.shape[0]}\n255\n".encode("ascii")
    _atomic_write(path, header + arr.tobytes())


# --- PGM parsing ------------------------------------------------------------------------------

_WS = b" \t\n\r\v\f"


def _parse_pgm(data: bytes, path: Path) -> NDArray[np.uint8]:
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise ConfigError(f"{path}: not a PGM: magic {magic!r}, expected b'P5' or b'P2'")
    pos = 2
    values: list[int] = []
    for name in ("width", "height", "maxval"):
        token, pos = _header_token(data, pos, path)
        if not token.isdigit():
            raise ConfigError(f"{path}: PGM header {name} {token!r} is not a number")
        values.append(int(token))
    width, height, maxval = values
    if not (0 < width <= _MAX_SIDE and 0 < height <= _MAX_SIDE):
        raise ConfigError(f"{path}: PGM size {width}x{height} outside 1..{_MAX_SIDE}")
    if not 0 < maxval < 65536:
        raise ConfigError(f"{path}: PGM maxval {maxval} outside 1..65535")
    if pos >= len(data) or data[pos] not in _WS:
        raise ConfigError(f"{path}: PGM header not followed by whitespace")
    pos += 1  # exactly one whitespace byte separates the header from a binary raster
    count = width * height

    raw: NDArray[np.int64]
    if magic == b"P5":
        sample_bytes = 1 if maxval < 256 else 2
        need = count * sample_bytes
        if len(data) - pos < need:
            raise ConfigError(
                f"{path}: PGM raster short: {len(data) - pos} bytes, need {need} "
                f"for {width}x{height}"
            )
        dtype = np.dtype(np.uint8) if sample_bytes == 1 else np.dtype(">u2")
        raw = np.frombuffer(data, dtype=dtype, count=count, offset=pos).astype(np.int64)
    else:
        body = re.sub(rb"#[^\n]*", b" ", data[pos:])
        tokens = body.split()
        if len(tokens) < count:
            raise ConfigError(f"{path}: PGM raster short: {len(tokens)} samples, need {count}")
        try:
            raw = np.array([int(t) for t in tokens[:count]], dtype=np.int64)
        except ValueError as exc:
            raise ConfigError(f"{path}: PGM ASCII raster has a non-integer sample") from exc
    if raw.size and (int(raw.max()) > maxval or int(raw.min()) < 0):
        raise ConfigError(f"{path}: PGM sample outside 0..maxval {maxval}")
    if maxval != 255:
        raw = (raw * 255 + maxval // 2) // maxval
    return raw.astype(np.uint8).reshape(height, width)


def _header_token(data: bytes, pos: int, path: Path) -> tuple[bytes, int]:
    """Next whitespace-separated header token, skipping ``#`` comments to end of line."""
    n = len(data)
    while pos < n:
        if data[pos] in _WS:
            pos += 1
        elif data[pos] == ord("#"):
            end = data.find(b"\n", pos)
            pos = n if end < 0 else end + 1
        else:
            break
    start = pos
    while pos < n and data[pos] not in _WS and data[pos] != ord("#"):
        pos += 1
    if start == pos:
        raise ConfigError(f"{path}: PGM header truncated")
    return data[start:pos], pos


# --- strict map_server YAML -------------------------------------------------------------------

_KEY_LINE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)$")
_BLOCK_ITEM = re.compile(r"^\s+-\s*(.*)$|^-\s*(.*)$")

_Scalar = str | float | int
_Value = _Scalar | list[_Scalar]


def _parse_map_yaml(text: str, path: Path) -> dict[str, _Value]:
    fields: dict[str, _Value] = {}
    block_key: str | None = None
    for lineno, raw_line in enumerate(text.splitlines(), start=1):
        line = _strip_comment(raw_line).rstrip()
        if not line.strip() or line.strip() in ("---", "..."):
            continue
        item = _BLOCK_ITEM.match(line)
        if item is not None and block_key is not None:
            value = fields[block_key]
            assert isinstance(value, list)
            value.append(_scalar((item.group(1) or item.group(2) or "").strip(), path, lineno))
            continue
        block_key = None
        match = _KEY_LINE.match(line)
        if match is None or line[0].isspace():
            raise ConfigError(f"{path}:{lineno}: cannot parse {raw_line.strip()!r}")
        key, rest = match.group(1), match.group(2).strip()
        if key not in _REQUIRED_KEYS and key not in _OPTIONAL_KEYS:
            allowed = ", ".join(_REQUIRED_KEYS + _OPTIONAL_KEYS)
            raise ConfigError(f"{path}:{lineno}: unknown key {key!r} (allowed: {allowed})")
        if key in fields:
            raise ConfigError(f"{path}:{lineno}: key {key!r} given twice")
        if not rest:
            fields[key] = []
            block_key = key
        elif rest.startswith("["):
            if not rest.endswith("]"):
                raise ConfigError(f"{path}:{lineno}: key {key!r}: unterminated list")
            inner = rest[1:-1].strip()
            fields[key] = (
                [_scalar(t.strip(), path, lineno) for t in inner.split(",")] if inner else []
            )
        else:
            fields[key] = _scalar(rest, path, lineno)
    missing = [k for k in _REQUIRED_KEYS if k not in fields]
    if missing:
        raise ConfigError(f"{path}: missing key(s) {', '.join(missing)}")
    return fields


def _strip_comment(line: str) -> str:
    """Drop a ``#`` comment that is outside quotes and starts a line or follows whitespace."""
    quote: str | None = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i]
    return line


def _scalar(token: str, path: Path, lineno: int) -> _Scalar:
    if len(token) >= 2 and token[0] == token[-1] and token[0] in "'\"":
        return token[1:-1]
    if token and token[0] in "'\"":
        raise ConfigError(f"{path}:{lineno}: unterminated quoted string {token!r}")
    try:
        return int(token)
    except ValueError:
        pass
    try:
        return float(token)
    except ValueError:
        return token


def _number(fields: dict[str, _Value], key: str, path: Path) -> float:
    value = fields[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{path}: key {key!r}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{path}: key {key!r}: must be finite, got {value!r}")
    return float(value)


def _origin(value: _Value, path: Path) -> tuple[float, float, float]:
    if not isinstance(value, list) or len(value) != 3:
        raise ConfigError(f"{path}: key 'origin': expected [x, y, yaw], got {value!r}")
    out: list[float] = []
    for v in value:
        if not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{path}: key 'origin': expected finite numbers, got {value!r}")
        out.append(float(v))
    return out[0], out[1], out[2]


def _negate(value: _Value, path: Path) -> bool:
    if value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.lower() in ("true", "false"):
        return value.lower() == "true"
    raise ConfigError(f"{path}: key 'negate': expected 0 or 1, got {value!r}")


def _atomic_write(path: Path, payload: bytes) -> None:
    """Write via a temporary file in the same directory so readers never see half a map."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; maps are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
