"""One-thread BLAS/LAPACK for lpvjax's small matrix work on the CPU (a context manager).

jaxlib's CPU LAPACK kernels (Cholesky, SVD, LU, ...) call scipy's bundled
OpenBLAS.  When OpenBLAS runs multi-threaded *inside* an XLA program, its
threads fight XLA's own thread pool; on a small (2-core, shared) machine a
420 x 420 Cholesky or a 400 x 200 least-squares solve then takes 0.5-2.6 s
instead of a few ms (measured).  numpy's own OpenBLAS (a second copy, with
64-bit integers) does the host side of a fit between the XLA programs: the
standard-form normal equations (tens to a few hundred columns), their NNLS
solves and the knot search's regressor Grams; there, too, two threads bought
nothing on two cores and lost under load (warm ``fit_campaign`` on the demo
campaign 1.81-1.96 s with two threads, 1.54-1.66 s with one, at load average
2.5).  So identification and refinement run with both libraries limited to one
thread and restore the previous settings afterwards.  Nothing happens for a
library that is not found.
"""

from __future__ import annotations

import contextlib
import ctypes
import threading

_LOCK = threading.Lock()
_DEPTH = [0, []]  # nesting depth, the thread counts saved on entry (one per library)
_OPENBLAS: list = []

#: (file-name part, symbol suffix): scipy's OpenBLAS (jaxlib's LAPACK) and numpy's ILP64 one.
_LIBRARIES = (("libscipy_openblas-", ""), ("libscipy_openblas64_", "64_"))


def _openblas_libraries() -> list[tuple]:
    """``[(get_num_threads, set_num_threads), ...]`` of the OpenBLAS copies loaded (found once)."""
    if _OPENBLAS:
        return _OPENBLAS[0]
    found = []
    try:
        import numpy  # noqa: F401  (loads numpy's OpenBLAS)
        import scipy.linalg.cython_lapack  # noqa: F401  (loads the library jaxlib uses)

        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln})
        for part, suffix in _LIBRARIES:
            for path in (p for p in paths if part in p.rsplit("/", 1)[-1]):
                try:
                    lib = ctypes.CDLL(path)
                    get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}")
                    put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}")
                except (OSError, AttributeError):
                    continue
                get.restype = ctypes.c_int
                put.argtypes = [ctypes.c_int]
                found.append((get, put))
                break
    except (ImportError, OSError):
        found = []
    _OPENBLAS.append(found)
    return found


@contextlib.contextmanager
def single_thread_lapack():
    """Run the block with every OpenBLAS found (jaxlib's LAPACK and numpy's) on one thread; restore after."""
    libs = _openblas_libraries()
    if not libs:
        yield
        return
    with _LOCK:
        if _DEPTH[0] == 0:
            _DEPTH[1] = [int(get()) for get, _ in libs]
            for (_, put), n in zip(libs, _DEPTH[1]):
                if n != 1:
                    put(1)
        _DEPTH[0] += 1
    try:
        yield
    finally:
        with _LOCK:
            _DEPTH[0] -= 1
            if _DEPTH[0] == 0:
                for (_, put), n in zip(libs, _DEPTH[1]):
                    if n != 1:
                        put(n)
