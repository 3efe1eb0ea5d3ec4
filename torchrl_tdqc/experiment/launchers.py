"""Where the (seed, method) jobs run: in this process, over local worker processes, or on Ray.

A launcher maps a job function over a list of jobs and returns the results in the jobs'
order (``map``), or streams them as each job finishes (``imap_unordered``: the rollout
collection writes each job's shard as it arrives). Jobs are pure functions of their arguments (each seeds torch itself and uses one
thread), so every launcher gives the same numbers for the same jobs. The two pooled
launchers share one code path over the ``multiprocessing.Pool`` interface: a spawned
``multiprocessing`` pool on this machine, ``ray.util.multiprocessing.Pool`` on a Ray cluster.

Ray stays optional: it is imported only when a :class:`RayLauncher` is built.
"""
from __future__ import annotations

import functools
import multiprocessing
import sys
import threading
from typing import Any, Callable, Iterator, Protocol, Sequence

from tqdm.auto import tqdm
from tqdm.std import tqdm as std_tqdm

__all__ = ["Launcher", "LocalLauncher", "RayLauncher", "make_launcher"]


class Launcher(Protocol):
    name: str

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any], *, desc: str) -> list[Any]: ...

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]: ...

    def start(self) -> None: ...

    def close(self) -> None: ...

    @property
    def in_process(self) -> bool: ...


def _seed_of(job: Any) -> Any:
    return getattr(job, "seed", None)


def _label(job: Any) -> str:
    return str(getattr(job, "label", job))


def _init_worker() -> None:
    """Gives a pool worker's progress bars a thread lock instead of tqdm's multiprocessing one.

    tqdm's first bar in a process creates a named semaphore (a multiprocessing ``RLock``,
    which the scikit-learn import names ``/loky-...`` through joblib); a worker's own lock
    guards nothing shared, and a worker the pool terminates never unregisters it, so a
    successful run ended with "leaked semaphore objects" warnings (and, in Ray workers, a
    ``KeyError: '/loky-...'`` traceback from the resource tracker). A thread lock creates none.
    """
    std_tqdm.set_lock(threading.RLock())


def _indexed(fn: Callable[[Any], Any], item: tuple[int, Any]) -> tuple[int, Any]:
    index, job = item
    return index, fn(job)


