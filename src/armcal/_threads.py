"""One way to pin the CPU threads of torch (and of the BLAS under NumPy / SciPy) for a block."""

from __future__ import annotations

from contextlib import contextmanager

__all__ = ["limit_threads"]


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
