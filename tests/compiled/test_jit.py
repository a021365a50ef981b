"""flightctl.core.jit.kernel: numba's compile with its on-disk cache, and without it when numba
cannot cache (a read-only install run without a writable home or NUMBA_CACHE_DIR)."""

from __future__ import annotations

import pytest

from flightctl.core import jit


def _double(x):
    return 2.0 * x


def _refusing_cache(real_njit, message: str):
    def njit(*args, **kwargs):
        if kwargs.get("cache"):
            def decorate(fn):
                raise RuntimeError(message.format(name=fn.__name__))
            return decorate
        return real_njit(*args, **kwargs)
    return njit


def test_kernel_compiles_without_the_cache_when_numba_cannot_cache(monkeypatch):
    message = "cannot cache function {name!r}: no locator available for file '/ro/x.py'"
    monkeypatch.setattr(jit.numba, "njit", _refusing_cache(jit.numba.njit, message))
    doubled = jit.kernel("float64(float64)")(_double)
    assert doubled(1.25) == 2.5
    assert doubled(3) == 6.0  # the signature converts an int argument
    if not jit.numba.config.DISABLE_JIT:
        assert doubled.signatures  # compiled, not the plain function


def test_kernel_does_not_hide_other_compile_errors(monkeypatch):
    monkeypatch.setattr(jit.numba, "njit", _refusing_cache(jit.numba.njit, "LLVM failed on {name}"))
    with pytest.raises(RuntimeError, match="LLVM failed on _double"):
        jit.kernel("float64(float64)")(_double)
