"""One training run per run folder: an advisory lock held while `inhand train` uses it.

The lock is `fcntl.flock` on `<run>/.lock`, which holds the holder's pid, host and start time
(for the refusal's message). The kernel drops a flock when its process ends, however it ends
(SIGKILL, OOM, a crash), so a lock file left by a killed run is stale by construction: the
next run takes it over, with no pid guessing and no race between two runs that both find it
stale. The file is never deleted (deleting it would let two runs lock two different files).
flock works across hosts on NFSv4 (Linux emulates it with POSIX locks); on a file system
without locks the second run is refused with the error it gets.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from writing_rl.errors import InhandError

LOCK_NAME = ".lock"


class RunLockedError(InhandError, RuntimeError):
    """The run folder is in use by another run; the message names the holder."""


class RunLock:
    """`RunLock(run_dir).acquire()` or `with RunLock(run_dir): ...`; `release()` is
    idempotent. `took_over` holds the stale holder's record (a killed run's), if any."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / LOCK_NAME
        self._file = None
        self.took_over: dict | None = None

    @property
    def held(self) -> bool:
        return self._file is not None

    def acquire(self) -> RunLock:
        import fcntl

        if self._file is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 (held until release)
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = _parse(f.read())
            f.close()
            who = (
                f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('started')}"
                if holder
                else "another process"
            )
            raise RunLockedError(
                f"{self.path.parent} is in use by {who} (lock {self.path}): wait for that run "
                "to end or use another --run folder"
            ) from None
        f.seek(0)
        previous = _parse(f.read())
        self.took_over = previous or None
        f.seek(0)
        f.truncate()
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        f.write(json.dumps(record) + "\n")
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        import fcntl

        f, self._file = self._file, None
        if f is None:
            return
        try:
            f.seek(0)
            f.truncate()
            f.flush()
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
        finally:
            f.close()

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def _parse(text: str) -> dict:
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        return {}
    return data if isinstance(data, dict) else {}


__all__ = ["LOCK_NAME", "RunLock", "RunLockedError"]
