"""One-thread LAPACK for jitted programs on the CPU (a context manager).

jaxlib's CPU LAPACK kernels (Cholesky, SVD, LU, ...) call scipy's bundled
OpenBLAS.  When OpenBLAS runs multi-threaded *inside* an XLA program, its
threads fight XLA's own thread pool; on a small (2-core, shared) machine a
420 x 420 Cholesky or a 400 x 200 least-squares solve then takes 0.5-2.6 s
instead of a few ms (measured).  lpvjax's factorisations are small, so
identification and refinement run with scipy-OpenBLAS limited to one thread
and restore the previous setting afterwards.  Nothing happens where that
library is not found.
"""

from __future__ import annotations

import contextlib
import ctypes
import threading

_LOCK = threading.Lock()
_DEPTH = [0, None]  # nesting depth, saved thread count
_OPENBLAS: list = []


def _scipy_openblas():
    if _OPENBLAS:
        return _OPENBLAS[0]
    found = None
    try:
        import scipy.linalg.cython_lapack  # noqa: F401  (loads the library jaxlib uses)

        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln})
        for path in paths:
            try:
                lib = ctypes.CDLL(path)
                get = lib.scipy_openblas_get_num_threads
                put = lib.scipy_openblas_set_num_threads
            except (OSError, AttributeError):
                continue
            get.restype = ctypes.c_int
            put.argtypes = [ctypes.c_int]
            found = (get, put)
            break
    except (ImportError, OSError):
        found = None
    _OPENBLAS.append(found)
    return found


@contextlib.contextmanager
def single_thread_lapack():
    """Run the block with scipy-OpenBLAS (jaxlib's CPU LAPACK) on one thread; restore after."""
    lib = _scipy_openblas()
    if lib is None:
        yield
        return
    get, put = lib
    with _LOCK:
        if _DEPTH[0] == 0:
            _DEPTH[1] = int(get())
            if _DEPTH[1] != 1:
                put(1)
        _DEPTH[0] += 1
    try:
        yield
    finally:
        with _LOCK:
            _DEPTH[0] -= 1
            if _DEPTH[0] == 0 and _DEPTH[1] not in (None, 1):
                put(_DEPTH[1])


