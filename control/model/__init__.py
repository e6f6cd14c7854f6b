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
* :mod:`.path`: a guide's or a ``follow_path`` segment's path (polyline or arc) and its
  document form.

Nothing here does I/O. It imports, of the rest of the bench, only :mod:`brakebench.control.errors`
and, for a path, :mod:`brakebench.control.guide` (which imports nothing of the bench); the
experiment parser (:mod:`brakebench.control.experiment`) and the shapes
(:mod:`brakebench.control.shapes`) build on it, never the other way.
"""
