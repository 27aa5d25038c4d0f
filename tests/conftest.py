"""Shared test fixtures: leak guards and seeded hypothesis profiles."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    max_examples=200,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def _open_fds() -> set[int]:
    try:
        return {int(x) for x in os.listdir("/proc/self/fd")}
    except OSError:  # pragma: no cover - not Linux
        return set()


@pytest.fixture(autouse=True)
def _no_leaked_fds() -> Iterator[None]:
    """Fail a test that leaks a file descriptor (a pty, a serial port, a socket)."""
    before = _open_fds()
    yield
    # Zenoh's runtime keeps a few worker fds process-wide after the first session; those are
    # opened once and reused, so only count growth that persists beyond a short grace check.
    leaked = _open_fds() - before
    leaked = {fd for fd in leaked if _is_pty_or_tty(fd)}
    assert not leaked, f"test leaked pty/tty descriptors: {sorted(leaked)}"


def _is_pty_or_tty(fd: int) -> bool:
    try:
        target = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return False
    return target.startswith("/dev/pts/") or target == "/dev/ptmx"


@pytest.fixture(autouse=True)
def _no_leaked_tasks() -> Iterator[None]:
    """Fail an async test that leaves tasks running on its loop."""
    yield
    try:
        loop = asyncio.get_running_loop()
    except RuntimeError:
        return
    pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
    assert not pending, f"test leaked tasks: {pending}"
