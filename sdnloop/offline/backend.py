"""Where the tasks of ``sweep`` and ``simulate`` run: here, one after another (the default), or on a
Dask distributed cluster (``--workers N`` starts a local one, ``--scheduler tcp://HOST:PORT`` uses
one already running).

A backend maps a module-level function over a list of tasks and yields ``(index, result)`` as each
finishes, in any order; the callers put results back in task order before adding anything up, so
the numbers do not depend on the backend (each task carries its own random stream). A task whose
worker dies is rerun elsewhere by Dask; one that keeps killing workers raises, and the caller keeps
what had finished.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from sdnloop.errors import InputError, SdnloopError

_SCHEDULER = re.compile(r"^tcp://[A-Za-z0-9.\-\[\]:]+:\d{1,5}$")
#: Bounded wait for a scheduler and its workers to answer.
CONNECT_TIMEOUT_S = 30.0


class SerialBackend:
    """Every task in this process, in order."""

    name = "serial"

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        for i, task in enumerate(tasks):
            yield i, fn(task)

    def run_chained(self, first: Callable[[Any], Any], middle: Callable[[Any, int], Any],
                    last: Callable[[Any, list], Any], tasks: Sequence[Any], fan: int
                    ) -> Iterator[tuple[int, Any]]:
        """Per task ``t``: ``a = first(t)``, ``m_j = middle(a, j)`` for ``j < fan``, then
        ``last(a, [m_0, ...])``; yields ``(index, last's result)``."""
        for i, task in enumerate(tasks):
            head = first(task)
            yield i, last(head, [middle(head, j) for j in range(fan)])

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "workers": 1}

    def close(self) -> None:
        pass

    def __enter__(self) -> SerialBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DaskBackend:
    """Tasks on a Dask distributed cluster, a local one of ``workers`` processes or ``scheduler``'s.

    ``distributed`` is imported here and only here: it costs about a second and pulls in tornado,
    so the commands that run serially, and every other command, never pay for it."""

    name = "dask"

    def __init__(self, workers: int | None = None, scheduler: str | None = None) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise InputError("--workers/--scheduler: needs the dask extra (pip install 'sdnloop[dask]')") \
                from None
        self.cluster = None
        if scheduler is None:
            # one thread per worker process: the tasks are numpy loops that hold the GIL between calls
            self.cluster = LocalCluster(n_workers=workers or 1, threads_per_worker=1, processes=True,
                                        # ":0": its HTTP endpoint on a free port, never a fixed one
                                        host="127.0.0.1", dashboard_address=":0",
                                        scheduler_kwargs={"dashboard": False}, worker_dashboard_address=None,
                                        # a task's failure, or a lost worker, reaches the caller as
                                        # the future's exception; what this private cluster's
                                        # processes log is chatter, such as a worker's heartbeat
                                        # racing the scheduler's close on a busy machine, and would
                                        # break --json's clean stderr
                                        silence_logs=logging.CRITICAL)
            address = self.cluster.scheduler_address
        else:
            address = scheduler
        try:
            self.client = Client(address, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            self.close()
            raise InputError(f"--scheduler: no Dask scheduler answered at {address} "
                             f"({type(exc).__name__})") from None
        self.address = address

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        from distributed import as_completed

        # pure=False: equal tasks are still separate work (Dask would otherwise hash and merge them)
        futures = self.client.map(fn, list(tasks), pure=False)
        yield from self._results(futures, as_completed)

    def _results(self, futures: list, as_completed) -> Iterator[tuple[int, Any]]:
        """``(index, result)`` of each future as it finishes; a lost worker's task rerun by Dask, one
        that killed workers too often an :class:`SdnloopError`; the rest cancelled on the way out."""
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for future in as_completed(futures):
                try:
                    result = future.result()
                except SdnloopError:
                    raise
                except Exception as exc:
                    if type(exc).__name__ == "KilledWorker":
                        raise SdnloopError(f"a Dask worker was lost running task {index[future.key]} "
                                           "too often; what finished is kept") from None
                    raise
                yield index[future.key], result
        finally:
            for f in futures:
                f.cancel()

    def run_chained(self, first: Callable[[Any], Any], middle: Callable[[Any, int], Any],
                    last: Callable[[Any, list], Any], tasks: Sequence[Any], fan: int
                    ) -> Iterator[tuple[int, Any]]:
        """:meth:`SerialBackend.run_chained` as a Dask graph: each task's ``fan`` middles run on any
        workers once its ``first`` is done (Dask moves ``first``'s result to them), its ``last`` once
        they all are."""
        from distributed import as_completed

        submit = self.client.submit
        lasts = []
        for task in tasks:
            head = submit(first, task, pure=False)
            lasts.append(submit(last, head, [submit(middle, head, j, pure=False) for j in range(fan)],
                                pure=False))
        yield from self._results(lasts, as_completed)

    def describe(self) -> dict[str, Any]:
        info = self.client.scheduler_info()
        return {"backend": self.name, "scheduler": self.address if self.cluster is None else "local",
                "workers": len(info.get("workers", {}))}

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self) -> DaskBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def add_backend_options(parser) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--workers", type=int, default=None, metavar="N",
                       help="run the tasks on a local Dask cluster of N worker processes (dask extra)")
    group.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help="run the tasks on the Dask cluster of this scheduler (dask extra)")
    parser.add_argument("--batch-runs", type=int, default=None, metavar="R",
                        help="runs per task (default 4000); a seed's numbers depend on it, not on workers")


def backend_options(args) -> tuple[int | None, str | None]:
    """``(--workers, --scheduler)``, checked; a bad value is an :class:`InputError`."""
    workers = getattr(args, "workers", None)
    scheduler = getattr(args, "scheduler", None)
    if workers is not None and workers < 1:
        raise InputError(f"--workers: expected a whole number >= 1, got {workers}")
    if scheduler is not None and not _SCHEDULER.match(scheduler):
        raise InputError(f"--scheduler: expected tcp://HOST:PORT, got {scheduler!r}")
    batch_runs_of(args)
    return workers, scheduler


def open_backend(args) -> SerialBackend | DaskBackend:
    """The backend the options ask for."""
    workers, scheduler = backend_options(args)
    if workers is None and scheduler is None:
        return SerialBackend()
    return DaskBackend(workers, scheduler)


def batch_runs_of(args) -> int:
    from sdnloop.offline.montecarlo import BATCH_RUNS

    value = getattr(args, "batch_runs", None)
    if value is None:
        return BATCH_RUNS
    if value < 1:
        raise InputError(f"--batch-runs: expected a whole number >= 1, got {value}")
    return int(value)
