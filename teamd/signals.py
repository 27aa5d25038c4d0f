"""Running a daemon's coroutine so that SIGTERM and SIGINT end it cleanly."""

from __future__ import annotations

import asyncio
import logging
import signal
import sys
from collections.abc import Coroutine
from typing import Any

from teamd.errors import TeamdError

log = logging.getLogger(__name__)

__all__ = ["run_until_signalled"]


def run_until_signalled(coro: Coroutine[Any, Any, int | None], prog: str = "teamd") -> int:
    """Run ``coro`` in a new event loop; SIGTERM/SIGINT cancel it, so its cleanup code runs
    (systemd's stop is a SIGTERM) and the exit status is 0. A :class:`TeamdError` is printed
    as ``<prog>: error: ...`` on stderr with status 1, not a traceback."""

    async def main() -> int | None:
        task = asyncio.current_task()
        assert task is not None
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, task.cancel)
        try:
            return await coro
        except asyncio.CancelledError:
            log.info("stopped by signal")
            return 0

    try:
        rc = asyncio.run(main())
    except TeamdError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    return int(rc or 0)
