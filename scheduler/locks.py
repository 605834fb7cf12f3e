"""One rig, one driver: exclusive locks on files in the site's state folder.

``flock`` locks belong to the open file, so the kernel drops them when the
holder dies for any reason (SIGKILL, power cut, crash): a stale lock can never
block the next night. The file keeps a line saying who holds it, for messages.

- ``rig.lock``: held by whoever drives the rig (``selfcam night`` or the
  service's nightly job), for one night.
- ``scheduler.lock``: held by ``selfcam schedule`` for its whole life, so two
  services never schedule the same rig.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

RIG_LOCK = "rig.lock"
SCHEDULER_LOCK = "scheduler.lock"


class Busy(Exception):
    """Someone else holds the lock; the message says who."""


@contextlib.contextmanager
def exclusive(
    path: Path, purpose: str, wait_s: float = 0.0, poll_s: float = 1.0, give_up: Callable[[], bool] = lambda: False
) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` for the ``with`` block. Waits up to
    ``wait_s`` (polling, so ``give_up`` can end the wait), then raises Busy."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        _acquire(fd, path, wait_s, poll_s, give_up)
        os.ftruncate(fd, 0)
        os.write(
            fd,
            f"pid {os.getpid()} since {dt.datetime.now().astimezone().isoformat(timespec='seconds')}: "
            f"{purpose}\n".encode(),
        )
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing the file releases the lock


def _acquire(fd: int, path: Path, wait_s: float, poll_s: float, give_up: Callable[[], bool]) -> None:
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if time.monotonic() >= deadline or give_up():
                raise Busy(f"{path} is held by {holder(path) or 'another process'}") from None
            time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))


def holder(path: Path) -> str | None:
    """Who holds the lock (its line), or None when nobody does."""
    if not path.exists():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return Path(path).read_text(encoding="utf-8", errors="replace").strip() or "another process"
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def program() -> str:
    """How this process was started, for a lock's line."""
    return " ".join(["selfcam", *sys.argv[1:]]) if sys.argv else "selfcam"
