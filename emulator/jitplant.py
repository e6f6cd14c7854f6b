"""Moved: the plant step is written once in :mod:`brakebench.emulator.kernels.plant`.

These names stay importable from here until their last users (``emulator/server.py``'s
warm-up, ``emulator/kernels/reply.py``) import them from the kernel module.
"""

from brakebench.jit import available  # noqa: F401 - re-exported

try:  # for emulator/jitreply.py while it exists
    from brakebench.device.jitcodec import _njit, entry_point  # noqa: F401
except ImportError:  # pragma: no cover - jitcodec gone with it
    pass

from .kernels.plant import (  # noqa: F401 - re-exported
    N_RES,
    N_SAVE,
    N_SENSE,
    N_STATE,
    advance,
    catch_up,
    warm_up,
)
