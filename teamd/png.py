"""A small dependency-free PNG writer and reader (zlib + struct + numpy).

Writes 8-bit greyscale (H, W), RGB (H, W, 3) or RGBA (H, W, 4) images, non-interlaced, filter
type 0 (maps are long runs that deflate compresses well unfiltered). Reads any non-interlaced
8-bit greyscale, grey+alpha, RGB, RGBA or palette PNG with all five row filters (PNG spec
§9.2), checking every chunk CRC. Arrays are in image order: row 0 is the *top* row.

Errors name the source and the problem and are :class:`teamd.errors.ConfigError` (a PNG is
a file the user handed us, typically a map image).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from teamd.errors import ConfigError

__all__ = ["decode_png", "encode_png", "read_png", "write_png"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# colour type → samples per pixel (PNG spec §11.2.2); 3 is palette (one index per pixel).
_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
_COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}  # channels → colour type, for writing
_MAX_SIDE = 1 << 15
_MAX_PIXELS = 1 << 28


def encode_png(pixels: NDArray[np.uint8], *, level: int = 6) -> bytes:
    """PNG bytes of uint8 (H, W) grey, (H, W, 2) grey+alpha, (H, W, 3) RGB or (H, W, 4) RGBA."""
    arr = np.asarray(pixels)
    if arr.dtype != np.uint8:
        raise ConfigError(f"PNG pixels must be uint8, got {arr.dtype}")
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] not in _COLOUR_TYPE:
        raise ConfigError(f"PNG pixels must be (H, W) or (H, W, 1..4), got {np.shape(pixels)}")
    height, width, channels = arr.shape
    if not (0 < width <= _MAX_SIDE and 0 < height <= _MAX_SIDE):
        raise ConfigError(f"PNG size {width}x{height} outside 1..{_MAX_SIDE}")
    rows = np.empty((height, 1 + width * channels), dtype=np.uint8)
    rows[:, 0] = 0  # filter type None on every row
    rows[:, 1:] = arr.reshape(height, width * channels)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, _COLOUR_TYPE[channels], 0, 0, 0)
    return b"".join(
        (
            _SIGNATURE,
            _chunk(b"IHDR", ihdr),
            _chunk(b"IDAT", zlib.compress(rows.tobytes(), level)),
            _chunk(b"IEND", b""),
        )
    )


def write_png(path: Path | str, pixels: NDArray[np.uint8], *, level: int = 6) -> None:
    """Write ``pixels`` (see :func:`encode_png`) to ``path``."""
    Path(path).write_bytes(encode_png(pixels, level=level))


def read_png(path: Path | str) -> NDArray[np.uint8]:
    """Decode the PNG file at ``path``; see :func:`decode_png`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read PNG: {exc}") from exc
    return decode_png(data, source=str(path))


