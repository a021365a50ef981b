"""Numba's ahead-of-use compiler for the per-step math that runs thousands of times a second.

The plant's RK4 step is about 170 floating-point lines. Interpreted by CPython 3.11 it costs
tens of microseconds (2800 bytecodes, most of the simulator's time in a lockstep exchange);
compiled by numba it is a few hundred nanoseconds plus the call (docs/results.md). The functions stay plain Python over
floats and float64 arrays, so they read as the math they are, and ``fn.py_func`` is the same
source run by the interpreter (tests/compiled/test_core_speed.py holds the two to the bit).

One source per formula: a formula that both interpreted and compiled code use is one plain
function, and its compiled form is that function compiled (``kernel(signature)(fn)``, as in
:mod:`flightctl.core.kernels`), never a second copy. Interpreted code calls the function,
or the compiled form where a call into it costs less than the interpreted lines (a call
pays for numba's dispatch and for unboxing each tuple argument).

:func:`kernel` compiles for one explicit signature, so the machine code is built (or loaded
from numba's on-disk cache in ``__pycache__``) at import rather than at a first call in
flight, and arguments are converted to it (an int command is a float64) instead of
triggering a second compilation. No ``fastmath``: IEEE operations in source order, the
same results as the interpreter's.
"""

from __future__ import annotations

import numba


def kernel(signature: str):
    """``numba.njit`` for one signature, cached on disk, without the GIL held.

    The cache goes beside the source (``__pycache__``), else under the user's cache directory,
    or where ``NUMBA_CACHE_DIR`` says. With none of them writable (a read-only install run
    by a user without a home, say) numba refuses to cache; the function is then compiled
    again at each start (a few seconds) rather than the import failing.
    """

    def compile_(fn):
        try:
            return numba.njit(signature, cache=True, nogil=True)(fn)
        except RuntimeError as exc:  # "cannot cache function ...: no locator available for file ..."
            if "cannot cache" not in str(exc):
                raise
            return numba.njit(signature, nogil=True)(fn)

    return compile_
