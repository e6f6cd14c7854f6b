"""A re-export for the emulator's compiled plant and reply lane until they move to their
kernel modules: the register codec is :mod:`brakebench.device.kernels.codec`, the device's
FC23 codec :mod:`brakebench.device.framecodec`. Nothing in device/ imports this module."""

from __future__ import annotations

from .kernels.codec import encode_into, get_raw, layout, where

try:  # numba is optional
    import numba
except ImportError:  # pragma: no cover - exercised on hosts without numba
    numba = None

__all__ = ["available", "encode_into", "entry_point", "get_raw", "layout", "numba", "where"]


def available() -> bool:
    return numba is not None


def _njit(fn):
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


def entry_point(fn, args):
    """The overload of the compiled ``fn`` for ``args``' exact types, else ``fn``."""
    ov = fn.overloads.get(tuple(numba.typeof(a) for a in args))
    return ov.entry_point if ov is not None else fn
