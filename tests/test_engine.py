"""The Dask engine: fixed chunks, and the local cluster's workers' allocator settings."""

import os
import signal
import time

import numpy as np

from ccm_casadi.engine import WORKER_MALLOC, dask_client, map_chunks


def _rows(problem, lo, hi):
    return {"sum": np.sum(lo + hi, axis=1) * problem, "size": np.full(lo.shape[0], lo.shape[0])}


def test_chunks_are_padded_to_a_fixed_size_in_this_process():
    lo = np.arange(10.0).reshape(5, 2)
    out = map_chunks(_rows, 2.0, lo, lo + 1, chunk=4)
    assert out["sum"].tolist() == (2.0 * np.sum(2 * lo + 1, axis=1)).tolist()
    assert out["size"].tolist() == [4] * 5


def _environ():
    return {k: os.environ.get(k) for k in WORKER_MALLOC}


def test_local_workers_keep_large_arrays_on_the_heap_and_ignore_sigint():
    """A terminal's Ctrl-C reaches every process of its group: a worker must not die of it
    (each printed a KeyboardInterrupt traceback); the run's own process handles it."""
    with dask_client(workers=1) as client:
        seen = list(client.run(_environ).values())
        pid = next(iter(client.run(os.getpid).values()))
        os.kill(pid, signal.SIGINT)
        time.sleep(1.0)
        assert list(client.run(os.getpid).values()) == [pid]   # the same worker, alive
        lo = np.arange(10.0).reshape(5, 2)
        out = map_chunks(_rows, 1.0, lo, lo + 1, chunk=2, client=client)
    assert seen == [{k: str(v) for k, v in WORKER_MALLOC.items()}]
    assert out["size"].tolist() == [2] * 5
