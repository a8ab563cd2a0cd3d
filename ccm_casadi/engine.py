"""Where independent numerical tasks run: this process, or a Dask cluster.

The verifier's boxes (and the training's seeds) are independent; they run on
``dask.distributed``: a :class:`~dask.distributed.LocalCluster` on this
machine's cores by default, or an existing cluster given by its scheduler
address. Work is cut into chunks of a fixed size by the caller, so results do
not depend on how many workers there are.
"""

from __future__ import annotations

import contextlib
import os

import numpy as np

__all__ = ["dask_client", "share", "map_chunks", "dask_setup", "WORKER_MALLOC"]

# glibc's allocator in the local cluster's workers. Dask's default sets only
# MALLOC_TRIM_THRESHOLD_ = 64 KiB, and setting it switches glibc's adaptive mmap
# threshold off: every array above 128 KiB is then mapped and unmapped afresh, and
# its pages faulted in again. The verifier's temporaries are megabytes (a chunk's
# forms), so its workers spent as much time in the kernel as in numpy (on the paper
# pair 711 µs per box instead of 372 in one process); with large arrays kept on the
# heap (32 MiB, glibc's largest mmap threshold) and not trimmed below 256 MiB they
# run as fast as one process. Memory is reused, not returned, between chunks.
WORKER_MALLOC = {"MALLOC_MMAP_THRESHOLD_": 32 * 2 ** 20, "MALLOC_TRIM_THRESHOLD_": 256 * 2 ** 20}


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None):
    """A Dask client for the duration of a ``with`` block.

    Parameters
    ----------
    scheduler : str, optional
        Address of an existing scheduler (``tcp://host:8786``); otherwise a local
        cluster is started and closed at the end.
    workers : int, optional
        Worker processes of the local cluster (default: the machine's cores).

    Yields
    ------
    dask.distributed.Client
    """
    from dask.distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler)
        try:
            yield client
        finally:
            client.close()
        return
    import dask

    n = workers or os.cpu_count() or 1
    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}), **WORKER_MALLOC)
    preload = [*dask.config.get("distributed.worker.preload", []), __name__]  # dask_setup
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ,
                          "distributed.worker.preload": preload}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=40)
    with cluster, Client(cluster) as client:
        yield client


def dask_setup(worker) -> None:
    """Preload of the local cluster's workers: they ignore SIGINT.

    A Ctrl-C at the terminal goes to the whole process group; each worker then
    printed its own ``KeyboardInterrupt`` traceback (dozens of lines) before
    the run's one line. The run's process handles the signal and closes the
    cluster, which stops the workers. Dask calls this in the worker's main
    thread when it starts.

    Parameters
    ----------
    worker : dask.distributed.Worker
        The starting worker (unused).
    """
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def share(obj, client=None):
    """``obj`` sent once to every worker of ``client`` (a future), or ``obj`` itself without one.

    Parameters
    ----------
    obj : object
        Picklable data the tasks need.
    client : dask.distributed.Client, optional
        The cluster.

    Returns
    -------
    object or dask.distributed.Future
    """
    if client is None:
        return obj
    return client.scatter(obj, broadcast=True, hash=False)


def map_chunks(evaluate, problem, lo: np.ndarray, hi: np.ndarray, chunk: int,
               client=None) -> dict:
    """Evaluate ``evaluate(problem, lo, hi)`` on boxes in fixed-size chunks.

    Parameters
    ----------
    evaluate : callable
        A module-level function ``(problem, lo, hi) -> dict of arrays``, one row
        per box (the verifier passes :func:`ccm_casadi.verify.box_bounds`).
    problem : RateProblem or dask.distributed.Future
        The verification problem (with a client: as returned by :func:`share`).
    lo, hi : ndarray, shape (N, d)
        The boxes.
    chunk : int
        Boxes per task; the last chunk is padded with copies of its last box, so
        every box is evaluated in a chunk of exactly this size.
    client : dask.distributed.Client, optional
        Run the chunks on this cluster (in this process when None).

    Returns
    -------
    dict
        The concatenated results of ``evaluate`` for the ``N`` boxes.
    """
    N = lo.shape[0]
    pad = (-N) % chunk
    if pad:
        lo = np.concatenate([lo, np.repeat(lo[-1:], pad, axis=0)])
        hi = np.concatenate([hi, np.repeat(hi[-1:], pad, axis=0)])
    parts = [(lo[s:s + chunk], hi[s:s + chunk]) for s in range(0, lo.shape[0], chunk)]
    if client is None:
        results = [evaluate(problem, a, b) for a, b in parts]
    else:
        futures = client.map(evaluate, [problem] * len(parts), [a for a, _ in parts],
                             [b for _, b in parts], pure=False)
        results = client.gather(futures)
    return {k: np.concatenate([r[k] for r in results])[:N] for k in results[0]}
