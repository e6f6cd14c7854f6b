"""The typed model every layer takes from: enums, limits, field validators, scene and hand types.

* :mod:`.enums`: the names of the engines, integrators, fidelity levels, emulator modes,
  transports, controllers and scene kinds (``StrEnum`` members, and their values as tuples
  for ``choices`` and messages).
* :mod:`.limits`: every system-wide range and default, SI, each with its unit in its name.
* :mod:`.validators`: the field checks of the documents (a finite number in range, an
  ``[x, y]`` pair, an object with known keys, a printable name, a stiffness under a bench's
  limit); each raises :class:`~brakebench.control.model.validators.ExperimentError` naming the
  field and the allowed range.
* :mod:`.scene`: the wall and its document form, the fidelity.
* :mod:`.hand`: the operator: the scripted hand, its segments and the recorded hand.

Nothing here does I/O. It imports, of the rest of the bench, only :mod:`brakebench.control.errors`
and, for a hand's ``follow_path`` segment, :mod:`brakebench.control.guide` and
:func:`brakebench.control.shapes.parse_path` (which themselves import only from here); the
experiment parser (:mod:`brakebench.control.experiment`) builds on it, never the other way.
"""
