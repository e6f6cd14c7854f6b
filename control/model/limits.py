"""Every system-wide limit and default: :mod:`brakebench.limits`, one module below every layer
(the device's profile checks take theirs from there), read here as part of the typed model."""

from brakebench.limits import *  # noqa: F403
from brakebench.limits import default_plant_step_s, limits_doc, plant_step_s  # noqa: F401
