"""Worker processes that die with the invocation (Linux ``PR_SET_PDEATHSIG``, a watchdog elsewhere), in a spawn pool."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures.process import BrokenProcessPool  # imported here: cf.process exists only once imported

import torch

from sv.errors import failure_reason


def _die_with_parent(parent_pid: int) -> None:
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(1.0)

    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(target=watch, daemon=True, name="sv-parent-watch").start()


def _worker_init(threads: int, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the invocation's to handle
    torch.set_num_threads(threads)


class SpawnPool:
    """A spawn ``ProcessPoolExecutor`` started on first use and kept across ``run`` calls (a grid's two
    stages share it: workers keep their open tracking store and dataset)."""

    kind = "process"

    def __init__(self, workers: int, threads: int):
        self.workers, self.threads = workers, threads
        self._pool: cf.ProcessPoolExecutor | None = None

    def get(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            self._pool = cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                                initializer=_worker_init, initargs=(self.threads, os.getpid()))
        return self._pool

    def close(self, wait: bool = True) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool = None

    def kill(self) -> None:
        """Stop now (Ctrl-C): SIGTERM the workers; their open runs are marked stale by the next run."""
        if self._pool is not None:
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
            self.close(wait=False)


def collect(finished: Iterable[cf.Future], running: dict, pool: SpawnPool, done: Callable, failed: Callable) -> None:
    """Hand the ``finished`` futures of one pool to ``done(item, result)`` (``running``: future -> item, popped);
    a future that raised goes to ``failed(item, reason)``. A dead worker (``BrokenProcessPool``) takes the whole
    pool: its other running items fail too and the pool is closed (``get`` starts a fresh one)."""
    broken = False
    for fut in finished:
        item = running.pop(fut)
        try:
            result = fut.result()
        except BrokenProcessPool as exc:
            broken = True
            failed(item, failure_reason(exc, "worker process died: "))
        except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable argument or result
            failed(item, failure_reason(exc, f"worker {getattr(pool, 'kind', 'process')} failed: "))
        else:
            done(item, result)
    if broken:
        for fut, item in list(running.items()):
            running.pop(fut)
            failed(item, "worker process died")
        pool.close(wait=False)
