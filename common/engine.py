"""Where a command's jobs run: the local process pool (the default) or Ray, behind one function (docs/scaling.md).

    for result in map_jobs(describe_log, jobs, workers=workers):          # was pool.imap(describe_log, jobs)
    for row in map_jobs(_run_one, jobs, engine="ray", ray_address="auto", ordered=False): ...

Results come back in job order (as `Pool.imap`), or as jobs finish with `ordered=False` (as `imap_unordered`): a
job's result must carry what it needs to be placed (the collector's rows carry their route), since Ray finishes
jobs in any order. `fn` and the jobs must be picklable; `fn` a module-level function.

Ray runs each job as a task with one CPU. A task whose worker process dies (a simulator's segfault, the OOM
killer, a lost node) is run again up to `ray_retries` times; a job that raises is not (its exception is the
job's, raised here as it is in the pool). A job whose worker died on every try gives `on_lost(job, error)` in
place of its result, or raises `JobLost` without `on_lost`. A worker process runs one job at a time and keeps its
per-process state (the collector's simulator: libsumo holds one simulation per process, reloaded for each route)
between jobs, as a pool worker does; `ray_max_calls=1` gives every job a fresh process instead.

Without `ray_address`, a local Ray of `workers` CPUs is started and shut down at the end; with one (a "host:port",
or "auto" for the cluster this machine is part of) the cluster's CPUs decide how many jobs run at once.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

from .errors import BadValue, MissingDependency, Terminated, worker_pool

ENGINES = ("pool", "ray")
RAY_RETRIES = 3  # runs of a job after its worker died: a simulator crash, not a bug, is what this absorbs
RAY_INSTALL = 'pip install "promptdrive[ray]"'

_initialised: set[Callable] = set()  # per Ray worker process: the initializers already run in it


class JobLost(Exception):
    """A job whose worker process died on every try (Ray only: a pool never reports a dead worker's job)."""


def check_engine(engine: str, ray_address: str | None = None) -> None:
    """Refuse an unknown engine, an address without Ray, and Ray when it is not installed (BadValue,
    MissingDependency: exit 2 in the commands)."""
    if engine not in ENGINES:
        raise BadValue(f"--engine {engine!r} is unknown: expected one of {', '.join(ENGINES)}")
    if ray_address is not None and engine != "ray":
        raise BadValue(f"--ray-address {ray_address!r} needs --engine ray (the process pool runs on this machine)")
    if engine == "ray":
        _import_ray()


def _import_ray():
    try:
        import ray
    except ImportError:
        raise MissingDependency(f"--engine ray needs Ray, which is not installed: {RAY_INSTALL}") from None
    return ray


def map_jobs(fn: Callable, jobs: Iterable, engine: str = "pool", workers: int = 1, ray_address: str | None = None,
             initializer: Callable | None = None, ordered: bool = True, ray_retries: int = RAY_RETRIES,
             ray_max_calls: int = 0, on_lost: Callable | None = None) -> Iterator:
    """`fn(job)` of every job, in job order (or as they finish with `ordered=False`), run by `engine`. The pool runs
    jobs in this process when `workers` is 1 or there is one job. `initializer` runs once in each worker process
    before its first job. Leaving the loop early (break, an exception, Ctrl-C) stops the jobs still running."""
    check_engine(engine, ray_address)
    jobs = list(jobs)
    if engine == "ray":
        return _ray_map(fn, jobs, workers, ray_address, initializer, ordered, ray_retries, ray_max_calls, on_lost)
    return _pool_map(fn, jobs, workers, initializer, ordered)


def _pool_map(fn, jobs, workers, initializer, ordered) -> Iterator:
    if workers <= 1 or len(jobs) <= 1:
        if initializer is not None:
            initializer()
        yield from map(fn, jobs)
        return
    pool = worker_pool(min(workers, len(jobs)), initializer)
    try:
        yield from (pool.imap if ordered else pool.imap_unordered)(fn, jobs)
        pool.close()
    finally:
        pool.terminate()  # a no-op after close; stops the workers on an early exit
        pool.join()


def _run_in_worker(fn, initializer, job):
    """A Ray task's body: the worker's initializer on its first job, then the job; returns the node it ran on
    with the result."""
    import ray

    if initializer is not None and initializer not in _initialised:
        initializer()
        _initialised.add(initializer)
    return ray.get_runtime_context().get_node_id(), fn(job)


def placement_line(nodes: dict[str, int]) -> str:
    """How the jobs of a Ray run spread over the cluster's nodes (printed after a run on an existing cluster)."""
    spread = ", ".join(f"{node[:12]} {n}" for node, n in sorted(nodes.items()))
    return f"ray: {sum(nodes.values())} jobs ran on {len(nodes)} node{'s' if len(nodes) != 1 else ''} ({spread})"


def _ray_map(fn, jobs, workers, ray_address, initializer, ordered, retries, max_calls, on_lost) -> Iterator:
    ray = _import_ray()

    if not jobs:
        return
    with _ray_session(ray, workers, ray_address) as started_here:
        task = ray.remote(num_cpus=1, max_retries=retries, max_calls=max_calls)(_run_in_worker)
        fn_ref = ray.put(fn)  # shipped once, not with every job
        refs = [task.remote(fn_ref, initializer, job) for job in jobs]
        job_of = {ref: job for ref, job in zip(refs, jobs)}
        unfinished = set(refs)
        nodes: dict[str, int] = {}  # jobs finished per node
        try:
            pending = list(refs)
            while pending:
                ref = None
                try:
                    with _sigterm_noted() as sigterm:
                        if ordered:
                            ref = pending.pop(0)
                        else:
                            (ref,), pending = ray.wait(pending, num_returns=1)
                        node, result = _result(ray, ref, job_of[ref], on_lost)
                        if node is not None:
                            nodes[node] = nodes.get(node, 0) + 1
                except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM while waiting: the job may still run
                    if sigterm and not isinstance(e, Terminated):
                        raise Terminated() from None  # Ray's wait turns the handler's Terminated into Ctrl-C's
                    raise
                except BaseException:
                    unfinished.discard(ref)  # it failed: over too
                    raise
                unfinished.discard(ref)
                yield result
            if ray_address is not None:  # on a cluster: where the work went
                print(placement_line(nodes), file=sys.stderr)
        finally:
            # The jobs still queued or running when the loop ends early, on a Ray that goes on after this run (a
            # Ray started here is shut down, which stops them). Only those: cancelling a task that is over crashes
            # Ray 2.61's driver ("Tried to complete task that was not pending").
            if not started_here:
                for ref in unfinished:
                    ray.cancel(ref, force=True)


@contextmanager
def _sigterm_noted():
    """A list that holds the signal once SIGTERM arrived in the block; the handler in place still runs."""
    noted: list[int] = []
    previous = signal.getsignal(signal.SIGTERM)
    if not callable(previous) or threading.current_thread() is not threading.main_thread():
        yield noted
        return

    def note(signum, frame):
        noted.append(signum)
        previous(signum, frame)

    signal.signal(signal.SIGTERM, note)
    try:
        yield noted
    finally:
        signal.signal(signal.SIGTERM, previous)


def _result(ray, ref, job, on_lost):
    """The job's result, or its own exception (not Ray's wrapper of it), so callers catch what the pool raises."""
    from ray import exceptions as rx

    try:
        return ray.get(ref)
    except rx.RayTaskError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, BaseException):
            raise cause from None
        raise
    except (rx.WorkerCrashedError, rx.NodeDiedError, rx.ObjectLostError, rx.OutOfMemoryError) as e:
        if on_lost is None:
            raise JobLost(f"its worker died on every try ({type(e).__name__})") from e
        return None, on_lost(job, e)


