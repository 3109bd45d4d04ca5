"""Where an experiment's work items run (issue 17, item 8): a local process pool by
default, or a Dask distributed cluster when a scheduler address is given.

A work item is one method on one team (`common.call_method`): a pure function of its
arguments, seeded on its own, so the rows are the same whichever process, machine or order
ran it (tests/test_experiments.py compares a Dask run's rows with a serial run's).  No
home-made scheduling: `concurrent.futures.ProcessPoolExecutor` locally, `distributed.Client`
for a cluster.

    with engine.use("tcp://scheduler:8786"):   # or "local" for the default pool,
        run("grid", out)                        # or "serial" for this process alone
"""

from __future__ import annotations

import contextlib
import contextvars
import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator, Sequence

_SCHEDULER: contextvars.ContextVar[str] = contextvars.ContextVar("scheduler", default="local")


@contextlib.contextmanager
def use(scheduler: str | None) -> Iterator[None]:
    """Run the experiments' work items on `scheduler` within this block: "local" (a process
    per CPU, the default), "serial", or a Dask scheduler's address ("tcp://host:8786")."""
    scheduler = scheduler or "local"
    if scheduler not in ("local", "serial") and "://" not in scheduler:
        raise ValueError(f"scheduler {scheduler!r}: local, serial, or a Dask scheduler's "
                         "address such as tcp://host:8786")
    token = _SCHEDULER.set(scheduler)
    try:
        yield
    finally:
        _SCHEDULER.reset(token)


def scheduler() -> str:
    return _SCHEDULER.get()


def map_ordered(fn: Callable, jobs: Sequence, on_done: Callable[[], None] = lambda: None
                ) -> Iterable:
    """fn over jobs, results in the jobs' order, wherever the current scheduler says."""
    where = scheduler()
    if where == "serial" or len(jobs) <= 1 or (where == "local" and (os.cpu_count() or 1) == 1):
        for job in jobs:
            yield fn(job)
            on_done()
        return
    if where == "local":
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(os.cpu_count(),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            for out in pool.map(fn, jobs, chunksize=1):
                yield out
                on_done()
        return
    try:
        from distributed import Client
    except ImportError:
        raise ValueError(f"scheduler {where}: Dask is not installed (pip install "
                         "'dask[distributed]')") from None
    try:
        client = Client(where, timeout="10s")
    except OSError as exc:
        raise ValueError(f"scheduler {where}: cannot connect ({exc})") from None
    with client:
        futures = client.map(fn, jobs, pure=False)  # one task per job, in order
        for fut in futures:
            yield fut.result()
            on_done()
