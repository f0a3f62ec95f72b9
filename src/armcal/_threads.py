"""One way to pin the CPU threads of torch (and of the BLAS under NumPy / SciPy) for a block, and
the kept worker threads that split a batch among them."""

from __future__ import annotations

import functools
from contextlib import contextmanager

__all__ = ["limit_threads", "worker_pool"]


@contextmanager
def limit_threads(n: int | None, *, blas: bool = False):
    """Run the block on ``n`` torch threads (``None``: leave them as they are), then restore.

    Args:
        n: the number of intra-op threads of torch for the block, or None for no change.
        blas: also limit the BLAS / OpenMP pools of NumPy and SciPy (threadpoolctl) to ``n``.
    """
    if n is None:
        yield
        return
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        if blas:
            from threadpoolctl import threadpool_limits

            with threadpool_limits(int(n)):
                yield
        else:
            yield
    finally:
        torch.set_num_threads(old)


@functools.lru_cache(maxsize=8)
def worker_pool(threads: int, name: str):
    """A kept pool of ``threads`` worker threads, one per ``(threads, name)``: a batch split into
    runs of rows, each run in one worker on a one-thread torch and BLAS (torch, NumPy and LAPACK
    release the GIL). Distinct names for distinct levels, so that a worker never waits on a
    task queued behind it in its own pool."""
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=int(threads), thread_name_prefix=f"armcal-{name}")