@contextmanager
def _ray_session(ray, workers: int, ray_address: str | None):
    """Connect to the cluster at `ray_address`, or start a local Ray of `workers` CPUs; one that is already
    initialised (a test's, a notebook's) is used as it is. Only what was started here is shut down."""
    if ray.is_initialized():
        yield False
        return
    # ray.init replaces the SIGTERM handler (commands turn SIGTERM into a clean stop), and the processes it starts
    # must not take Ctrl-C: it reaches the whole process group, and it is this process's to handle.
    sigterm = signal.getsignal(signal.SIGTERM)
    sigint = signal.signal(signal.SIGINT, signal.SIG_IGN)
    env = {k: os.environ[k] for k in ("PROMPTDRIVE_CACHE",) if k in os.environ}  # where towns are cached
    try:
        if ray_address is None:
            ray.init(address="local", num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                     logging_level="WARNING", runtime_env={"env_vars": env} if env else None)
        else:
            try:
                ray.init(address=ray_address, logging_level="WARNING",
                         runtime_env={"env_vars": env} if env else None)
            except ConnectionError as e:
                raise BadValue(f"--ray-address {ray_address}: no Ray cluster there ({e}); start one with "
                               "`ray start --head`, or leave --ray-address out to run a local Ray") from None
    finally:
        signal.signal(signal.SIGINT, sigint)
        signal.signal(signal.SIGTERM, sigterm)
    try:
        yield True
    finally:
        ray.shutdown()