def _pool_imap(pool: Any, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
    """``(index, fn(job))`` for ``jobs`` on a ``multiprocessing.Pool``-like ``pool``, as each finishes.

    The one code path of both pooled launchers: ``map`` puts these back in the jobs' order.
    """
    yield from pool.imap_unordered(functools.partial(_indexed, fn), list(enumerate(jobs)))


def _pool_map(pool: Any, fn: Callable[[Any], Any], jobs: Sequence[Any], *, desc: str, progress: bool) -> list[Any]:
    """``fn`` over ``jobs`` on a ``multiprocessing.Pool``-like ``pool``, in the jobs' order, with a bar."""
    results: dict[int, Any] = {}
    with tqdm(total=len(jobs), desc=desc, disable=not progress, file=sys.stderr) as bar:
        for index, result in _pool_imap(pool, fn, jobs):
            results[index] = result
            bar.set_postfix_str(f"seed {_seed_of(jobs[index])} {_label(jobs[index])}")
            bar.update(1)
    return [results[i] for i in range(len(jobs))]


class LocalLauncher:
    """Runs the jobs on this machine: in this process, or over ``num_workers`` worker processes.

    With one worker the jobs run one after the other with a bar over seeds, one over the
    seed's methods (and the jobs' own epoch bars); with more, a spawned ``multiprocessing``
    pool runs them side by side (one thread each) under a bar over jobs. The numbers are
    the same either way: every job seeds itself. The pool starts at :meth:`start` or the
    first ``map`` and serves every later one (the tuning and the evaluation phase: its
    workers keep the datasets they loaded) until :meth:`close`.

    Keyword Args:
        num_workers (int): worker processes; 1 runs in this process. Defaults to 1.
        progress (bool): show the bars.

    Examples:
        >>> LocalLauncher(progress=False).map(abs, [-2, 3], desc="demo")
        [2, 3]
    """

    name = "local"

    def __init__(self, *, num_workers: int = 1, progress: bool = True) -> None:
        if int(num_workers) < 1:
            raise ValueError(f"launcher.num_workers={num_workers}; expected >= 1")
        self.num_workers = int(num_workers)
        self.progress = progress
        self._pool: Any = None

    @property
    def in_process(self) -> bool:
        return self.num_workers == 1

    def start(self) -> None:
        """Starts the worker pool now (nothing to start in process); ``map`` would start it otherwise.

        A spawned worker is a fresh interpreter that imports the job code, about 5 s of one
        core each. Started while this process works on one core (recording demonstrations,
        behaviour cloning), that start-up runs on the idle one instead of delaying the first jobs.
        """
        if not self.in_process and self._pool is None:
            self._pool = multiprocessing.get_context("spawn").Pool(self.num_workers, initializer=_init_worker)

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any], *, desc: str) -> list[Any]:
        jobs = list(jobs)
        if not self.in_process and len(jobs) > 1:
            self.start()
            return _pool_map(self._pool, fn, jobs, progress=self.progress,
                             desc=f"{desc}: (seed, method) jobs on {self.num_workers} workers")
        seeds: list[Any] = []
        for job in jobs:
            if _seed_of(job) not in seeds:
                seeds.append(_seed_of(job))
        results: dict[int, Any] = {}
        for seed in tqdm(seeds, desc=f"{desc}: seeds", disable=not self.progress, file=sys.stderr):
            batch = [i for i, job in enumerate(jobs) if _seed_of(job) == seed]
            bar = tqdm(batch, desc=f"{desc}: seed {seed}: methods", leave=False, disable=not self.progress,
                       file=sys.stderr)
            for i in bar:
                bar.set_postfix_str(_label(jobs[i]))
                results[i] = fn(jobs[i])
        return [results[i] for i in range(len(jobs))]

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, fn(job))`` for every job as it finishes (in order in this process); no bar: the caller's.

        Examples:
            >>> sorted(LocalLauncher(progress=False).imap_unordered(abs, [-2, 3]))
            [(0, 2), (1, 3)]
        """
        jobs = list(jobs)
        if not self.in_process and len(jobs) > 1:
            self.start()
            yield from _pool_imap(self._pool, fn, jobs)
            return
        for index, job in enumerate(jobs):
            yield index, fn(job)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None


class RayLauncher:
    """Runs the jobs on a Ray cluster through ``ray.util.multiprocessing.Pool`` (``num_cpus_per_job`` CPUs each).

    Keyword Args:
        address (str, optional): the cluster to join (``"auto"``, ``"ray://host:10001"``);
            ``None`` starts a local Ray instance with ``num_cpus`` CPUs.
        num_cpus (int, optional): CPUs of the local instance (ignored with an address).
        num_cpus_per_job (float): CPUs reserved by each pool worker. Defaults to 1.
        runtime_env (dict, optional): Ray runtime environment (e.g. ``pip``/``env_vars`` on a
            remote cluster). Workers need ``torchrl_tdqc`` installed: the job function is the library's.
        progress (bool): a bar over finished jobs.
    """

    name = "ray"

    def __init__(
        self,
        *,
        address: str | None = None,
        num_cpus: int | None = None,
        num_cpus_per_job: float = 1.0,
        runtime_env: dict | None = None,
        progress: bool = True,
    ) -> None:
        try:
            import ray
            from ray.util.multiprocessing import Pool
        except ImportError as err:  # pragma: no cover - exercised only without the extra
            raise ImportError(
                "launcher=ray needs Ray: pip install -c constraints.txt -e '.[ray]' (or use launcher=local)"
            ) from err
        self._ray, self._pool_class = ray, Pool
        self._init_kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
        if address:
            self._init_kwargs["address"] = address
        elif num_cpus is not None:
            self._init_kwargs["num_cpus"] = int(num_cpus)
        if runtime_env:
            self._init_kwargs["runtime_env"] = dict(runtime_env)
        self.num_cpus_per_job = float(num_cpus_per_job)
        self._started_here = False
        self._pool: Any = None
        self.progress = progress

    @property
    def in_process(self) -> bool:
        return False

    def start(self) -> None:
        """Joins or starts the cluster and its worker pool, once; ``map`` would do it otherwise.

        Nothing starts before a job needs it, so a collection whose dataset is already cached
        never starts Ray (several seconds and a cluster's worth of processes).
        """
        if self._pool is not None:
            return
        ray = self._ray
        if not ray.is_initialized():
            ray.init(**self._init_kwargs)
            self._started_here = True
        workers = max(1, int(ray.cluster_resources().get("CPU", 1) // self.num_cpus_per_job))
        self._pool = self._pool_class(processes=workers, initializer=_init_worker,
                                      ray_remote_args={"num_cpus": self.num_cpus_per_job})

    @property
    def started(self) -> bool:
        """Whether the worker pool runs (the cluster was joined or started)."""
        return self._pool is not None

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any], *, desc: str) -> list[Any]:
        self.start()
        return _pool_map(self._pool, fn, list(jobs), desc=f"{desc}: (seed, method) jobs on Ray",
                         progress=self.progress)

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, fn(job))`` for every job as its Ray worker finishes it; no bar: the caller's."""
        self.start()
        yield from _pool_imap(self._pool, fn, list(jobs))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool = None
        if self._started_here and self._ray.is_initialized():
            self._ray.shutdown()
        self._started_here = False


def make_launcher(cfg: Any, *, progress: bool = True) -> Launcher:
    """The launcher a ``launcher`` config group asks for (``name: local`` or ``name: ray``)."""
    name = cfg.get("name", "local")
    if name == "local":
        return LocalLauncher(num_workers=int(cfg.get("num_workers", 1)), progress=progress)
    if name == "ray":
        runtime_env = cfg.get("runtime_env") or None
        return RayLauncher(
            address=cfg.get("address") or None,
            num_cpus=cfg.get("num_cpus"),
            num_cpus_per_job=cfg.get("num_cpus_per_job", 1),
            runtime_env=dict(runtime_env) if runtime_env else None,
            progress=progress,
        )
    raise ValueError(f"launcher.name={name!r}; expected 'local' or 'ray'")
