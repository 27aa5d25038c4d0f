"""Crash-safe, batched storage of map tiles: what a sink received, or a robot's own map.

Layout under ``root``: a snapshot file plus append-only segment files, each a msgpack stream of
``(robot, (tx, ty), version, data)`` records written to a temp file, fsynced and renamed. Records
replay in any order to the same state (the latest version per robot and tile wins), and
segments are folded into the snapshot when they grow. A torn write leaves the old files intact.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Final

import msgpack

from teamd.grid import TileKey

log = logging.getLogger(__name__)

__all__ = ["TileRecord", "TileStore", "atomic_write"]

TileRecord = tuple[int, TileKey, int, bytes]
"""``(robot, (tx, ty), version, data)``: one robot tile as received (``data`` = TileMsg.data)."""

STATE_FORMAT: Final = "teamd-sink-state"
STATE_VERSION: Final = 1
_SNAPSHOT: Final = "snapshot.tiles"
_SEGMENT_PREFIX: Final = "seg-"
_SUFFIX: Final = ".tiles"
_COMPACT_MIN_BYTES: Final = 1 << 20

# --------------------------------------------------------------------------------------------
# persistence


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes, *, durable: bool) -> None:
    """Write ``data`` to ``path`` so a reader sees the old file or the whole new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        if durable:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if durable:
        _fsync_dir(path.parent)


def _latest(records: Iterable[TileRecord]) -> dict[tuple[int, TileKey], tuple[int, bytes]]:
    """The highest version of each (robot, tile); equal versions keep the first seen, as the
    merge does."""
    out: dict[tuple[int, TileKey], tuple[int, bytes]] = {}
    for robot, key, version, data in records:
        held = out.get((robot, key))
        if held is None or version > held[0]:
            out[(robot, key)] = (version, data)
    return out


class TileStore:
    """The tiles a sink holds, on disk: batched, crash-safe, replayable in any order.

    Layout of ``root``::

        snapshot.tiles        compacted records
        seg-<n>.tiles         one batch each, n = 000000000001, 000000000002, ...

    Every file is one msgpack map ``{"format": "teamd-sink-state", "v": 1, "tiles": [[robot,
    tx, ty, version, data], ...]}`` (the snapshot adds ``"seq"``, the last segment it folded).
    A file is written whole under a temporary name, fsynced, renamed into place and the
    directory fsynced, so it exists complete or not at all: one fsync per batch, not per tile.
    Because the sink keeps the highest version of each (robot, tile), records are idempotent
    and commutative, so :meth:`load` needs no ordering between files. Once the segments
    outweigh the snapshot (and 1 MiB), :meth:`append` folds them into a new snapshot; each
    byte is thus rewritten a bounded number of times on average.

    Writers are serialised by a lock (the persister's worker thread and a final flush may
    overlap on exit). Reading a live sink's directory (``teamd export``) is safe, since files
    are only ever replaced whole.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        self.unreadable = 0
        self._lock = threading.Lock()
        seqs = [self._seq_of(p) for p in self._segments()]
        self._next_seq = max([*seqs, self._snapshot_seq()], default=0) + 1

    @staticmethod
    def _seq_of(path: Path) -> int:
        return int(path.name[len(_SEGMENT_PREFIX) : -len(_SUFFIX)])

    def _segments(self) -> list[Path]:
        out = []
        for p in self.root.glob(f"{_SEGMENT_PREFIX}*{_SUFFIX}"):
            digits = p.name[len(_SEGMENT_PREFIX) : -len(_SUFFIX)]
            if digits.isdigit():
                out.append(p)
        return sorted(out, key=self._seq_of)

    @property
    def segment_count(self) -> int:
        return len(self._segments())

    def _snapshot_seq(self) -> int:
        """The last segment folded into the snapshot, so numbering never goes back."""
        try:
            doc = msgpack.unpackb((self.root / _SNAPSHOT).read_bytes(), raw=False)
            seq = doc.get("seq", 0) if isinstance(doc, dict) else 0
        except Exception:  # unreadable: load() reports it; numbering restarts from segments
            return 0
        return seq if type(seq) is int else 0

    def _read(self, path: Path) -> list[TileRecord]:
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return []
        except OSError as exc:
            self.unreadable += 1
            log.warning("sink state: cannot read %s: %s", path, exc)
            return []
        try:
            doc = msgpack.unpackb(raw, raw=False, strict_map_key=True)
            if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
                raise ValueError("not a teamd sink state file")
            if doc.get("v") != STATE_VERSION:
                raise ValueError(f"state version {doc.get('v')!r}, expected {STATE_VERSION}")
            out: list[TileRecord] = []
            for rec in doc["tiles"]:
                robot, tx, ty, version, data = rec
                if not all(type(v) is int for v in (robot, tx, ty, version)):
                    raise ValueError(f"record {rec[:4]!r} is not integers")
                if not isinstance(data, bytes):
                    raise ValueError("record data is not bytes")
                out.append((robot, (tx, ty), version, data))
        except Exception as exc:  # msgpack raises several unrelated types; all mean unreadable
            self.unreadable += 1
            log.warning("sink state: skipping unreadable %s: %s", path, exc)
            return []
        return out

    def _write(self, path: Path, records: Iterable[TileRecord], seq: int | None = None) -> int:
        doc: dict[str, object] = {
            "format": STATE_FORMAT,
            "v": STATE_VERSION,
            "tiles": [[r, k[0], k[1], v, d] for r, k, v, d in records],
        }
        if seq is not None:
            doc["seq"] = seq
        data: bytes = msgpack.packb(doc, use_bin_type=True)
        atomic_write(path, data, durable=True)
        return len(data)

    def load(self) -> list[TileRecord]:
        """The latest version of every (robot, tile) held, sorted by robot and tile."""
        files = [self.root / _SNAPSHOT, *self._segments()]
        latest = _latest(rec for path in files for rec in self._read(path))
        return [(r, k, v, d) for (r, k), (v, d) in sorted(latest.items())]

    def append(self, records: Sequence[TileRecord]) -> Path | None:
        """Persist one batch durably (compacting when due); returns the segment written."""
        if not records:
            return None
        with self._lock:
            return self._append_locked(records)

    def _append_locked(self, records: Sequence[TileRecord]) -> Path:
        path = self.root / f"{_SEGMENT_PREFIX}{self._next_seq:012d}{_SUFFIX}"
        self._next_seq += 1
        self._write(path, records)
        snapshot = self.root / _SNAPSHOT
        snap_bytes = snapshot.stat().st_size if snapshot.exists() else 0
        seg_bytes = sum(p.stat().st_size for p in self._segments())
        if seg_bytes > max(snap_bytes, _COMPACT_MIN_BYTES):
            self._compact_locked()
        return path

    def compact(self) -> int:
        """Fold every segment into the snapshot; returns the records in the new snapshot."""
        with self._lock:
            return self._compact_locked()

    def _compact_locked(self) -> int:
        segments = self._segments()
        records = self.load()
        self._write(self.root / _SNAPSHOT, records, seq=self._next_seq - 1)
        # The new snapshot holds everything the old files did, so they can go; a crash in
        # between leaves duplicates, which load() folds away.
        for p in segments:
            p.unlink(missing_ok=True)
        for p in self.root.glob(".*.tmp"):
            p.unlink(missing_ok=True)  # left by a crash mid-write; we are the only writer
        return len(records)


# --------------------------------------------------------------------------------------------
# the sink
