"""Process-wide runtime limits the service sets while it runs."""

from __future__ import annotations

import logging

log = logging.getLogger("closet.service")


class BlasLimit:
    """numpy's BLAS thread count, limited while the service runs (threadpoolctl, when installed).

    Joint-transform recovery is many small matrix products and solves, which multi-threaded OpenBLAS makes
    much slower, not faster, when the cores are shared with onnxruntime (``bench/bench_recovery.py``)."""

    def __init__(self, threads: int):
        self.threads = threads
        self._limits = None

    def apply(self) -> None:
        if self.threads <= 0:
            return
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            log.warning("threadpoolctl is not installed: numpy BLAS threads are not limited (set "
                        "OPENBLAS_NUM_THREADS=%d, or pip install threadpoolctl)", self.threads)
            return
        self._limits = threadpool_limits(limits=self.threads, user_api="blas")

    def restore(self) -> None:
        if self._limits is not None:
            self._limits.restore_original_limits()
            self._limits = None
