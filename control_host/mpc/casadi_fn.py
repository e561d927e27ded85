"""Zero-copy calls of CasADi functions from numpy, and numpy's BLAS thread count, for the MPC's SQP.

Why: a plain CasADi call with numpy arguments costs ~80 us in DM conversions; through
``Function.buffer()`` the arguments and results are numpy memory. And OpenBLAS's worker threads fight
for the 2 shared cores when the SQP multiplies many small matrices.
"""

from __future__ import annotations

import numpy as np


def limit_blas_threads(n: int = 1) -> bool:
    """Limit numpy's bundled OpenBLAS to n threads (what threadpoolctl does, without the dependency).

    Why: the SQP multiplies many small matrices; with the default thread pool OpenBLAS's worker
    threads fight for the 2 shared cores and a solve takes ~3x longer (measured 30 -> 11 ms CPU)."""
    import ctypes
    import glob
    import os

    libs = glob.glob(
        os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "libscipy_openblas*.so")
    )
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                return True
    return False


class FnBuffer:
    """Zero-copy evaluation of a CasADi Function with numpy inputs/outputs (dense outputs)."""

    def __init__(self, fn, n_in: int):
        self.buf, self.ev = fn.buffer()
        self.out = []
        for k in range(fn.n_out()):
            sp = fn.sparsity_out(k)
            o = np.zeros((sp.size2(), sp.size1()))  # CasADi is column-major: store transposed
            self.buf.set_res(k, memoryview(o))
            self.out.append(o)
        self.args = [None] * n_in

    def __call__(self, *args):
        for k, a in enumerate(args):
            a = np.ascontiguousarray(a, dtype=float)
            self.args[k] = a  # keep alive
            self.buf.set_arg(k, memoryview(a))
        self.ev()
        return [o.T for o in self.out]
