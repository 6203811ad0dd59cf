"""Where many replays run: a small :class:`Executor` protocol and three implementations.

``map(fn, items)`` returns ``fn(item)`` for every item, in the items' order; ``fn`` and the
items must pickle (the jobs are :class:`~dynest.tools.replay.run.ReplayJob`). A fleet's logs
can go to an existing Dask cluster (:class:`DaskExecutor` with its scheduler address); the
``dask`` extra installs ``dask.distributed``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol, TypeVar

from dynest.companion.errors import DynestError

__all__ = ["Executor", "SerialExecutor", "ProcessExecutor", "DaskExecutor", "make_executor"]

T = TypeVar("T")
R = TypeVar("R")


class Executor(Protocol):
    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterable[R]: ...

    def close(self) -> None: ...


class SerialExecutor:
    """In this process, one after the other."""

    def map(self, fn, items):
        return [fn(i) for i in items]

    def close(self) -> None:
        pass


class ProcessExecutor:
    """``jobs`` worker processes on this machine (concurrent.futures)."""

    def __init__(self, jobs: int) -> None:
        self.jobs = int(jobs)

    def map(self, fn, items):
        from concurrent.futures import ProcessPoolExecutor

        if len(items) <= 1 or self.jobs <= 1:
            return [fn(i) for i in items]
        with ProcessPoolExecutor(max_workers=min(self.jobs, len(items))) as pool:
            return list(pool.map(fn, items))

    def close(self) -> None:
        pass


class DaskExecutor:
    """A ``dask.distributed`` cluster: ``address`` of its scheduler, or a ``client`` the
    caller owns, or (neither) a local cluster of ``jobs`` worker processes for this run."""

    def __init__(self, address: str | None = None, *, client: Any = None,
                 jobs: int = 1, processes: bool = True) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:
            raise DynestError("--executor dask needs the optional 'dask' extra "
                              "(dask.distributed): pip install 'dynest[dask]'") from exc
        self._own: list[Any] = []
        if client is None:
            if address:
                client = Client(address)
            else:
                cluster = LocalCluster(n_workers=max(1, int(jobs)), threads_per_worker=1,
                                       processes=processes, dashboard_address=None)
                self._own.append(cluster)
                client = Client(cluster)
            self._own.insert(0, client)
        self.client = client

    def map(self, fn, items):
        futures = self.client.map(fn, list(items), pure=False)
        return self.client.gather(futures)

    def close(self) -> None:
        for o in self._own:
            o.close()
        self._own.clear()


def make_executor(kind: str, jobs: int, scheduler: str | None = None) -> Executor:
    if kind == "dask":
        return DaskExecutor(scheduler, jobs=jobs)
    if kind == "process":
        return ProcessExecutor(jobs)
    return SerialExecutor()
