"""Worker process pools that end with the process that started them.

``process_pool(workers)`` is a ``concurrent.futures.ProcessPoolExecutor`` on the ``spawn`` start
method (CoACD, MuJoCo and the OpenMP runtimes are not fork-safe once loaded) whose workers ask
the kernel to kill them when their parent dies. Without that, a ``vmao-data run``, ``explore`` or
``evaluate`` killed by a signal it cannot handle (SIGKILL, the OOM killer, a closed terminal's
group) leaves its workers running under init, each still simulating: on a 2-core machine a few
such orphans starve everything after them.

Written by hand because the standard library exposes no parent-death signal; ``prctl(2)``'s
``PR_SET_PDEATHSIG`` through ctypes is three lines (Linux only: elsewhere the pool is a plain one).
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import multiprocessing
import os
import signal
import sys
from typing import Callable

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent: int) -> None:
    """Have the kernel send this process SIGKILL when its parent (pid ``parent``) exits; exit now
    if it already has (it died between spawning this process and this call)."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent:
        os._exit(1)


def _init(parent: int, initializer: Callable[[], None] | None) -> None:
    die_with_parent(parent)
    if initializer is not None:
        initializer()


def process_pool(workers: int, initializer: Callable[[], None] | None = None) -> concurrent.futures.ProcessPoolExecutor:
    """A spawn-context process pool of ``workers`` processes that die with this one; ``initializer``
    (picklable, no arguments) runs in each worker after that is arranged."""
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_init, initargs=(os.getpid(), initializer))
