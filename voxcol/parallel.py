"""A small persistent thread pool for splitting CPU launches over cores.

Warp runs one CPU launch on one thread but releases the GIL while it runs, so Python
threads that each launch a kernel on their own slice of the data use every core. The
simulator (``voxcol.simulator.Simulator(threads=...)``) splits each substep into two
phases, each a ``WorkerPool.run`` of one job per thread:

1. forces: thread 0 (the caller) starts ``forces`` from the external loads, runs the
   collisions and force terms, then its share of the springs into ``forces``;
   threads 1..T-1 run theirs, each into a PRIVATE force buffer (a row of a (T-1, N)
   array; no two threads ever write one array).
2. integrate: each thread takes a contiguous range of vertices, sums ``forces`` and
   the private rows in a fixed order (row 0, 1, ...), zeroes the rows, and steps.

Every sum is made in an order that depends on the thread count only, never on
timing, so a run is bit-identical to any other run with the same thread count.
"""

from __future__ import annotations

import os
import threading
import weakref
from typing import Callable, Sequence

import numpy as np

_STOP = object()


def resolve_threads(threads) -> int:
    """The thread count: None or 0 mean every core (``os.cpu_count()``), else an int >= 1."""
    if threads is None or (isinstance(threads, (int, np.integer)) and not isinstance(threads, bool) and threads == 0):
        return max(1, os.cpu_count() or 1)
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"threads must be None, 0 (all cores) or a positive integer, got {threads!r}")
    return int(threads)


def split_range(n: int, weights: Sequence[float]) -> list[tuple[int, int]]:
    """Contiguous ranges [lo, hi) covering 0..n, sized in proportion to ``weights``.

    Deterministic (a function of n and weights only); ranges may be empty.
    """
    w = np.asarray(weights, dtype=np.float64)
    if len(w) == 0 or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"weights must be non-negative with a positive sum, got {list(weights)}")
    edges = np.rint(np.concatenate([[0.0], np.cumsum(w)]) / w.sum() * n).astype(np.int64)
    edges[-1] = n
    return [(int(edges[i]), int(edges[i + 1])) for i in range(len(w))]


# A cell volume term's force or product (8 corners, 6 tetrahedra) costs about 4
# springs' (measured: 0.49 ms for 19 200 cells, 1.6 ms for 267 380 springs).
CELL_COST_IN_SPRINGS = 4


def spring_cuts(num_springs: int, threads: int, thread0_load: float) -> list[int]:
    """Cuts c_0 = 0 <= c_1 <= ... <= c_T = num_springs: thread t takes springs
    c_t .. c_{t+1}-1. Thread 0 also does ``thread0_load`` spring evaluations' worth of
    other work, so it takes that many fewer springs (none if that is more than its
    share); threads 1..T-1 split the rest evenly. Deterministic. Both integrators
    split their springs so (the explicit force phase and the implicit product).
    """
    ns, T = int(num_springs), int(threads)
    if T == 1:
        return [0, ns]
    share = (ns + thread0_load) / T
    first = min(ns, max(0, round(share - thread0_load)))
    return [0] + [first + round((ns - first) * t / (T - 1)) for t in range(T)]


class _PoolState:
    """What the worker threads share with the pool (not the pool itself, so that a
    dropped pool is collected and its finaliser stops the threads)."""

    def __init__(self, size: int):
        self.size = size
        self.jobs: list = [None] * size
        self.errors: list = [None] * size
        self.start = [threading.Lock() for _ in range(size)]
        self.done = [threading.Lock() for _ in range(size)]
        self.threads: list[threading.Thread] = []
        self.closed = False

    def loop(self, i: int) -> None:
        start, done = self.start[i], self.done[i]
        while True:
            start.acquire()
            job = self.jobs[i]
            if job is _STOP:
                done.release()
                return
            try:
                if job is not None:
                    job()
            except BaseException as e:  # handed to the caller
                self.errors[i] = e
            done.release()

    def stop(self) -> None:
        if self.closed:
            return
        self.closed = True
        for i in range(1, self.size):
            self.jobs[i] = _STOP
            self.start[i].release()
        for i in range(1, self.size):
            self.done[i].acquire()
        for t in self.threads:
            if t is not threading.current_thread():
                t.join(timeout=1.0)


class WorkerPool:
    """``size`` - 1 persistent daemon threads plus the caller.

    ``run(jobs)`` runs ``jobs[0]`` on the calling thread and ``jobs[i]`` on worker i
    at the same time, and returns when all are done (a fork-join; a job may be None).
    The hand-off is one lock release and one lock acquire per worker, a few
    microseconds each. An exception in any job is raised in the caller after all
    jobs have finished. ``close()`` (or dropping the pool) stops the workers.
    """

    def __init__(self, size: int, name: str = "voxcol"):
        self.size = int(size)
        if self.size < 1:
            raise ValueError(f"size must be at least 1, got {size!r}")
        st = self._state = _PoolState(self.size)
        for i in range(1, self.size):
            st.start[i].acquire()
            st.done[i].acquire()
            t = threading.Thread(target=st.loop, args=(i,), name=f"{name}-worker-{i}", daemon=True)
            t.start()
            st.threads.append(t)
        self._finalizer = weakref.finalize(self, st.stop)

    def run(self, jobs: Sequence[Callable[[], None] | None]) -> None:
        """Run one job per thread (``len(jobs) == size``) and wait for all of them."""
        st = self._state
        if st.closed:
            raise RuntimeError("the worker pool is closed")
        if len(jobs) != self.size:
            raise ValueError(f"need {self.size} jobs (one per thread), got {len(jobs)}")
        for i in range(1, self.size):
            st.jobs[i] = jobs[i]
            st.start[i].release()
        error = None
        try:
            if jobs[0] is not None:
                jobs[0]()
        except BaseException as e:
            error = e
        for i in range(1, self.size):
            st.done[i].acquire()
            if st.errors[i] is not None and error is None:
                error = st.errors[i]
            st.errors[i] = None
            st.jobs[i] = None
        if error is not None:
            raise error

    @property
    def closed(self) -> bool:
        return self._state.closed

    def close(self) -> None:
        """Stop the workers (idempotent)."""
        self._finalizer()