def decode_png(data: bytes, *, source: str = "<png>") -> NDArray[np.uint8]:
    """Pixels of a PNG as uint8 (H, W) for grey or (H, W, C) otherwise; palette → RGB(A).

    Raises:
        ConfigError: bad signature or CRC, missing chunks, unsupported bit depth or
            interlacing, or a pixel stream of the wrong length.
    """
    if not data.startswith(_SIGNATURE):
        raise ConfigError(f"{source}: not a PNG (bad signature)")
    pos = len(_SIGNATURE)
    header: tuple[int, ...] | None = None
    palette: bytes | None = None
    transparency: bytes | None = None
    idat: list[bytes] = []
    while True:
        if pos + 8 > len(data):
            raise ConfigError(f"{source}: PNG truncated (no IEND chunk)")
        (length,) = struct.unpack_from(">I", data, pos)
        kind = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > len(data):
            raise ConfigError(f"{source}: PNG chunk {kind!r} truncated")
        body = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack_from(">I", data, pos + 8 + length)
        if zlib.crc32(kind + body) != crc:
            raise ConfigError(f"{source}: PNG chunk {kind!r} has a bad CRC")
        pos = end
        if kind == b"IHDR":
            if length != 13:
                raise ConfigError(f"{source}: PNG IHDR has length {length}, expected 13")
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"PLTE":
            palette = body
        elif kind == b"tRNS":
            transparency = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if header is None:
        raise ConfigError(f"{source}: PNG has no IHDR chunk")
    width, height, depth, colour, _compression, _filter, interlace = header
    if colour not in _CHANNELS:
        raise ConfigError(f"{source}: PNG colour type {colour} is invalid")
    if depth != 8:
        raise ConfigError(f"{source}: PNG bit depth {depth} unsupported (only 8)")
    if interlace != 0:
        raise ConfigError(f"{source}: interlaced PNG unsupported")
    if not (0 < width <= _MAX_SIDE and 0 < height <= _MAX_SIDE) or width * height > _MAX_PIXELS:
        raise ConfigError(f"{source}: PNG size {width}x{height} out of range")
    channels = _CHANNELS[colour]
    stride = width * channels
    expected = height * (1 + stride)
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(b"".join(idat), expected + 1)
    except zlib.error as exc:
        raise ConfigError(f"{source}: PNG image data is corrupt: {exc}") from exc
    if len(raw) != expected:
        raise ConfigError(f"{source}: PNG image data is {len(raw)} bytes, expected {expected}")
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, 1 + stride)
    pixels = _unfilter(rows[:, 1:], rows[:, 0], channels, source)
    image = pixels.reshape(height, width, channels)
    if colour == 3:
        image = _apply_palette(image[:, :, 0], palette, transparency, source)
    return image[:, :, 0].copy() if image.shape[2] == 1 else image


def _unfilter(
    filtered: NDArray[np.uint8], kinds: NDArray[np.uint8], bpp: int, source: str
) -> NDArray[np.uint8]:
    """Undo the per-row filters (PNG spec §9.2); arithmetic is modulo 256."""
    height, stride = filtered.shape
    out = np.zeros((height, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int16)
    for r in range(height):
        line = filtered[r].astype(np.int16)
        kind = int(kinds[r])
        if kind == 0:
            cur = line
        elif kind == 1:  # Sub: running sum per channel
            cur = _running_sum(line, bpp)
        elif kind == 2:  # Up
            cur = (line + prev) & 0xFF
        elif kind == 3:  # Average: depends on the reconstructed left pixel, so walk the row
            cur = line.copy()
            for i in range(stride):
                left = int(cur[i - bpp]) if i >= bpp else 0
                cur[i] = (int(line[i]) + ((left + int(prev[i])) >> 1)) & 0xFF
        elif kind == 4:  # Paeth
            cur = line.copy()
            for i in range(stride):
                a = int(cur[i - bpp]) if i >= bpp else 0
                b = int(prev[i])
                c = int(prev[i - bpp]) if i >= bpp else 0
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[i] = (int(line[i]) + pred) & 0xFF
        else:
            raise ConfigError(f"{source}: PNG row {r} has unknown filter type {kind}")
        out[r] = cur.astype(np.uint8)
        prev = cur.astype(np.int16)
    return out


def _running_sum(line: NDArray[np.int16], bpp: int) -> NDArray[np.int16]:
    padded_len = -(-line.size // bpp) * bpp
    padded = np.zeros(padded_len, dtype=np.int64)
    padded[: line.size] = line
    summed = np.cumsum(padded.reshape(-1, bpp), axis=0) & 0xFF
    return summed.reshape(-1)[: line.size].astype(np.int16)


def _apply_palette(
    index: NDArray[np.uint8], palette: bytes | None, transparency: bytes | None, source: str
) -> NDArray[np.uint8]:
    if palette is None or len(palette) % 3 or not palette:
        raise ConfigError(f"{source}: palette PNG without a valid PLTE chunk")
    colours = np.frombuffer(palette, dtype=np.uint8).reshape(-1, 3)
    if int(index.max()) >= len(colours):
        raise ConfigError(f"{source}: PNG palette index out of range")
    if transparency is None:
        return colours[index]
    alpha = np.full(len(colours), 255, dtype=np.uint8)
    alpha[: min(len(transparency), len(colours))] = np.frombuffer(
        transparency[: len(colours)], dtype=np.uint8
    )
    rgba = np.concatenate([colours, alpha[:, None]], axis=1)
    return rgba[index]


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
