"""Worker processes for the experiments' evaluation loops: one pool helper used by all.

:func:`pool_map` runs ``[fn(job) for job in jobs]`` serially, in ``workers`` spawned local
processes (``backend="process"``, the default) or as Ray tasks (``backend="ray"``: a local Ray
instance, or the cluster ``ray.init`` connects to, e.g. with ``RAY_ADDRESS`` set; install with
``pip install "torch_tpgmm[ray]"``; Ray is imported only then). The order of the results is the
order of the jobs whatever the backend, and every worker runs with one intra-op thread, so a case
computes the same numbers wherever it runs: the experiments build each case from its job alone
(its own simulator scene, its own seeds), which makes their results identical to a serial run's
apart from the timings they measure.

Used by :mod:`~torch_tpgmm.experiments.sweeping` (recording and reproduction cases),
:mod:`~torch_tpgmm.experiments.sweeping_check`, :mod:`~torch_tpgmm.experiments.lqt_comparison`,
:mod:`~torch_tpgmm.experiments.pizza` (one job per method: fit and every situation) and
:mod:`~torch_tpgmm.experiments.humanoid` (one job per skill: its demonstrations, fit and reproductions).
"""
from __future__ import annotations

import copy
import os
from typing import Callable, Sequence

import torch

__all__ = ["BACKENDS", "check_backend", "default_workers", "pool_map"]

#: where :func:`pool_map` runs the jobs
BACKENDS = ("process", "ray")


def default_workers() -> int:
    """Worker processes by default: one per CPU core, at most 2 (this project's machine has 2).

    Returns
    -------
    int
    """
    return max(1, min(2, os.cpu_count() or 1))


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`; for ``"ray"``, also that Ray can be imported.

    Parameters
    ----------
    backend : str
        ``"process"`` or ``"ray"``.

    Returns
    -------
    str
        ``backend``.

    Raises
    ------
    ValueError
        Naming ``backend`` if unknown, or (``"ray"``) if Ray is not installed, with the command
        that installs it.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "ray":
        _ray()
    return backend


def _ray():
    try:
        import ray
    except ImportError:
        raise ValueError('backend: "ray" needs Ray, which is not installed: pip install "torch_tpgmm[ray]" '
                         '(or pip install ray)') from None
    return ray


def pool_map(fn: Callable, jobs: Sequence, workers: int = 1, backend: str = "process") -> list:
    """``[fn(j) for j in jobs]`` with ``workers`` parallel workers (order kept).

    Parameters
    ----------
    fn : callable
        A module-level function (picklable), called once per job.
    jobs : sequence
        Picklable job descriptions.
    workers : int, default 1
        Parallel workers; ``<= 1`` runs the jobs in this process, one after the other.
    backend : {"process", "ray"}, default "process"
        Spawned local processes, or Ray tasks (``ray.init()`` is called when Ray is not yet
        initialised; each task asks for one CPU, at most ``workers`` run at once).

    Returns
    -------
    list
        ``fn(job)`` for every job, in the order of ``jobs``.

    Raises
    ------
    ValueError
        If ``backend`` is unknown or Ray is missing (:func:`check_backend`); whatever ``fn`` raises.
    """
    check_backend(backend)
    jobs = list(jobs)
    if workers <= 1 or len(jobs) <= 1:
        return [fn(j) for j in jobs]
    if backend == "ray":
        return _ray_map(fn, jobs, workers)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)            # the children start with one intra-op thread
    try:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as pool:
            return list(pool.map(fn, jobs, chunksize=1))
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _worker_init() -> None:
    torch.set_num_threads(1)


def _in_worker(fn, job):
    _worker_init()
    return fn(job)


def _ray_map(fn, jobs: list, workers: int) -> list:
    """The jobs as Ray tasks, at most ``workers`` in flight; results in job order."""
    ray = _ray()
    if not ray.is_initialized():
        ray.init(num_cpus=None if os.environ.get("RAY_ADDRESS") else workers, include_dashboard=False,
                 log_to_driver=False, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}})
    task = ray.remote(num_cpus=1)(_in_worker)
    pending, results = {}, [None] * len(jobs)
    queue = list(enumerate(jobs))
    while queue or pending:
        while queue and len(pending) < workers:
            i, job = queue.pop(0)
            pending[task.remote(fn, job)] = i
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            # Ray hands NumPy arrays back read-only (zero-copy); a deep copy makes them the serial run's
            results[pending.pop(ref)] = copy.deepcopy(ray.get(ref))
    return results
