"""Worker pools: processes that die with the invocation (Linux ``PR_SET_PDEATHSIG``, a watchdog elsewhere), in a
spawn pool, or threads of this process."""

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


class _LazyPool:
    """A ``concurrent.futures`` executor made on first use (``_make``) and kept across ``run`` calls (a grid's two
    stages share it: workers keep their open tracking store and dataset)."""

    kind = ""

    def __init__(self, workers: int):
        self.workers = workers
        self._pool: cf.Executor | None = None

    def _make(self) -> cf.Executor:
        raise NotImplementedError

    def get(self) -> cf.Executor:
        if self._pool is None:
            self._pool = self._make()
        return self._pool

    def close(self, wait: bool = True) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool = None


class SpawnPool(_LazyPool):
    """Spawn worker processes (``_worker_init``: they die with the invocation)."""

    kind = "process"

    def __init__(self, workers: int, threads: int):
        super().__init__(workers)
        self.threads = threads

    def _make(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                      initializer=_worker_init, initargs=(self.threads, os.getpid()))

    def kill(self) -> None:
        """Stop now (Ctrl-C): SIGTERM the workers; their open runs are marked stale by the next run."""
        if self._pool is not None:
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
            self.close(wait=False)


class ThreadWorkers(_LazyPool):
    """Threads of this process (``BatchedExecutor(worker_kind="thread")``): groups on one GPU then share one CUDA
    context, each on its own stream, so their kernels run side by side instead of the card time-slicing between
    processes. A thread cannot be killed: ``kill`` sets ``stop``, which every group's loop reads after each
    epoch (``sv.train_batched.batched_options``), and waits for the threads."""

    kind = "thread"

    def __init__(self, workers: int):
        super().__init__(workers)
        self.stop = threading.Event()

    def _make(self) -> cf.ThreadPoolExecutor:
        self.stop.clear()
        return cf.ThreadPoolExecutor(self.workers, thread_name_prefix="sv-group")

    def kill(self) -> None:
        self.stop.set()
        self.close(wait=True)  # the loops end after their epoch; their runs end KILLED


def collect(finished: Iterable[cf.Future], running: dict, pool: _LazyPool, done: Callable, failed: Callable) -> None:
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
            failed(item, failure_reason(exc, f"worker {pool.kind} failed: "))
        else:
            done(item, result)
    if broken:
        for fut, item in list(running.items()):
            running.pop(fut)
            failed(item, "worker process died")
        pool.close(wait=False)
