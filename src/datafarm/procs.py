"""Processes that end with the process that started them, and one writer per output folder.

`multiprocessing`'s pool workers outlive a parent that is killed with SIGKILL (an out-of-memory
kill, `kill -9`, a batch scheduler's hard stop): nothing runs in the parent to stop them, and a
worker only notices when it next talks to the pool. Measured on `datafarm generate --workers 2`
before this module: 35 s after a SIGKILL of the parent both workers were still planning at full
CPU (790-840 MB each), and they went only when their attempts ended, about 90 s after the kill,
so a resumed run shared the cores with them.

`die_with_parent` makes a pool worker go when its parent does. On Linux the kernel delivers
SIGKILL (`prctl(PR_SET_PDEATHSIG)`); elsewhere a daemon thread waits on the sentinel that
`multiprocessing` keeps open to the parent. No maintained library offers this for
`multiprocessing` pools (torch does it only inside `torch.multiprocessing.spawn`), hence the few
lines here.
"""

from __future__ import annotations

import errno
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from datafarm.errors import OutputError

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent() -> None:
    """Call first thing in a `multiprocessing` worker (a pool's initializer): SIGKILL this
    process when the process that started it exits; exit at once if it already has. A no-op
    outside a `multiprocessing` child.

    Linux's death signal follows the parent *thread* that started the worker: pool workers are
    started by the thread that builds the pool (or by the pool's own handler thread), and both
    live as long as the pool."""
    parent = multiprocessing.parent_process()
    if parent is None or parent.pid is None:
        return
    armed = False
    if sys.platform.startswith("linux"):
        import ctypes

        armed = ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    if not armed:  # pragma: no cover - macOS, or a kernel that refuses prctl
        sentinel = parent.sentinel
        threading.Thread(
            target=_exit_when_ready, args=(sentinel,), name="datafarm-parent-watch", daemon=True
        ).start()
    if os.getppid() != parent.pid:  # the parent died while this process was starting
        os._exit(1)


def _exit_when_ready(sentinel: int) -> None:  # pragma: no cover - see die_with_parent
    multiprocessing.connection.wait([sentinel])
    os._exit(1)


@contextmanager
def exclusive_writer(root: Path, what: str) -> Iterator[None]:
    """Hold an exclusive lock on the folder `root` (created if missing) while the block runs;
    OutputError naming `root` at once if another process holds it.

    Two `datafarm generate` runs on one --out would each commit the next seed's episode, and
    the dataset would hold duplicates. The lock is `flock` on the folder itself, so it needs no
    file of its own, survives `--overwrite` (which empties the folder but keeps it) and goes
    with the process that holds it, however that process ends (SIGKILL included). Spawned
    workers do not inherit it (Python's descriptors are not inheritable). Where the file
    system cannot lock a folder (some NFS mounts) or the platform has no `flock`, the block
    runs unlocked: one run per folder is then up to the user."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd = os.open(root, os.O_RDONLY)
    except OSError as exc:
        raise OutputError(f"{root}: cannot open the folder ({exc.strerror or exc})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise OutputError(
                    f"{root}: another {what} is writing here; wait for it to end, or choose another --out"
                ) from None
            if exc.errno not in (errno.EBADF, errno.ENOLCK, errno.EINVAL, errno.ENOTSUP):
                raise
        yield
    finally:
        os.close(fd)  # releases the lock
