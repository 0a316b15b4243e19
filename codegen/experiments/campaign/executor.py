"""Local worker processes and a Dask cluster behind one small interface (one code path).

Both hand out ``concurrent.futures``-style futures (``result()``, ``done()``); the campaign's
scheduler only calls :meth:`Executor.submit`, :meth:`Executor.wait_first`,
:meth:`Executor.share` and :meth:`Executor.close`:

- :class:`LocalExecutor`: a ``ProcessPoolExecutor`` (forkserver: workers start from a clean
  process that has imported the flight code). A worker that dies breaks the pool: the futures
  in flight fail (their flights become failed rows) and the next submit starts a new pool.
- :class:`DaskExecutor`: ``distributed.Client(address)`` on an existing scheduler; the crate
  bytes are scattered to the workers once (``share``), tasks are retried on lost workers.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterable
from multiprocessing.connection import Connection
from typing import Any, Protocol


class Executor(Protocol):
    """What the campaign needs of an executor."""

    #: How many flights can run at once (worker processes / Dask worker threads).
    slots: int
    #: A short description for messages, e.g. "2 local workers".
    description: str

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any: ...

    def wait_first(self, futures: Iterable[Any]) -> tuple[set[Any], set[Any]]: ...

    def share(self, obj: Any) -> Any: ...

    def close(self) -> None: ...


def default_workers() -> int:
    """The number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _single_thread(alive: Connection) -> None:
    """Worker initializer: one BLAS/OpenMP thread per worker (one solver thread per flight),
    and an exit as soon as the campaign process is gone (``alive``, the read end of its pipe,
    reaches its end): a killed campaign otherwise leaves workers waiting for tasks forever."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    threading.Thread(target=_exit_when_closed, args=(alive,), daemon=True).start()


def _exit_when_closed(alive: Connection) -> None:
    with contextlib.suppress(EOFError):
        alive.recv()  # nothing is ever sent: returns only at the pipe's end
    os._exit(1)


class LocalExecutor:
    """``workers`` local processes (see the module docstring)."""

    def __init__(self, workers: int | None = None):
        n = default_workers() if workers is None else int(workers)
        if n < 1:
            raise ValueError(f"--workers {workers}: must be >= 1")
        self.slots = n
        self.description = f"{n} local worker{'s' if n != 1 else ''}"
        methods = multiprocessing.get_all_start_methods()
        self._ctx = multiprocessing.get_context(
            "forkserver" if "forkserver" in methods else "spawn"
        )
        if self._ctx.get_start_method() == "forkserver":
            self._ctx.set_forkserver_preload(["codegen.experiments.campaign.flight"])
        self._pool: cf.ProcessPoolExecutor | None = None
        self._alive, self._alive_w = self._ctx.Pipe(duplex=False)  # this process holds _alive_w

    def _get_pool(self) -> cf.ProcessPoolExecutor:
        if self._pool is None or getattr(self._pool, "_broken", False):
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = cf.ProcessPoolExecutor(
                self.slots,
                mp_context=self._ctx,
                initializer=_single_thread,
                initargs=(self._alive,),
            )
        return self._pool

    def submit(self, fn: Callable[..., Any], *args: Any) -> cf.Future:
        return self._get_pool().submit(fn, *args)

    def wait_first(self, futures: Iterable[Any]) -> tuple[set[Any], set[Any]]:
        done, pending = cf.wait(list(futures), return_when=cf.FIRST_COMPLETED)
        return set(done), set(pending)

    def share(self, obj: Any) -> Any:
        return obj  # pickled with each task (a few hundred kB per batch)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._alive.close()
        self._alive_w.close()


class DaskExecutor:
    """The workers of a running Dask scheduler at ``address`` (``tcp://HOST:PORT``)."""

    def __init__(self, address: str, timeout_s: float = 5.0, retries: int = 2):
        try:
            from distributed import Client
        except ImportError as e:
            raise ValueError(
                "--scheduler needs the distributed package (pip install -e '.[cluster]')"
            ) from e
        try:
            self._client = Client(address, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise ValueError(
                f"--scheduler {address}: cannot reach the Dask scheduler ({type(e).__name__}: {e})"
            ) from None
        workers = self._client.scheduler_info().get("workers", {})
        if not workers:
            try:
                self._client.wait_for_workers(1, timeout=timeout_s)
            except (OSError, TimeoutError):
                self._client.close()
                raise ValueError(f"--scheduler {address}: the scheduler has no workers") from None
            workers = self._client.scheduler_info().get("workers", {})
        self.slots = max(1, sum(int(w.get("nthreads", 1)) for w in workers.values()))
        self.description = f"Dask at {address} ({len(workers)} workers, {self.slots} threads)"
        self._retries = retries

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        return self._client.submit(fn, *args, pure=False, retries=self._retries)

    def wait_first(self, futures: Iterable[Any]) -> tuple[set[Any], set[Any]]:
        """Block until one future is done (callbacks on this client's futures: no default
        client needed)."""
        fs = list(futures)
        wake = threading.Event()
        for f in fs:
            f.add_done_callback(lambda _f: wake.set())
        while True:
            wake.clear()
            done = {f for f in fs if f.done()}
            if done:
                return done, set(fs) - done
            wake.wait(1.0)

    def share(self, obj: Any) -> Any:
        return self._client.scatter(obj, broadcast=True, hash=False)

    def close(self) -> None:
        self._client.close()


def open_executor(workers: int | None = None, scheduler: str | None = None) -> Executor:
    """A :class:`DaskExecutor` on ``scheduler`` when given, else a :class:`LocalExecutor`."""
    if scheduler:
        if workers is not None:
            raise ValueError(
                "--workers and --scheduler exclude each other (the cluster's "
                "workers fly the flights)"
            )
        return DaskExecutor(scheduler)
    return LocalExecutor(workers)


__all__ = ["DaskExecutor", "Executor", "LocalExecutor", "default_workers", "open_executor"]
